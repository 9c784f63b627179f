"""Simulation of a model along a log's inputs, with forward sensitivities (compiled).

Integrates ``x' = f(x, theta) + g(x, theta) u_p(t)`` (eq. (sys)) over the
log's own time stamps with the classical fourth-order Runge-Kutta method,
``u_p`` between samples the cubic through the four neighbouring samples (a
sampled smooth signal), linear (first-order hold) or held (zero-order hold, a DAC), and optionally the sensitivities

``S_theta' = (df/dx) S_theta + df/dtheta``, ``S_theta(0) = 0``;
``S_0' = (df/dx) S_0``, ``S_0(0) = I``,

so that one pass gives the prediction and the Jacobian of an output-error
criterion in ``(theta, x(0))``. Each log step is split into ``substeps``
equal steps chosen from the spectral radius of ``df/dx`` along the log
(``rho h <= 0.2``: RK4's error is then ``~ (rho h)^4 / 120`` per unit of
``rho t``, far below measurement noise). A run that goes non-finite stops
and reports the row.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit, types
from numba.core.errors import NumbaExperimentalFeatureWarning

__all__ = ["simulate_log", "choose_substeps", "SimulationError"]

MAX_SUBSTEPS = 400


class SimulationError(RuntimeError):
    """The model's simulation along the log went non-finite."""


_V1 = types.float64[::1]
_V2 = types.float64[:, ::1]
#: ``rhs_into(x, u_p, theta, out)``: writes ``col(f + g u_p, df/dx, df/dtheta)`` into ``out``
RHS_TYPE = types.FunctionType(types.void(_V1, _V1, _V1, _V1))


@njit(cache=True)
def _field(rhs, z, w, theta, n, q, sens, xb, v, out):
    for i in range(n):
        xb[i] = z[i]
    rhs(xb, w, theta, v)
    for i in range(n):
        out[i] = v[i]
    if not sens:
        return
    jx = n
    jt = n + n * n
    s_th = n
    s_0 = n + n * q
    for i in range(n):
        for j in range(q):
            acc = v[jt + i * q + j]
            for k in range(n):
                acc += v[jx + i * n + k] * z[s_th + k * q + j]
            out[s_th + i * q + j] = acc
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += v[jx + i * n + k] * z[s_0 + k * n + j]
            out[s_0 + i * n + j] = acc


@njit(cache=True)
def _inputs_at(t, U, r, a, hold, w):
    """``u_p`` at ``t_r + a (t_{r+1} - t_r)``: held (0), linear (1) or cubic through 4 neighbouring samples (2)."""
    N = t.shape[0]
    if hold == 0:
        for j in range(U.shape[1]):
            w[j] = U[r, j]
        return
    if hold == 1:
        for j in range(U.shape[1]):
            w[j] = U[r, j] + a * (U[r + 1, j] - U[r, j])
        return
    tau = t[r] + a * (t[r + 1] - t[r])
    i0 = min(max(r - 1, 0), N - 4)
    for j in range(U.shape[1]):
        w[j] = 0.0
    for k in range(i0, i0 + 4):
        c = 1.0
        for m in range(i0, i0 + 4):
            if m != k:
                c *= (tau - t[m]) / (t[k] - t[m])
        for j in range(U.shape[1]):
            w[j] += c * U[k, j]


