"""Compiled continuous-time fields of the mixing estimators: the face the compiled engine integrates.

Each kernel evaluates, in one allocation-free call, the whole vector field of
an estimator's flat state (layouts of :mod:`._kernels_ext`)::

    d/dt [first stage (n1), theta_hat (q)] = [first-stage field, gamma P T Delta (calY - Delta G(theta_hat))]

(eq. (thet) for the second stage) and returns ``Delta``; ``mix(state, ...)``
returns ``Delta`` alone (the engine's output of ``Delta``). Signatures::

    field(state, y, omega, params, p, m, q, G_hat, scratch, out) -> Delta
    mix(state, params, p, q, scratch) -> Delta

``omega`` is flat ``(p, m)`` row-major, ``params`` the estimator's
``_params`` (``[rate, gamma, PT (q*p), ...]``), ``G_hat = G(theta_hat)`` and
``scratch`` holds at least :data:`SCRATCH` ``(p)`` entries. They are the
continuous faces of the exact sampled steps of :mod:`._kernels_ext` and give
the same numbers as :meth:`~powerbalance.estimators.mixing.MixingEstimator.rhs`
up to the rounding of the eigen-decomposition (Jacobi here, LAPACK there).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
from numba import njit

from ..linalg import adjugate3, sym_eig_into
from ._kernels import second_stage_field_into

__all__ = ["SCRATCH", "PROJ_SCRATCH", "box_tangent_flat", "CompiledField", "CHOLESKY_GATE", "cholesky_mixing", "lsd_field", "lsd_mix", "lsd_first_step", "drem_field", "drem_mix",
           "drem_first_step"]


class CompiledField(NamedTuple):
    """What an estimator gives the compiled engine (:meth:`MixingEstimator.compiled_field`).

    ``field`` and ``mix`` have the signatures of this module's docstring;
    ``first_step(b0, h, nodes, params, p, m, q, RA, DD, U1, out)`` is the
    Radau IIA step of the first stage alone (the engine's partitioned scheme,
    see :func:`information_first_step`), or None where the engine has to
    integrate the whole state in one block.
    """

    field: Callable
    mix: Callable
    params: np.ndarray
    n1: int
    first_step: Callable | None = None


def SCRATCH(p: int) -> int:
    """Entries of ``scratch`` the kernels need for ``p`` regressor columns."""
    return 2 * p * p + 2 * p


@njit(cache=True, fastmath=False)
def information_field_flat(M, N, y, omega, p, m, beta, w, dM, dN):
    """``dM = -beta M + w Omega Omega^T``, ``dN = -beta N + w Omega y`` on flat arrays (``M``, ``dM`` (p*p))."""
    for i in range(p):
        s = 0.0
        for k in range(m):
            s += omega[i * m + k] * y[k]
        dN[i] = -beta * N[i] + w * s
        for j in range(p):
            s = 0.0
            for k in range(m):
                s += omega[i * m + k] * omega[j * m + k]
            dM[i * p + j] = -beta * M[i * p + j] + w * s


@njit(cache=True, fastmath=False)
def spectral_mixing_flat(M, N, s, psi, saturate, p, calY, scratch):
    """``Delta`` and ``calY`` of the information pair ``(M, N)`` (:func:`._kernels_ext.spectral_mixing`).

    ``M`` flat (p*p) is read through its symmetric part (the engine perturbs
    entries one at a time); ``scratch`` (2 p^2 + p) holds the matrix, its
    eigenvectors and eigenvalues. ``Delta = prod mu_i / (mu_i + psi)``
    (``saturate``, LS+D) or ``prod mu_i`` (DREM) with ``mu_i = s max(lambda_i, 0)``;
    ``calY = sum_i c_i v_i v_i^T N`` with ``c_i lambda_i = Delta``. A well-conditioned
    ``M`` is mixed by :func:`cholesky_mixing` (the same numbers, ~10x less work), any
    other through the eigenpairs.
    """
    A = scratch[:p * p]
    V = scratch[p * p:2 * p * p]
    lam = scratch[2 * p * p:2 * p * p + p]
    for i in range(p):
        for j in range(p):
            A[i * p + j] = 0.5 * (M[i * p + j] + M[j * p + i])
    delta = cholesky_mixing(A, N, s, psi, saturate, p, calY, V, lam)
    if delta >= 0.0:
        return delta
    sym_eig_into(A, p, lam, V)
    return mix_from_eig(lam, V, N, s, psi, saturate, p, calY, A)


#: smallest ``det`` of ``M`` scaled to a unit diagonal for which :func:`cholesky_mixing` answers
CHOLESKY_GATE = 1e-6


@njit(cache=True, fastmath=False)
def cholesky_mixing(A, N, s, psi, saturate, p, calY, L, y):
    """:func:`spectral_mixing_flat` by Cholesky factors, for a positive definite ``A = sym(M)``; -1 where not.

    With ``A = L L^T`` (pivots ``d_j = L_jj^2``): ``Delta = det(s A) = s^p prod d_j``
    (DREM) or ``det(A) / det(A + psi/s I) = prod d_j / d'_j`` (``saturate``, LS+D;
    ``d'_j`` the pivots of ``A + psi/s I``), and
    ``calY = Delta A^{-1} N`` (the eigen form's ``sum_i c_i v_i v_i^T N`` with
    ``c_i lambda_i = Delta``). Cholesky's backward error is componentwise
    relative to ``sqrt(A_ii A_jj)`` (Demmel & Veselic 1992), so ``Delta`` is
    accurate relative to ``eps / lambda_min`` of ``A`` scaled to a unit
    diagonal, as Jacobi's is; it answers only when that scaled ``det`` is at
    least :data:`CHOLESKY_GATE` (and ``s > 0``, every pivot ``> 0``, the result
    finite, ``Delta >= 1e-280``) and returns -1 otherwise, leaving the eigen-decomposition to the
    caller. ``L`` (p*p), ``y`` (p) and ``calY`` until it is written are scratch; ``A`` is left as it is.
    Measured on the circuit's LS+D run: ~10x less than the Jacobi sweeps.
    """
    if not s > 0.0 or not _cholesky_into(A, 0.0, p, L):
        return -1.0
    scaled = 1.0
    dprod = 1.0
    for j in range(p):
        d = L[j * p + j] * L[j * p + j]
        scaled *= d / A[j * p + j]
        if not saturate:
            dprod *= s * d
    if not scaled >= CHOLESKY_GATE:
        return -1.0
    for i in range(p):
        v = N[i]
        for k in range(i):
            v -= L[i * p + k] * y[k]
        y[i] = v / L[i * p + i]
    for i in range(p - 1, -1, -1):
        v = y[i]
        for k in range(i + 1, p):
            v -= L[k * p + i] * y[k]
        y[i] = v / L[i * p + i]
    if saturate:
        shift = psi / s
        for j in range(p):
            calY[j] = L[j * p + j]
        if not shift >= 0.0 or not _cholesky_into(A, shift, p, L):
            return -1.0
        for j in range(p):
            r = calY[j] / L[j * p + j]
            dprod *= r * r
    if not 1e-280 <= dprod < np.inf:      # an underflowed Delta would zero calY, which the eigen form keeps
        return -1.0
    for i in range(p):
        c = dprod * y[i]
        if not np.isfinite(c):
            return -1.0
        calY[i] = c
    return dprod


@njit(cache=True, fastmath=False)
def _cholesky_into(A, shift, p, L):
    """Lower Cholesky factor of ``A + shift I`` into ``L`` (both flat, row major); False unless positive
    definite."""
    for j in range(p):
        d = A[j * p + j] + shift
        for k in range(j):
            d -= L[j * p + k] * L[j * p + k]
        if not d > 0.0:
            return False
        ljj = np.sqrt(d)
        L[j * p + j] = ljj
        for i in range(j + 1, p):
            v = A[i * p + j]
            for k in range(j):
                v -= L[i * p + k] * L[j * p + k]
            L[i * p + j] = v / ljj
    return True


@njit(cache=True, fastmath=False)
def mix_from_eig(lam, V, N, s, psi, saturate, p, calY, d):
    """``Delta`` and ``calY`` from the eigenpairs ``(lam, V)`` (V flat, eigenvectors as columns) of ``M``.

    ``lam`` is overwritten with the factors ``r_i``; ``d`` (p) is scratch.
    """
    delta = 1.0
    for i in range(p):
        mu = s * lam[i]
        if mu < 0.0:
            mu = 0.0
        if saturate:
            dd = mu + psi
            lam[i] = mu / dd if dd > 0.0 else 0.0      # r_i
            d[i] = dd
        else:
            lam[i] = mu
            d[i] = 1.0
        delta *= lam[i]
    for k in range(p):
        calY[k] = 0.0
    for i in range(p):
        if not d[i] > 0.0:
            continue
        c = s / d[i]
        for j in range(p):
            if j != i:
                c *= lam[j]
        vN = 0.0
        for k in range(p):
            vN += V[k * p + i] * N[k]
        for k in range(p):
            calY[k] += c * vN * V[k * p + i]
    return delta


@njit(cache=True, fastmath=False)
def lsd_field(state, y, omega, params, p, m, q, G_hat, scratch, out):
    """LS+D: ``M' = -beta M + Omega Omega^T``, ``N' = -beta N + Omega Y``, ``psi' = -beta psi``, eq. (thet)."""
    beta = params[0]
    pp = p * p
    n1 = pp + p + 1
    information_field_flat(state[:pp], state[pp:pp + p], y, omega, p, m, beta, 1.0, out[:pp], out[pp:pp + p])
    out[pp + p] = -beta * state[pp + p]
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    delta = spectral_mixing_flat(state[:pp], state[pp:pp + p], 1.0, state[pp + p], True, p, calY, scratch)
    second_stage_field_into(delta, calY, G_hat, params[2:2 + q * p], q, params[1], out[n1:n1 + q])
    return delta


