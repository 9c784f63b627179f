"""Compiled kernels of the mixing estimators beyond G+D (issue 4), and the compiled-step factory.

Everything builds on :mod:`powerbalance.estimators._kernels` (G+D first stage,
mixing, second stage) and :mod:`powerbalance.linalg`; nothing here changes them.

State layouts (flat, ``n1`` first-stage entries, then ``theta_hat`` (q)):

* G+D, normalised G+D: ``[theta_g (p), Phi (p*p)]``,                 ``n1 = p + p*p``
* LS+D:                ``[M (p*p), N (p), psi (1)]``,                ``n1 = p*p + p + 1``
* DREM:                ``[Omega_e (p*p), Y_e (p)]``,                 ``n1 = p*p + p``

``params`` always start ``[rate, gamma, PT (q*p, row major), ...]`` (``rate``
is ``gamma_g``, ``beta`` or ``a``): the layout of G+D, so that the
exponential-Euler second stage :func:`powerbalance.estimators._kernels.gd_second_stage`
is reused unchanged on the view ``work[n1 - p - p*p:]`` (whose last ``q``
entries are ``theta_hat``). An optional projection tail
``[lower (q), upper (q), W (q*q)]`` (``W = P^{-1}``) ends the params of
:meth:`~powerbalance.estimators.mixing.MixingEstimator.compiled_step`.

Every first-stage kernel has the signature
``first_stage(work, params, y, omega, dt, p, q, aux) -> status`` and leaves
``aux = [Delta, calY (p)]`` for the new first-stage state; statuses are those
of :mod:`._kernels` (0 ok, 1 non-finite input, 2 non-finite result).

The fast path of ``update`` is one compiled ``entry(buf, y, omega, dt) -> status``
per kind and sizes, on one buffer holding state, constants and scratch
(:func:`entry_layout`): :func:`make_gd_entry` for G+D and normalised G+D
(allocation-free but for what ``G`` returns), :func:`make_buffered_entry`
around :func:`make_mixing_step` for the others.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

from ..linalg import phi1_series_into, phi1_times
from ._fields import box_tangent_flat, mix_from_eig, spectral_mixing_flat
from ._kernels import (BAD_INPUT, BAD_RESULT, OK, all_finite, gd_first_stage, gd_second_stage,
                       gradient_update, make_jacobian, mixing, mixing_into)

_JACOBI_MAX = 12      # largest p mixed through Jacobi's eigen-decomposition in the sampled face

# ----------------------------------------------------------------------------- second stage + projection


@njit(cache=True, fastmath=False)
def second_stage(work, params, n1, G_hat, J_G, dt, p, q, aux):
    """Exponential-Euler step of eq. (thet) on ``work[n1:]`` (see :func:`._kernels.gd_second_stage`)."""
    return gd_second_stage(work[n1 - p - p * p:], params, G_hat, J_G, dt, p, q, aux)


@njit(cache=True, fastmath=False)
def box_project(z, lower, upper, W):
    """``z <- argmin_{lower <= th <= upper} (th - z)^T W (th - z)`` in place (metric projection onto a box).

    Cyclic coordinate descent on the strictly convex quadratic (exact in one
    sweep when ``W`` is diagonal); bounds may be infinite. Projection in the
    metric ``W`` is non-expansive in that metric towards any point of the box;
    the estimators pass ``W = I``, the metric of ``V = |e|^2 / 2`` (see
    :mod:`.projection`).
    """
    q = z.shape[0]
    z0 = z.copy()
    diagonal = True
    for i in range(q):
        for j in range(q):
            if i != j and W[i, j] != 0.0:
                diagonal = False
    for i in range(q):
        z[i] = min(max(z0[i], lower[i]), upper[i])
    if diagonal:
        return
    for _ in range(200):
        change = 0.0
        scale = 1.0
        for i in range(q):
            g = 0.0
            for j in range(q):
                g += W[i, j] * (z[j] - z0[j])
            new = min(max(z[i] - g / W[i, i], lower[i]), upper[i])
            change = max(change, abs(new - z[i]))
            scale = max(scale, abs(new))
            z[i] = new
        if change <= 1e-15 * scale:
            return


@njit(cache=True, fastmath=False)
def box_tangent(theta, v, lower, upper, layer, P):
    """Smooth projection of the field ``v`` at ``theta`` for the box (continuous face), in place.

    Inside a boundary layer of width ``layer_i`` along face ``i`` the outward
    component ``v_i`` is scaled to ``s_i v_i``, ``s_i = dist_i / layer_i``
    (``s_i = 0`` on the face), by removing a combination of the
    normals ``P e_i`` in the metric ``P^{-1}`` of the active faces (the estimators
    pass ``P = I``: Euclidean normals, see :mod:`.projection`; Pomet and Praly's
    smooth projection): ``v <- v - P[:, A] lambda`` with
    ``P[A, A] lambda = (1 - s_A) v_A``. The field stays Lipschitz (a stiff
    integrator needs that: the exact tangent-cone projection chatters) and
    ``theta_hat`` never leaves the box; for one active face the change of
    ``V' = e^T P^{-1} v`` is ``-lambda e_i <= 0`` when the true ``theta`` lies
    beyond the layer. A face that the removal turns outward joins the active set.
    """
    q = theta.shape[0]
    consts = np.concatenate((lower, upper, layer, np.ascontiguousarray(P).ravel()))
    box_tangent_flat(theta, v, consts, q, np.empty(6 * q + q * q))


# ----------------------------------------------------------------------------- information accumulation


@njit(cache=True, fastmath=False)
def information_step(M, N, y, omega, beta, h, w):
    """Exact step of ``M' = -beta M + w Omega Omega^T``, ``N' = -beta N + w Omega y`` for held signals.

    ``M+ = e^{-beta h} M + c w Omega Omega^T`` and ``N+ = e^{-beta h} N + c w Omega y`` with
    ``c = (1 - e^{-beta h}) / beta`` (``c = h`` for ``beta = 0``). Returns ``e^{-beta h}``.
    """
    p, m = omega.shape
    if beta > 0.0:
        decay = np.exp(-beta * h)
        c = -np.expm1(-beta * h) / beta
    else:
        decay = 1.0
        c = h
    cw = c * w
    for i in range(p):
        s = 0.0
        for k in range(m):
            s += omega[i, k] * y[k]
        N[i] = decay * N[i] + cw * s
        for j in range(p):
            s = 0.0
            for k in range(m):
                s += omega[i, k] * omega[j, k]
            M[i, j] = decay * M[i, j] + cw * s
    return decay


@njit(cache=True, fastmath=False)
def frob2(omega):
    s = 0.0
    for v in omega.ravel():
        s += v * v
    return s


@njit(cache=True, fastmath=False)
def spectral_mixing(M, N, s, psi, saturate, calY):
    """Mixing of a symmetric positive semidefinite information pair ``(M, N)``; returns ``Delta``.

    With ``M = sum_i lambda_i v_i v_i^T`` (``lambda_i`` clipped at 0) and ``mu_i = s lambda_i``:

    * ``saturate`` (LS+D): ``Delta = prod_i mu_i / (mu_i + psi) = det(M) / det(M + psi I)``,
      ``calY = adj(M) N / det(M + psi I)``;
    * otherwise (DREM): ``Delta = prod_i mu_i = det(s M)``, ``calY = adj(s M) s N``.

    Both are ``calY = sum_i c_i v_i v_i^T N`` with ``c_i lambda_i = Delta``, so
    ``N = M G`` gives ``calY = Delta G`` to rounding. A positive definite ``M``
    whose determinant scaled to a unit diagonal is at least
    :data:`._fields.CHOLESKY_GATE` is mixed from its Cholesky factors
    (:func:`._fields.cholesky_mixing`), any other by Jacobi's eigen-decomposition
    (:func:`powerbalance.linalg.sym_eig_into`); both are accurate *relative* to
    the eigenvalues of a graded ``M``: measured on graded 2x2..5x5 matrices against
    50-digit arithmetic, ``Delta`` and ``calY`` to 1.1e-10 (Cholesky) and 1.7e-5
    (Jacobi, scaled determinants down to ~1e-30), where LAPACK's ``eigh`` (error
    ``eps ||M||`` per eigenvalue) was off by up to 2.4 %, and cofactors of an
    ill-conditioned ``M`` lose ``Delta`` entirely. A vanishing denominator (``psi`` underflowed with ``M`` singular)
    gives ``Delta = 0``, ``calY = 0``: no update, never NaN. The arithmetic is
    :func:`._fields.spectral_mixing_flat`, shared with the compiled engine.
    Above ``p = 12`` LAPACK's ``eigh`` is used instead (Jacobi's sweeps cost
    ~5 ms at ``p = 60`` against 0.5 ms; measured).
    """
    p = M.shape[0]
    if p <= _JACOBI_MAX:
        return spectral_mixing_flat(np.ascontiguousarray(M).ravel(), N, s, psi, saturate, p, calY,
                                    np.empty(2 * p * p + 2 * p))
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    return mix_from_eig(lam, np.ascontiguousarray(V).ravel(), N, s, psi, saturate, p, calY, np.empty(p))


# ----------------------------------------------------------------------------- first stages


@njit(cache=True, fastmath=False)
def ngd_first_stage(work, params, y, omega, dt, p, q, aux):
    """Normalised G+D: the G+D first stage with gain ``gamma_g / (1 + mu |Omega|_F^2)``.

    ``params = [gamma_g, gamma, PT, theta_g0 (p), mu]``. For held signals the
    normalised gain is a constant, so the step is the exact G+D step with
    ``dt / (1 + mu |Omega|_F^2)`` in the first stage.
    """
    if not (all_finite(y) and all_finite(omega)):
        return BAD_INPUT
    mu = params[2 + q * p + p]
    return gd_first_stage(work, params, y, omega, dt / (1.0 + mu * frob2(omega)), p, q, aux)


@njit(cache=True, fastmath=False)
def gd_mix(work, params, p, q, calY):
    """``Delta``, ``calY`` of the G+D layout ``[theta_g, Phi]`` (eq. (aydelt)) into ``calY``; returns ``Delta``."""
    theta_g = work[:p]
    Phi = work[p:p + p * p].reshape(p, p)
    delta, c = mixing(theta_g, Phi, params[2 + q * p:2 + q * p + p])
    for i in range(p):          # a loop, not calY[:] = c: no broadcasting checks to compile
        calY[i] = c[i]
    return delta


@njit(cache=True, fastmath=False)
def lsd_unpack(work, p):
    M = work[:p * p].reshape(p, p)
    N = work[p * p:p * p + p]
    return M, N


@njit(cache=True, fastmath=False)
def lsd_first_stage(work, params, y, omega, dt, p, q, aux):
    """LS+D: exact step of ``M' = -beta M + Omega Omega^T``, ``N' = -beta N + Omega Y``, ``psi' = -beta psi``.

    ``params = [beta, gamma, PT, theta_g0 (p), f0]``.
    """
    if not (all_finite(y) and all_finite(omega)):
        return BAD_INPUT
    beta = params[0]
    M, N = lsd_unpack(work, p)
    decay = information_step(M, N, y, omega, beta, dt, 1.0)
    work[p * p + p] *= decay
    aux[0] = spectral_mixing(M, N, 1.0, work[p * p + p], True, aux[1:1 + p])
    if not all_finite(aux[:1 + p]):
        return BAD_RESULT
    return OK


@njit(cache=True, fastmath=False)
def lsd_mix(work, params, p, q, calY):
    M, N = lsd_unpack(work, p)
    return spectral_mixing(M, N, 1.0, work[p * p + p], True, calY)


@njit(cache=True, fastmath=False)
def drem_first_stage(work, params, y, omega, dt, p, q, aux):
    """DREM (Kreisselmeier extension): exact step of ``Omega_e' = -a Omega_e + w Omega Omega^T``,
    ``Y_e' = -a Y_e + w Omega Y``, ``w = 1 / (1 + mu |Omega|_F^2)``.

    ``params = [a, gamma, PT, mu, s]``; ``Delta = det(s Omega_e)``.
    """
    if not (all_finite(y) and all_finite(omega)):
        return BAD_INPUT
    a = params[0]
    mu = params[2 + q * p]
    s = params[3 + q * p]
    M, N = lsd_unpack(work, p)
    information_step(M, N, y, omega, a, dt, 1.0 / (1.0 + mu * frob2(omega)))
    aux[0] = spectral_mixing(M, N, s, 0.0, False, aux[1:1 + p])
    if not all_finite(aux[:1 + p]):
        return BAD_RESULT
    return OK


@njit(cache=True, fastmath=False)
def drem_mix(work, params, p, q, calY):
    M, N = lsd_unpack(work, p)
    return spectral_mixing(M, N, params[3 + q * p], 0.0, False, calY)


# ----------------------------------------------------------------------------- compiled steps (protocol)


def make_mixing_step(first_stage, n1: int, p: int, q: int, G, G_jacobian=None, box_offset: int = -1):
    """Compile ``kernel(work, params, y, omega, dt, aux) -> status`` of a mixing estimator.

    One call does the exact first-stage step, the mixing, the exponential-Euler
    second stage and, when ``box_offset >= 0``, the projection onto the box whose
    ``[lower, upper, W]`` start at ``params[box_offset]``. ``G`` (and
    ``G_jacobian``) must be numba dispatchers. On a non-zero status ``work``
    may be partly advanced: callers pass a copy and keep it only on status 0.
    """
    jac = make_jacobian(G, G_jacobian)
    box = box_offset >= 0
    o_lo, o_hi, o_W = box_offset, box_offset + q, box_offset + 2 * q

    @njit
    def kernel(work, params, y, omega, dt, aux):
        status = first_stage(work, params, y, omega, dt, p, q, aux)
        if status != OK:
            return status
        th = work[n1:n1 + q].copy()
        G_hat = np.asarray(G(th), dtype=np.float64)
        J_G = np.asarray(jac(th, G_hat), dtype=np.float64)
        status = second_stage(work, params, n1, G_hat, J_G, dt, p, q, aux)
        if status != OK:
            return status
        if box:
            box_project(work[n1:n1 + q], params[o_lo:o_lo + q], params[o_hi:o_hi + q],
                        params[o_W:o_W + q * q].reshape(q, q))
        return OK

    return kernel


@njit(cache=True, fastmath=False)
def _mix3(state, buf, o_g0, o_aux):
    """:func:`._kernels.mixing_into` for ``p = 3`` on the flat G+D state, operation for operation (same bits),
    with ``theta_g0`` at ``buf[o_g0:]`` and ``calY`` written to ``buf[o_aux + 1:]``; returns ``Delta``.

    Inline cofactors on scalars: the call with reshaped views costs ~150 ns of a ~400 ns step (measured).
    """
    a, b, c = -state[3] + 1.0, -state[4], -state[5]
    d, e, f = -state[6], -state[7] + 1.0, -state[8]
    g, h, i = -state[9], -state[10], -state[11] + 1.0
    A00, A01, A02 = e * i - f * h, c * h - b * i, b * f - c * e
    A10, A11, A12 = f * g - d * i, a * i - c * g, c * d - a * f
    A20, A21, A22 = d * h - e * g, b * g - a * h, a * e - b * d
    delta = a * A00 + b * A10 + c * A20
    t0, t1, t2 = buf[o_g0], buf[o_g0 + 1], buf[o_g0 + 2]
    w0 = state[0] - state[3] * t0 - state[4] * t1 - state[5] * t2
    w1 = state[1] - state[6] * t0 - state[7] * t1 - state[8] * t2
    w2 = state[2] - state[9] * t0 - state[10] * t1 - state[11] * t2
    buf[o_aux + 1] = 0.0 + A00 * w0 + A01 * w1 + A02 * w2
    buf[o_aux + 2] = 0.0 + A10 * w0 + A11 * w1 + A12 * w2
    buf[o_aux + 3] = 0.0 + A20 * w0 + A21 * w1 + A22 * w2
    return delta


@njit(fastmath=False, inline="always")
def _sampled_norm2(y, omega, dt, p, safe):
    """``|omega|^2`` of the held signals of one ``update``, or -1.0 when ``omega`` is not of shape ``(p,)``, ``dt``
    not finite and positive, or ``|y|``, an ``|omega_i|`` or ``|omega|`` exceeds ``safe`` (NaN included)."""
    if omega.shape[0] != p or not (0.0 < dt < np.inf) or not abs(y) <= safe:
        return -1.0
    nrm2 = 0.0
    for i in range(p):
        if not abs(omega[i]) <= safe:
            return -1.0
        nrm2 += omega[i] * omega[i]
    if not nrm2 <= safe * safe:
        return -1.0
    return nrm2


#: signature of the entries of ``update``: ``(buf, y, omega, dt) -> status``; explicit, so that no other types compile
ENTRY_SIGNATURE = types.int64(types.float64[::1], types.float64, types.float64[:], types.float64)


def entry_layout(p: int, q: int, n1: int, n_params: int, gd: bool) -> dict:
    """Offsets in the one buffer an entry of ``update`` reads and writes (see :func:`make_gd_entry`).

    ``buf = [state (n1 + q), params (n_params), aux (1 + p), scratch...]``; the
    keys are the start of each part and ``size`` the length of the buffer.
    """
    n = n1 + q
    lay = {"state": 0, "params": n, "aux": n + n_params, "new": n + n_params + 1 + p}
    o = lay["new"] + n
    parts = (("mix", 2 * p * p), ("th", q), ("JG", p * q), ("gp", p), ("F", q), ("J", q * q), ("term", q),
             ("tmp", q), ("out", q)) if gd else (("y", 1), ("omega", p))
    for name, size in parts:
        lay[name] = o
        o += size
    lay["size"] = o
    return lay


def make_gd_entry(p: int, q: int, n_params: int, G, G_jacobian, box_offset: int, normalized: bool, safe: float):
    """Compile ``entry(buf, y, omega, dt) -> status``: one G+D (or normalised G+D) step for a float ``y``, the fast
    path of ``update``.

    ``buf`` (layout :func:`entry_layout`) holds the state, the constants
    ``params`` (those of :meth:`~.mixing.MixingEstimator.compiled_step`), ``aux = [Delta, calY]`` and every
    temporary of the step, so the step allocates nothing but what ``G`` (and ``G_jacobian``) return; one
    argument instead of seven also makes numba's dispatch cheaper (measured ~55 ns an array argument). The
    arithmetic is that of :func:`make_mixing_step` with :func:`._kernels.gd_first_stage` (or
    :func:`ngd_first_stage`), operation for operation, so both give the same numbers to the last bit.

    Returns BAD_INPUT, leaving ``buf`` untouched, when ``omega`` is not of shape ``(p,)``, ``dt`` is not finite
    and positive, ``|y|`` or an ``|omega_i|`` exceeds ``safe`` or ``|omega|^2`` exceeds ``safe^2`` (NaN
    included): the caller then takes the general path, which names the problem. BAD_RESULT when ``G``, its
    Jacobian or the new state is not finite (or ``G`` changes length); the state is then left unchanged too.
    """
    lay = entry_layout(p, q, p + p * p, n_params, True)
    n1 = p + p * p
    n = n1 + q
    o_par, o_aux, o_new, o_mix = lay["params"], lay["aux"], lay["new"], lay["mix"]
    o_th, o_JG, o_gp, o_F, o_J = lay["th"], lay["JG"], lay["gp"], lay["F"], lay["J"]
    o_term, o_tmp, o_out = lay["term"], lay["tmp"], lay["out"]
    o_PT, o_g0, o_mu = o_par + 2, o_par + 2 + q * p, o_par + 2 + q * p + p
    box = box_offset >= 0
    o_lo, o_hi, o_W = o_par + box_offset, o_par + box_offset + q, o_par + box_offset + 2 * q

    if G_jacobian is not None:
        @njit
        def fill_jacobian(buf, th):
            J_G = np.asarray(G_jacobian(th), dtype=np.float64)
            if J_G.shape[0] != p or J_G.shape[1] != q:
                return BAD_RESULT
            for i in range(p):
                for k in range(q):
                    buf[o_JG + i * q + k] = J_G[i, k]
            return OK
    else:
        @njit
        def fill_jacobian(buf, th):
            # central differences as ._kernels.fd_jacobian; G(th+) is copied out first, in case G returns th
            for k in range(q):
                tk = th[k]
                hk = 6.0554544523933395e-06 * max(1.0, abs(tk))  # eps ** (1/3)
                th[k] = tk + hk
                gp = np.asarray(G(th), dtype=np.float64)
                if gp.shape[0] != p:
                    th[k] = tk
                    return BAD_RESULT
                for i in range(p):
                    buf[o_gp + i] = gp[i]
                th[k] = tk - hk
                gm = np.asarray(G(th), dtype=np.float64)
                th[k] = tk
                if gm.shape[0] != p:
                    return BAD_RESULT
                for i in range(p):
                    buf[o_JG + i * q + k] = (buf[o_gp + i] - gm[i]) / (2.0 * hk)
            return OK

    def entry(buf, y, omega, dt):
        nrm2 = _sampled_norm2(y, omega, dt, p, safe)
        if nrm2 < 0.0:
            return BAD_INPUT
        new = buf[o_new:o_new + n]
        for i in range(n):
            new[i] = buf[i]
        h1 = dt / (1.0 + buf[o_mu] * nrm2) if normalized else dt
        # first stage, exact for held signals (powerbalance.linalg.exact_gradient_step, one column)
        if nrm2 != 0.0:
            c = -np.expm1(-(buf[o_par] * h1) * nrm2) / nrm2
            r = -y
            for i in range(p):
                r += omega[i] * new[i]
            for i in range(p):
                new[i] -= c * omega[i] * r
            for j in range(p):
                s = 0.0
                for i in range(p):
                    s += omega[i] * new[p + i * p + j]
                for i in range(p):
                    new[p + i * p + j] -= c * omega[i] * s
        if p == 3:
            delta = _mix3(new, buf, o_g0, o_aux)
        else:
            delta = mixing_into(new[:p], new[p:n1].reshape((p, p)), buf[o_g0:o_g0 + p],
                                buf[o_mix:o_mix + 2 * p * p].reshape((2, p, p)), buf[o_aux + 1:o_aux + 1 + p])
        buf[o_aux] = delta
        th = buf[o_th:o_th + q]
        for i in range(q):
            th[i] = new[n1 + i]
        G_hat = np.asarray(G(th), dtype=np.float64)
        if G_hat.shape[0] != p:
            return BAD_RESULT
        for i in range(p):
            if not np.isfinite(G_hat[i]):
                return BAD_RESULT
        if fill_jacobian(buf, th) != OK:
            return BAD_RESULT
        for i in range(p * q):
            if not np.isfinite(buf[o_JG + i]):
                return BAD_RESULT
        # second stage (._kernels.gd_second_stage): F of eq. (thet), J = -gamma Delta^2 P T dG/dtheta
        gamma = buf[o_par + 1]
        for i in range(q):
            s = 0.0
            for j in range(p):
                s += buf[o_PT + i * p + j] * (buf[o_aux + 1 + j] - delta * G_hat[j])
            buf[o_F + i] = gamma * delta * s
        cJ = -gamma * delta * delta
        norm = 0.0
        for i in range(q):
            for j in range(q):
                acc = 0.0
                for k in range(p):
                    acc += buf[o_PT + i * p + k] * buf[o_JG + k * q + j]
                buf[o_J + i * q + j] = cJ * acc
        for j in range(q):
            col = 0.0
            for i in range(q):
                col += abs(buf[o_J + i * q + j])
            norm = max(norm, col)
        if abs(dt) * norm <= 0.5:
            phi1_series_into(buf[o_J:o_J + q * q], buf[o_F:o_F + q], dt, buf[o_out:o_out + q],
                             buf[o_term:o_term + q], buf[o_tmp:o_tmp + q])
            for i in range(q):
                new[n1 + i] += buf[o_out + i]
        else:
            inc = phi1_times(buf[o_J:o_J + q * q].reshape((q, q)), buf[o_F:o_F + q], dt)
            for i in range(q):
                new[n1 + i] += inc[i]
        for i in range(n):
            if not np.isfinite(new[i]):
                return BAD_RESULT
        if box:
            box_project(new[n1:n], buf[o_lo:o_lo + q], buf[o_hi:o_hi + q], buf[o_W:o_W + q * q].reshape((q, q)))
        for i in range(n):
            buf[i] = new[i]
        return OK

    return njit(ENTRY_SIGNATURE)(entry)


def make_buffered_entry(kernel, p: int, q: int, n1: int, n_params: int, safe: float):
    """Compile ``entry(buf, y, omega, dt) -> status`` around ``kernel`` of :func:`make_mixing_step` for a float
    ``y``: the fast path of ``update`` of the mixing estimators without a :func:`make_gd_entry`.

    Same buffer (:func:`entry_layout`), checks and statuses as :func:`make_gd_entry`; the step runs on a copy of
    the state in the buffer, committed on status 0.
    """
    lay = entry_layout(p, q, n1, n_params, False)
    n = n1 + q
    o_par, o_aux, o_new, o_y, o_om = lay["params"], lay["aux"], lay["new"], lay["y"], lay["omega"]

    def entry(buf, y, omega, dt):
        if _sampled_norm2(y, omega, dt, p, safe) < 0.0:
            return BAD_INPUT
        for i in range(p):
            buf[o_om + i] = omega[i]
        buf[o_y] = y
        new = buf[o_new:o_new + n]
        for i in range(n):
            new[i] = buf[i]
        status = kernel(new, buf[o_par:o_par + n_params], buf[o_y:o_y + 1], buf[o_om:o_om + p].reshape((p, 1)),
                        dt, buf[o_aux:o_aux + 1 + p])
        if status != OK:
            return status
        for i in range(n):
            buf[i] = new[i]
        return OK

    return njit(ENTRY_SIGNATURE)(entry)


@njit(cache=True, fastmath=False)
def gradient_step(work, params, y, omega, dt, aux):
    """The gradient estimator's step (eq. (graest)) in the compiled-step protocol; ``params = [gamma]``."""
    return gradient_update(work, params[0], y, omega, dt)
