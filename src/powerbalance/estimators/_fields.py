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

import numpy as np
from numba import njit

from ..linalg import sym_eig_into
from ._kernels import second_stage_field_into

__all__ = ["SCRATCH", "lsd_field", "lsd_mix", "drem_field", "drem_mix"]


def SCRATCH(p: int) -> int:
    """Entries of ``scratch`` the kernels need for ``p`` regressor columns."""
    return 2 * p * p + 2 * p


@njit(cache=True)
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


@njit(cache=True)
def spectral_mixing_flat(M, N, s, psi, saturate, p, calY, scratch):
    """``Delta`` and ``calY`` of the information pair ``(M, N)`` (:func:`._kernels_ext.spectral_mixing`).

    ``M`` flat (p*p) is read through its symmetric part (the engine perturbs
    entries one at a time); ``scratch`` (2 p^2 + p) holds the matrix, its
    eigenvectors and eigenvalues. ``Delta = prod mu_i / (mu_i + psi)``
    (``saturate``, LS+D) or ``prod mu_i`` (DREM) with ``mu_i = s max(lambda_i, 0)``;
    ``calY = sum_i c_i v_i v_i^T N`` with ``c_i lambda_i = Delta``.
    """
    A = scratch[:p * p]
    V = scratch[p * p:2 * p * p]
    lam = scratch[2 * p * p:2 * p * p + p]
    for i in range(p):
        for j in range(p):
            A[i * p + j] = 0.5 * (M[i * p + j] + M[j * p + i])
    sym_eig_into(A, p, lam, V)
    return mix_from_eig(lam, V, N, s, psi, saturate, p, calY, A)


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def lsd_mix(state, params, p, q, scratch):
    pp = p * p
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    return spectral_mixing_flat(state[:pp], state[pp:pp + p], 1.0, state[pp + p], True, p, calY, scratch)


@njit(cache=True)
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


@njit(cache=True)
def drem_mix(state, params, p, q, scratch):
    pp = p * p
    calY = scratch[2 * pp + p:2 * pp + 2 * p]
    return spectral_mixing_flat(state[:pp], state[pp:pp + p], params[3 + q * p], 0.0, False, p, calY, scratch)


def check_field(kernel, state, y, omega, params, p, m, q, G_hat) -> tuple[float, np.ndarray]:
    """Evaluate a field kernel from Python (tests, and the engine's start-up probe)."""
    out = np.zeros(state.size)
    delta = kernel(np.ascontiguousarray(state, dtype=float), np.ascontiguousarray(y, dtype=float).ravel(),
                   np.ascontiguousarray(omega, dtype=float).ravel(), np.ascontiguousarray(params, dtype=float),
                   p, m, q, np.ascontiguousarray(G_hat, dtype=float), np.zeros(SCRATCH(p)), out)
    return float(delta), out