@njit(cache=True, fastmath=False)
def lsd_mix(state, params, p, q, scratch):
    pp = p * p
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    return spectral_mixing_flat(state[:pp], state[pp:pp + p], 1.0, state[pp + p], True, p, calY, scratch)


@njit(cache=True, fastmath=False)
def drem_field(state, y, omega, params, p, m, q, G_hat, scratch, out):
    """DREM: ``Omega_e' = -a Omega_e + w Omega Omega^T``, ``Y_e' = -a Y_e + w Omega Y``, eq. (thet)."""
    a = params[0]
    mu = params[2 + q * p]
    pp = p * p
    n1 = pp + p
    f2 = 0.0
    for i in range(p * m):
        f2 += omega[i] * omega[i]
    information_field_flat(state[:pp], state[pp:pp + p], y, omega, p, m, a, 1.0 / (1.0 + mu * f2), out[:pp],
                           out[pp:pp + p])
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    delta = spectral_mixing_flat(state[:pp], state[pp:pp + p], params[3 + q * p], 0.0, False, p, calY, scratch)
    second_stage_field_into(delta, calY, G_hat, params[2:2 + q * p], q, params[1], out[n1:n1 + q])
    return delta


@njit(cache=True, fastmath=False)
def drem_mix(state, params, p, q, scratch):
    pp = p * p
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    return spectral_mixing_flat(state[:pp], state[pp:pp + p], params[3 + q * p], 0.0, False, p, calY, scratch)


