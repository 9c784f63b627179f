"""Compiled kernels of the estimators' equations.

One implementation of each equation, used by both faces of an estimator:
the continuous-time vector field (closed-loop simulation) and the exact
sampled-data step (``update``). State layouts:

* G+D: ``[theta_g (p), Phi (p*p, row major), theta_hat (q)]``
* gradient: ``[Theta_hat (p)]``

``params`` of G+D: ``[gamma_g, gamma, PT (q*p, row major), theta_g0 (p)]``.
Kernels return a status: 0 ok, 1 non-finite input, 2 non-finite result (the
state is then left unchanged by the caller).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..linalg import det_adj, det_adj_into, exact_gradient_step, phi1_times

OK, BAD_INPUT, BAD_RESULT = 0, 1, 2


@njit(cache=True, fastmath=False)
def all_finite(a):
    for v in a.ravel():
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True, fastmath=False)
def mixing(theta_g, Phi, theta_g0):
    """``Delta = det(I - Phi)`` and ``calY = adj(I - Phi)(theta_g - Phi theta_g0)`` (eq. (aydelt))."""
    p = Phi.shape[0]
    calY = np.empty(p)
    delta = mixing_into(theta_g, Phi, theta_g0, np.empty((2, p, p)), calY)
    return delta, calY


@njit(cache=True, fastmath=False)
def mixing_into(theta_g, Phi, theta_g0, work, calY):
    """:func:`mixing` without allocation: ``work`` is a (2, p, p) scratch array; returns ``Delta``."""
    p = Phi.shape[0]
    I_Phi = work[0]
    adj = work[1]
    for i in range(p):
        for j in range(p):
            I_Phi[i, j] = -Phi[i, j]
        I_Phi[i, i] += 1.0
    delta = det_adj_into(I_Phi, adj)
    for i in range(p):
        s = 0.0
        for j in range(p):
            w = theta_g[j]
            for k in range(p):
                w -= Phi[j, k] * theta_g0[k]
            s += adj[i, j] * w
        calY[i] = s
    return delta


@njit(cache=True, fastmath=False)
def second_stage_field(delta, calY, G_hat, PT, gamma):
    """Right-hand side of eq. (thet): ``gamma P T Delta (calY - Delta G(theta_hat))``."""
    q, p = PT.shape
    out = np.empty(q)
    second_stage_field_into(delta, calY, G_hat, PT.ravel(), q, gamma, out)
    return out


@njit(cache=True, fastmath=False)
def second_stage_field_into(delta, calY, G_hat, PT, q, gamma, out):
    """:func:`second_stage_field` writing into ``out`` (q,); ``PT`` flat, ``(q, p)`` row-major."""
    p = PT.shape[0] // q
    for i in range(q):
        s = 0.0
        for j in range(p):
            s += PT[i * p + j] * (calY[j] - delta * G_hat[j])
        out[i] = gamma * delta * s


#: :func:`second_stage_field_into` inlined at numba IR level where it is called: the compiled engine's generated
#: model evaluates it at every field evaluation (~4 000 a circuit run), where the call with its four array slices
#: cost more than its ``q p`` multiply-adds. The same function, the caller's (no) fastmath.
second_stage_field_inline = njit(fastmath=False, inline="always")(second_stage_field_into.py_func)


@njit(cache=True, fastmath=False)
def gradient_field_into(theta, y, omega, m, gamma, out):
    """Right-hand side of eq. (graest), ``gamma Omega (y - Omega^T theta)``, into ``out``; ``omega`` flat ``(p, m)``."""
    p = theta.shape[0]
    for i in range(p):
        out[i] = 0.0
    for k in range(m):
        r = y[k]
        for i in range(p):
            r -= omega[i * m + k] * theta[i]
        for i in range(p):
            out[i] += gamma * omega[i * m + k] * r


@njit(cache=True, fastmath=False)
def first_stage_field(theta_g, Phi, y, omega, gamma_g, d_theta_g, d_Phi):
    """Right-hand sides of eqs. (thegt), (phit): ``gamma_g Omega (y - Omega^T theta_g)``, ``-gamma_g Omega Omega^T Phi``.

    ``omega`` has shape (p, m), ``y`` shape (m,); ``d_Phi`` may have any
    number of columns (it is ``Omega Omega^T`` applied column by column).
    The gradient estimator of eq. (graest) is the same field without ``Phi``.
    """
    p, m = omega.shape
    for i in range(p):
        d_theta_g[i] = 0.0
    for k in range(m):
        r = y[k]
        for i in range(p):
            r -= omega[i, k] * theta_g[i]
        for i in range(p):
            d_theta_g[i] += gamma_g * omega[i, k] * r
    nphi = Phi.shape[1]
    for j in range(nphi):
        for i in range(p):
            d_Phi[i, j] = 0.0
        for k in range(m):
            s = 0.0
            for i in range(p):
                s += omega[i, k] * Phi[i, j]
            for i in range(p):
                d_Phi[i, j] -= gamma_g * omega[i, k] * s


@njit(cache=True, fastmath=False)
def gd_unpack(state, p, q):
    theta_g = state[:p]
    Phi = state[p:p + p * p].reshape(p, p)
    theta_hat = state[p + p * p:p + p * p + q]
    return theta_g, Phi, theta_hat


@njit(cache=True, fastmath=False)
def gd_params(params, p, q):
    gamma_g = params[0]
    gamma = params[1]
    PT = params[2:2 + q * p].reshape(q, p)
    theta_g0 = params[2 + q * p:2 + q * p + p]
    return gamma_g, gamma, PT, theta_g0


@njit(cache=True, fastmath=False)
def gd_first_stage(work, params, y, omega, dt, p, q, aux):
    """Exact step of eqs. (thegt), (phit) on ``work``; ``aux = [Delta, calY...]`` after the step."""
    if not (all_finite(y) and all_finite(omega)):
        return BAD_INPUT
    gamma_g, gamma, PT, theta_g0 = gd_params(params, p, q)
    theta_g, Phi, theta_hat = gd_unpack(work, p, q)
    exact_gradient_step(theta_g, Phi, y, omega, gamma_g * dt)
    delta, calY = mixing(theta_g, Phi, theta_g0)
    aux[0] = delta
    aux[1:1 + p] = calY
    return OK


@njit(cache=True, fastmath=False)
def gd_second_stage(work, params, G_hat, J_G, dt, p, q, aux):
    """Exponential-Euler step of eq. (thet) with ``Delta``, ``calY`` held at their new values.

    ``theta_hat+ = theta_hat + h phi_1(h J) F`` with ``F`` the field of eq. (thet)
    and ``J = -gamma Delta^2 P T dG/dtheta``: for ``Delta``, ``calY`` frozen over
    the step exact when ``T G`` is affine in ``theta`` (both examples of the
    paper), a Newton step as ``h -> inf``, and exactly zero when ``Delta = 0``.
    Over a step of held ``(y, omega)`` the first stage moves ``Delta`` and
    ``calY``, so the step is first order in ``h`` (README, "Numerics").
    """
    if not (all_finite(G_hat) and all_finite(J_G)):
        return BAD_RESULT
    gamma_g, gamma, PT, theta_g0 = gd_params(params, p, q)
    theta_g, Phi, theta_hat = gd_unpack(work, p, q)
    delta = aux[0]
    calY = aux[1:1 + p]
    F = second_stage_field(delta, calY, G_hat, PT, gamma)
    J = np.empty((q, q))            # -gamma Delta^2 P T dG/dtheta, in loops: no BLAS call for a few entries
    c = -gamma * delta * delta
    for i in range(q):
        for j in range(q):
            acc = 0.0
            for k in range(p):
                acc += PT[i, k] * J_G[k, j]
            J[i, j] = c * acc
    theta_hat += phi1_times(J, F, dt)
    if not all_finite(work):
        return BAD_RESULT
    return OK


@njit(cache=True, fastmath=False)
def fd_jacobian(G, theta, G0):
    """Central-difference Jacobian of a compiled map ``G`` at ``theta``."""
    q = theta.shape[0]
    p = G0.shape[0]
    J = np.empty((p, q))
    th = theta.copy()
    for k in range(q):
        hk = 6.0554544523933395e-06 * max(1.0, abs(theta[k]))  # eps ** (1/3)
        th[k] = theta[k] + hk
        gp = G(th)
        th[k] = theta[k] - hk
        gm = G(th)
        th[k] = theta[k]
        for i in range(p):          # in loops: no temporaries (each an allocation, the cost of a small step)
            J[i, k] = (gp[i] - gm[i]) / (2.0 * hk)
    return J


def make_jacobian(G, G_jacobian=None):
    """Compiled ``jac(theta, G0) -> dG/dtheta``: the user's Jacobian, or forward differences of ``G``."""
    if G_jacobian is None:
        @njit
        def jac(theta, G0):
            return fd_jacobian(G, theta, G0)
    else:
        @njit
        def jac(theta, G0):
            return G_jacobian(theta)
    return jac


def make_fused_update(G, G_jacobian=None):
    """Compile one G+D ``update`` for a compiled map ``G`` (and optional Jacobian).

    The whole step (first stage, mixing, second stage) runs in one call.
    """
    jac = make_jacobian(G, G_jacobian)

    @njit
    def update(work, params, y, omega, dt, p, q, aux):
        status = gd_first_stage(work, params, y, omega, dt, p, q, aux)
        if status != OK:
            return status
        th = work[p + p * p:p + p * p + q].copy()
        G_hat = np.asarray(G(th), dtype=np.float64)
        J_G = np.asarray(jac(th, G_hat), dtype=np.float64)
        return gd_second_stage(work, params, G_hat, J_G, dt, p, q, aux)

    return update


@njit(cache=True, fastmath=False)
def gradient_update(work, gamma, y, omega, dt):
    """Exact step of the gradient estimator eq. (graest) with held signals."""
    if not (all_finite(y) and all_finite(omega)):
        return BAD_INPUT
    empty = np.empty((work.shape[0], 0))
    exact_gradient_step(work, empty, y, omega, gamma * dt)
    if not all_finite(work):
        return BAD_RESULT
    return OK