def _rk4_py(rhs, t, U, x0, theta, substeps, sens, hold, Z):
    N = t.shape[0]
    n = x0.shape[0]
    q = theta.shape[0]
    m = Z.shape[1]
    z = np.zeros(m)
    z[:n] = x0
    if sens:
        for i in range(n):
            z[n + n * q + i * n + i] = 1.0
    k1 = np.empty(m)
    k2 = np.empty(m)
    k3 = np.empty(m)
    k4 = np.empty(m)
    tmp = np.empty(m)
    xb = np.empty(n)
    v = np.empty(n + n * n + n * q)
    w = np.empty(U.shape[1])
    Z[0, :] = z
    for r in range(N - 1):
        dt = t[r + 1] - t[r]
        h = dt / substeps
        for s in range(substeps):
            _inputs_at(t, U, r, s / substeps, hold, w)
            _field(rhs, z, w, theta, n, q, sens, xb, v, k1)
            _inputs_at(t, U, r, (s + 0.5) / substeps, hold, w)
            for i in range(m):
                tmp[i] = z[i] + 0.5 * h * k1[i]
            _field(rhs, tmp, w, theta, n, q, sens, xb, v, k2)
            for i in range(m):
                tmp[i] = z[i] + 0.5 * h * k2[i]
            _field(rhs, tmp, w, theta, n, q, sens, xb, v, k3)
            _inputs_at(t, U, r, (s + 1.0) / substeps, hold, w)
            for i in range(m):
                tmp[i] = z[i] + h * k3[i]
            _field(rhs, tmp, w, theta, n, q, sens, xb, v, k4)
            for i in range(m):
                z[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(m):
            if not math.isfinite(z[i]):
                return r + 1
        Z[r + 1, :] = z
    return -1


_RK4 = []


def _rk4():
    """The RK4 loop, compiled once for every model (the model is a first-class function argument; disk cache)."""
    if not _RK4:
        sig = types.int64(RHS_TYPE, _V1, _V2, _V1, _V1, types.int64, types.boolean, types.int64, _V2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
            _RK4.append(njit(sig, cache=True)(_rk4_py))
    return _RK4[0]


def choose_substeps(rhs, t, x, u_p, theta, *, rows: int = 200) -> int:
    """RK4 substeps per log step so that ``rho(df/dx) h <= 0.2`` at sampled rows of the log."""
    n, q = x.shape[1], len(theta)
    v = np.empty(n + n * n + n * q)
    idx = np.unique(np.linspace(0, x.shape[0] - 1, min(rows, x.shape[0])).astype(int))
    rho = 0.0
    theta = np.asarray(theta, dtype=float)
    for k in idx:
        rhs(np.ascontiguousarray(x[k]), np.ascontiguousarray(u_p[k]), theta, v)
        J = v[n:n + n * n].reshape(n, n)
        if np.all(np.isfinite(J)):
            rho = max(rho, float(np.max(np.abs(np.linalg.eigvals(J)))))
    h = float(np.max(np.diff(t)))
    return int(min(MAX_SUBSTEPS, max(1, math.ceil(rho * h / 0.2))))


def simulate_log(rhs, t, u_p, x0, theta, *, substeps: int = 1, sensitivities: bool = False, hold: int = 2):
    """Simulate the model along the log's inputs.

    Parameters
    ----------
    rhs : ``rhs_into`` kernel of :meth:`Problem.rhs_kernel` (:data:`RHS_TYPE`)
    t : ndarray (N,)
    u_p : ndarray (N, n_p)      ports, linear between samples
    x0 : ndarray (n,)
    theta : ndarray (q,)
    substeps : int
    sensitivities : bool
    hold : {2, 1, 0}
        Inputs between samples: the cubic through the four neighbouring samples (2, a sampled smooth
        signal: error ``~ 0.023 h^4 u`` at mid-step), linear (1, first-order hold) or held (0, a DAC).

    Returns
    -------
    x : ndarray (N, n)
    S_theta : ndarray (N, n, q) or None     ``dx/dtheta``
    S_0 : ndarray (N, n, n) or None         ``dx/dx(0)``

    Raises
    ------
    SimulationError
        When the state goes non-finite (the row is named).
    """
    def arr(a):   # the compiled loop takes writable C arrays (pandas hands out read-only views)
        return np.require(a, dtype=float, requirements=["C", "W"])

    x0, theta, t, u_p = arr(x0), arr(theta), arr(t), arr(u_p)
    n, q = x0.shape[0], theta.shape[0]
    width = n + n * q + n * n if sensitivities else n
    Z = np.empty((t.shape[0], width))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
        bad = _rk4()(rhs, t, u_p, x0, theta, int(substeps), bool(sensitivities), int(hold), Z)
    if bad >= 0:
        raise SimulationError(f"simulation at theta = {theta.tolist()} went non-finite at row {bad} "
                              f"(t = {t[bad]:.6g})")
    x = Z[:, :n]
    if not sensitivities:
        return x, None, None
    return x, Z[:, n:n + n * q].reshape(-1, n, q), Z[:, n + n * q:].reshape(-1, n, n)