# ----------------------------------------------------------------------------- first stages, partitioned scheme


@njit(cache=True, fastmath=False)
def information_first_step(b0, h, nodes, p, m, n1, beta, mu, RA, DD, U1, out):
    """One 3-stage Radau IIA step (order 5) of the information first stage ``b' = -beta b + f(t)``.

    ``b = [M (p*p), N (p), psi]`` (LS+D, ``n1 = p*p + p + 1``) or ``[Omega_e, Y_e]``
    (DREM, ``n1 = p*p + p``) with the forcing ``f = w [Omega Omega^T, Omega Y, 0]``,
    ``w = 1 / (1 + mu |Omega|_F^2)``, taken at the collocation nodes from
    ``nodes = [Omega (3, p, m), Y (3, m), Omega_0 (p, m), Y_0 (m)]`` (flat; the
    last two at the start of the step). The field is linear with the constant
    Jacobian ``-beta I``, so the collocation equations ``(I + h beta A) B = 1 b0^T + h A F``
    are one 3x3 solve shared by every component, and the step is the exact
    weighted quadrature of the interpolated signals (the identity ``N = M G``
    holds at the nodes whenever ``Y = Omega^T G`` does there). Writes the stage
    values ``B`` (3, n1) and the RADAU5 error estimate (Hairer & Wanner,
    *Solving ODEs II*, §IV.8, with the refinement at ``b0 + err``) into
    ``out = [B (3 n1), err (n1)]``.
    """
    pp = p * p
    om0 = 3 * p * m
    oy = om0
    oO0 = oy + 3 * m
    oY0 = oO0 + p * m
    hb = h * beta
    # inverse of C = I + h beta A (3x3) by cofactors
    c00 = 1.0 + hb * RA[0, 0]
    c01 = hb * RA[0, 1]
    c02 = hb * RA[0, 2]
    c10 = hb * RA[1, 0]
    c11 = 1.0 + hb * RA[1, 1]
    c12 = hb * RA[1, 2]
    c20 = hb * RA[2, 0]
    c21 = hb * RA[2, 1]
    c22 = 1.0 + hb * RA[2, 2]
    k00, k01, k02, k10, k11, k12, k20, k21, k22, det = adjugate3(c00, c01, c02, c10, c11, c12, c20, c21, c22)
    # reciprocals once: compiled without fastmath, each division below would stay one (measured: ~78 a step)
    idet = 1.0 / det
    ih = 1.0 / h
    ial = 1.0 / (U1 / h + beta)
    w0 = 1.0
    w1 = 1.0
    w2 = 1.0
    ws = 1.0
    if mu > 0.0:
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        ss = 0.0
        for i in range(p * m):
            s0 += nodes[i] * nodes[i]
            s1 += nodes[p * m + i] * nodes[p * m + i]
            s2 += nodes[2 * p * m + i] * nodes[2 * p * m + i]
            ss += nodes[oO0 + i] * nodes[oO0 + i]
        w0 = 1.0 / (1.0 + mu * s0)
        w1 = 1.0 / (1.0 + mu * s1)
        w2 = 1.0 / (1.0 + mu * s2)
        ws = 1.0 / (1.0 + mu * ss)
    err = out[3 * n1:4 * n1]
    for c in range(n1):
        # forcing of component c at the nodes and at the start
        if c < pp:
            i = c // p
            j = c - i * p
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
            fs = 0.0
            for k in range(m):
                f0 += nodes[i * m + k] * nodes[j * m + k]
                f1 += nodes[p * m + i * m + k] * nodes[p * m + j * m + k]
                f2 += nodes[2 * p * m + i * m + k] * nodes[2 * p * m + j * m + k]
                fs += nodes[oO0 + i * m + k] * nodes[oO0 + j * m + k]
        elif c < pp + p:
            i = c - pp
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
            fs = 0.0
            for k in range(m):
                f0 += nodes[i * m + k] * nodes[oy + k]
                f1 += nodes[p * m + i * m + k] * nodes[oy + m + k]
                f2 += nodes[2 * p * m + i * m + k] * nodes[oy + 2 * m + k]
                fs += nodes[oO0 + i * m + k] * nodes[oY0 + k]
        else:
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
            fs = 0.0
        f0 *= w0
        f1 *= w1
        f2 *= w2
        fs *= ws
        b = b0[c]
        r0 = b + h * (RA[0, 0] * f0 + RA[0, 1] * f1 + RA[0, 2] * f2)
        r1 = b + h * (RA[1, 0] * f0 + RA[1, 1] * f1 + RA[1, 2] * f2)
        r2 = b + h * (RA[2, 0] * f0 + RA[2, 1] * f1 + RA[2, 2] * f2)
        B0 = (k00 * r0 + k01 * r1 + k02 * r2) * idet
        B1 = (k10 * r0 + k11 * r1 + k12 * r2) * idet
        B2 = (k20 * r0 + k21 * r1 + k22 * r2) * idet
        out[c] = B0
        out[n1 + c] = B1
        out[2 * n1 + c] = B2
        base = (DD[0] * (B0 - b) + DD[1] * (B1 - b) + DD[2] * (B2 - b)) * ih
        e = (fs - beta * b + base) * ial
        e = (fs - beta * (b + e) + base) * ial
        err[c] = e


@njit(cache=True, fastmath=False)
def lsd_first_step(b0, h, nodes, params, p, m, q, RA, DD, U1, out):
    """LS+D's first stage ``(M, N, psi)``: :func:`information_first_step` with ``beta``, ``w = 1``."""
    information_first_step(b0, h, nodes, p, m, p * p + p + 1, params[0], 0.0, RA, DD, U1, out)


@njit(cache=True, fastmath=False)
def drem_first_step(b0, h, nodes, params, p, m, q, RA, DD, U1, out):
    """DREM's first stage ``(Omega_e, Y_e)``: :func:`information_first_step` with ``a``, ``mu``."""
    information_first_step(b0, h, nodes, p, m, p * p + p, params[0], params[2 + q * p], RA, DD, U1, out)


# ----------------------------------------------------------------------------- projection (continuous face)


def PROJ_SCRATCH(q: int) -> int:
    """Entries of ``scratch`` :func:`box_tangent_flat` needs for ``q`` parameters."""
    return 6 * q + q * q


@njit(cache=True, fastmath=False)
def box_tangent_flat(theta, v, consts, q, scratch):
    """Smooth projection of the field ``v`` at ``theta`` for a box, in place, allocation-free.

    ``consts = [lower (q), upper (q), layer (q), P (q*q)]``; the arithmetic of
    :func:`powerbalance.estimators._kernels_ext.box_tangent` (Pomet and Praly's
    smooth projection, boundary layers of width ``layer``), with the small
    active-set systems solved by Gaussian elimination with partial pivoting in
    ``scratch`` (:func:`PROJ_SCRATCH` entries).
    """
    lower = consts[:q]
    upper = consts[q:2 * q]
    layer = consts[2 * q:3 * q]
    P = consts[3 * q:3 * q + q * q]
    f = scratch[:q]
    s = scratch[q:2 * q]
    side = scratch[2 * q:3 * q]
    act = scratch[3 * q:4 * q]
    idx = scratch[4 * q:5 * q]
    r = scratch[5 * q:6 * q]
    A = scratch[6 * q:6 * q + q * q]
    for i in range(q):
        f[i] = v[i]
        s[i] = 1.0
        side[i] = 0.0
        act[i] = 0.0
        if theta[i] < lower[i] + layer[i]:
            s[i] = max(0.0, (theta[i] - lower[i]) / layer[i])
            side[i] = -1.0
        elif theta[i] > upper[i] - layer[i]:
            s[i] = max(0.0, (upper[i] - theta[i]) / layer[i])
            side[i] = 1.0
    for _ in range(q):
        added = False
        for i in range(q):
            if act[i] == 0.0 and side[i] * v[i] > 0.0:
                act[i] = 1.0
                added = True
        if not added:
            return
        k = 0
        for i in range(q):
            if act[i] != 0.0:
                idx[k] = i
                k += 1
        for a in range(k):
            ia = int(idx[a])
            r[a] = (1.0 - s[ia]) * f[ia]
            for b in range(k):
                A[a * k + b] = P[ia * q + int(idx[b])]
        for c in range(k):                      # forward elimination with partial pivoting
            piv = c
            for i in range(c + 1, k):
                if abs(A[i * k + c]) > abs(A[piv * k + c]):
                    piv = i
            if piv != c:
                for j in range(k):
                    tmp = A[c * k + j]
                    A[c * k + j] = A[piv * k + j]
                    A[piv * k + j] = tmp
                tmp = r[c]
                r[c] = r[piv]
                r[piv] = tmp
            for i in range(c + 1, k):
                l = A[i * k + c] / A[c * k + c]
                for j in range(c, k):
                    A[i * k + j] -= l * A[c * k + j]
                r[i] -= l * r[c]
        for c in range(k - 1, -1, -1):
            acc = r[c]
            for j in range(c + 1, k):
                acc -= A[c * k + j] * r[j]
            r[c] = acc / A[c * k + c]
        for j in range(q):
            acc = f[j]
            for a in range(k):
                acc -= P[j * q + int(idx[a])] * r[a]
            v[j] = acc
