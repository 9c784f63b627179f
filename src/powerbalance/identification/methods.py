"""Estimation methods on a log: PBEP least squares, instrumental variables, second stage, output error.

* **Least squares on the PBEP** (Proposition 1, eq. (lre)): ``G_hat = argmin sum |Y - Omega^T G|^2``,
  linear in ``G``, no start needed. Under measurement noise it is biased
  (errors in variables: ``Omega`` holds filtered products of noisy states).
* **Instrumental variables** (the bootstrap / iterated IV of the SRIVC family,
  Young 1976; Garnier & Wang 2008): the instruments ``Z`` are the regressor
  rebuilt from a noise-free simulation of the model at the current estimate,
  ``G_hat = (Z^T Omega)^{-1} Z^T Y``, iterated. The noise in ``Omega`` and ``Y``
  is uncorrelated with ``Z``; what is left is the mean of even powers of the
  noise (``E[n^2] = sigma^2`` in a low-pass channel), a bias of order ``sigma^2``.
* **Second stage**: ``theta`` from ``G_hat`` when ``G`` is not a plain
  relabelling of ``theta``: ``min (G(theta) - G_hat)^T W (G(theta) - G_hat)``
  with ``W = cov(G_hat)^{-1}`` and the parameter bounds.
* **Output error** (the criterion of ``nlgreyest``): ``min sum_i |x_i - x_sim,i(theta, x0)|^2 / sigma_i^2``
  over ``theta`` and ``x(0)``, Gauss-Newton with forward sensitivities
  (:mod:`.simulation`), started from the IV estimate. It is consistent under
  white measurement noise and gives the covariance ``s^2 (J^T J)^{-1}``.

References
----------
P. C. Young, "Some observations on instrumental variable methods of time-series analysis",
Int. J. Control 23(5), 1976. H. Garnier and L. Wang (eds.), *Identification of Continuous-time
Models from Sampled Data*, Springer 2008. L. Ljung, *System Identification: Theory for the User*, 1999.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from ..filterbank import filter_bank
from .simulation import SimulationError, choose_substeps, simulate_log

__all__ = ["Fit", "regression_from_log", "least_squares_G", "instrumental_G", "second_stage", "output_error",
           "noise_std", "IdentificationError"]

N_BATCHES = 40


class IdentificationError(ValueError):
    """The data cannot give the asked-for estimate (e.g. parameters it cannot separate)."""


class ModelMismatchWarning(UserWarning):
    """The fitted model leaves residuals well above the measurement noise: units, signs, delays, missing terms."""


@dataclass
class Fit:
    """One linear estimate of ``G`` with its covariance and the regression it came from."""

    G: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    info: np.ndarray          # the (scaled) information matrix Omega^T Omega, or Z^T Omega for IV
    kind: str


def noise_std(x: np.ndarray) -> np.ndarray:
    """Per-column white-noise level from fourth differences: ``std(D4 x) / sqrt(70)``.

    White noise of variance ``sigma^2`` gives the fourth difference ``D4`` the
    variance ``70 sigma^2`` (70 is the sum of the squared binomial coefficients
    1, 4, 6, 4, 1); a signal smooth at the sample rate contributes ``h^4`` times
    its fourth derivative, e.g. ``2.5e-8`` of its amplitude for a 2 Hz line
    sampled at 1 kHz, so noise-free logs read as such.
    """
    d4 = x[4:] - 4.0 * x[3:-1] + 6.0 * x[2:-2] - 4.0 * x[1:-3] + x[:-4]
    return np.sqrt(np.mean(d4 ** 2, axis=0) / 70.0)


def regression_from_log(problem, t, x, u_p, y_p):
    """``(Y (N,), Omega (N, p))`` of the PBEP (eq. (dynext)) for whole columns, filters exact between samples."""
    low, high = problem.inputs(x, u_p, y_p)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        rows = np.flatnonzero(~(np.all(np.isfinite(low), axis=1) & np.all(np.isfinite(high), axis=1)))
        raise IdentificationError(f"regressor: non-finite phi or b at {rows.size} row(s) of the log, the first "
                                  f"at row {int(rows[0])} (a function of the model is undefined there)")
    return _filtered(problem, t, low, high)


def _batch_cov(g: np.ndarray) -> np.ndarray:
    """Covariance of ``sum_k g_k`` by batch means (the filtered residuals are correlated over ~1/lam)."""
    N = g.shape[0]
    B = min(N_BATCHES, max(2, N // 10))
    L = N // B
    sums = g[:B * L].reshape(B, L, -1).sum(axis=1) * (N / (B * L))   # the last N - B L rows are left out
    dev = sums - sums.mean(axis=0)
    return B / (B - 1) * dev.T @ dev


def least_squares_G(Y, Omega) -> Fit:
    """Batch least squares on eq. (lre), columns scaled; covariance by batch means (sandwich)."""
    scale = np.sqrt(np.sum(Omega ** 2, axis=0))
    scale[scale == 0.0] = 1.0
    A = Omega / scale
    sol, *_ = np.linalg.lstsq(A, Y, rcond=None)
    G = sol / scale
    e = Y - Omega @ G
    M = Omega.T @ Omega
    Minv = np.linalg.pinv(M)
    C = _batch_cov(Omega * e[:, None])
    return Fit(G, Minv @ C @ Minv.T, e, M, "least squares")


def instrumental_G(Y, Omega, Z) -> Fit:
    """IV estimate ``(Z^T Omega)^{-1} Z^T Y`` with the sandwich covariance (batch means)."""
    A = Z.T @ Omega
    G = np.linalg.solve(A, Z.T @ Y)
    e = Y - Omega @ G
    Ainv = np.linalg.inv(A)
    C = _batch_cov(Z * e[:, None])
    return Fit(G, Ainv @ C @ Ainv.T, e, A, "instrumental variables")


def _whitener(cov, G):
    scale = np.maximum(np.abs(G), 1e-12 * max(1.0, float(np.max(np.abs(G)))))
    Cs = cov / np.outer(scale, scale)
    w, V = np.linalg.eigh(0.5 * (Cs + Cs.T))
    w = np.maximum(w, 1e-12 * max(float(w.max()), 1e-300))
    return (V / np.sqrt(w)).T / scale


def _inside(v, lo, hi):
    """``v`` moved strictly inside the bounds (least_squares starts must be feasible)."""
    pad = 1e-9 * np.maximum(1.0, np.where(np.isfinite(lo), np.abs(lo), 0.0) + np.where(np.isfinite(hi), np.abs(hi), 0.0))
    return np.minimum(np.maximum(np.asarray(v, dtype=float), lo + pad), hi - pad)


def second_stage(problem, fit: Fit, starts) -> np.ndarray:
    """``theta`` from ``G_hat``: bounded nonlinear least squares weighted by ``cov(G_hat)^{-1}``, best of ``starts``."""
    L = _whitener(fit.cov, fit.G)
    lo, hi = problem.bounds

    def res(th):
        return L @ (problem.G(th) - fit.G)

    def jac(th):
        return L @ problem.G_jacobian(th)

    best = None
    floor = 1e-24 * max(1.0, float(np.sum((L @ fit.G) ** 2)))
    for th0 in starts:
        if best is not None and best.cost <= floor:   # an exact fit (p = q, G invertible): nothing to improve
            break
        th0 = _inside(th0, lo, hi)
        try:
            sol = scipy.optimize.least_squares(res, th0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                                               xtol=1e-13, ftol=1e-13, gtol=1e-13, max_nfev=400)
        except (ValueError, FloatingPointError):
            continue
        if np.all(np.isfinite(sol.x)) and (best is None or sol.cost < best.cost):
            best = sol
    if best is None:
        raise IdentificationError("second stage: no start gave a finite theta from G_hat")
    return best.x


def default_starts(problem, fit: Fit, previous=None, n_random: int = 6, seed: int = 0):
    """Starts of the second stage: the previous estimate, ``G_hat``'s entries that are plain parameters, log-random."""
    starts = []
    if previous is not None:
        starts.append(np.asarray(previous, dtype=float))
    base = np.ones(problem.q)
    lo, hi = problem.bounds
    for k, name in enumerate(problem.params):
        if name in problem.G_names:
            base[k] = fit.G[problem.G_names.index(name)]
        elif np.isfinite(lo[k]) and np.isfinite(hi[k]):
            base[k] = 0.5 * (lo[k] + hi[k])
    starts.append(base)
    rng = np.random.default_rng(seed)
    for _ in range(n_random):
        starts.append(base * np.exp(rng.uniform(-1.5, 1.5, problem.q)))
    return starts


def instruments(problem, t, u_p, x0, theta, substeps, sigma=None, draws: int = 8, seed: int = 0, hold: int = 2):
    """Instruments for the IV step, and the noise-induced shift of the measured regression.

    ``Z`` is the PBEP regressor rebuilt from a noise-free simulation ``x_s`` at
    ``theta``. With measurement noise ``n`` (white, independent per state, level
    ``sigma``), the measured ``phi(x + n)`` has mean ``phi(x) + b(x)``, with
    ``b(x) = E[phi(x + n)] - phi(x)`` (e.g. ``sigma^2`` for ``x^2``); ``b`` is
    correlated with ``Z``, so IV alone keeps a bias of order ``sigma^2``. It is
    estimated here by Monte Carlo at ``x_s`` (``draws`` noise draws) and
    filtered like the regressor: ``(dY, dOmega)`` to subtract from the measured
    ``(Y, Omega)`` (bias-compensated IV).

    Returns
    -------
    Z : (N, p)    instruments
    x_s : (N, n)  the simulation
    dY, dOmega : (N,), (N, p) or None   noise-induced shift (None without ``sigma``)
    """
    rhs = problem.rhs_kernel()
    xs, _, _ = simulate_log(rhs, t, u_p, x0, theta, substeps=substeps, hold=hold)
    ys = problem.predicted_outputs(xs, u_p, theta)
    if ys is None:
        raise IdentificationError("instruments: the supply uses measured outputs that the model does not predict "
                                  "(give outputs= as expressions)")
    Ys, Z = regression_from_log(problem, t, xs, u_p, ys)
    if sigma is None or not np.any(sigma > 0):
        return Z, xs, None, None
    rng = np.random.default_rng(seed)
    low = high = 0.0
    for _ in range(draws):
        lo_k, hi_k = problem.inputs(xs + rng.standard_normal(xs.shape) * sigma, u_p, ys)
        low, high = low + lo_k / draws, high + hi_k / draws
    lo0, hi0 = problem.inputs(xs, u_p, ys)
    dY, dOmega = _filtered(problem, t, low - lo0, high - hi0)
    return Z, xs, dY, dOmega


def _filtered(problem, t, low, high):
    v = np.hstack([low, high])
    mask = np.r_[np.zeros(low.shape[1], bool), np.ones(high.shape[1], bool)]
    out = filter_bank(problem.filter, t, v, mask)
    Y, Omega = problem.regression.assemble_many(out[:, :low.shape[1]], out[:, low.shape[1]:])
    return Y[:, 0], Omega[:, :, 0]


@dataclass
class OEResult:
    theta: np.ndarray
    x0: np.ndarray
    cov: np.ndarray           # (q + n, q + n) of (theta, x0)
    x_sim: np.ndarray
    sigma: np.ndarray
    jacobian: np.ndarray      # weighted, (N n, q + n)
    nfev: int
    message: str
    cost: float


def output_error(problem, t, x, u_p, theta0, x0, sigma, *, substeps, fit_x0: bool = True,
                 max_nfev: int = 60, hold: int = 2) -> OEResult:
    """Output-error refinement (Gauss-Newton / trust region with forward sensitivities) from ``theta0``."""
    rhs = problem.rhs_kernel()
    q, n = problem.q, x.shape[1]
    sigma = np.maximum(np.asarray(sigma, dtype=float), 1e-12 * np.maximum(np.std(x, axis=0), 1e-300))
    lo, hi = problem.bounds
    lo_all = np.r_[lo, np.full(n, -np.inf)] if fit_x0 else lo
    hi_all = np.r_[hi, np.full(n, np.inf)] if fit_x0 else hi
    cache = {}

    def run(pv):
        key = pv.tobytes()
        if key not in cache:
            cache.clear()
            th = pv[:q]
            x0v = pv[q:] if fit_x0 else x0
            try:
                xs, Sth, S0 = simulate_log(rhs, t, u_p, x0v, th, substeps=substeps, sensitivities=True, hold=hold)
            except SimulationError:
                cache[key] = None
                return None
            r = ((xs - x) / sigma).ravel()
            J = Sth / sigma[None, :, None]
            if fit_x0:
                J = np.concatenate([J, S0 / sigma[None, :, None]], axis=2)
            cache[key] = (r, J.reshape(-1, J.shape[2]), xs)
        return cache[key]

    def fun(pv):
        out = run(pv)
        return np.full(x.size, 1e150) if out is None else out[0]

    def jac(pv):
        out = run(pv)
        return np.zeros((x.size, pv.size)) if out is None else out[1]

    p0 = np.r_[theta0, x0] if fit_x0 else np.asarray(theta0, dtype=float)
    p0 = _inside(p0, lo_all, hi_all)
    if run(p0) is None:
        raise IdentificationError(
            f"output error: the model simulated along the log's inputs from theta = "
            f"{[float(v) for v in theta0]} (the least-squares / IV estimate) goes non-finite; the log may not "
            "excite the system enough for the regression to give a usable start (see the excitation of "
            "method='ls'), or the model is unstable there")
    sol = scipy.optimize.least_squares(fun, p0, jac=jac, bounds=(lo_all, hi_all), method="trf", x_scale="jac",
                                       xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=max_nfev)
    r, J, xs = run(sol.x)
    dof = max(r.size - sol.x.size, 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    if not fit_x0:
        full = np.zeros((q + n, q + n))
        full[:q, :q] = cov
        cov = full
    x0_hat = sol.x[q:] if fit_x0 else np.asarray(x0, dtype=float)
    return OEResult(sol.x[:q].copy(), x0_hat.copy(), cov, xs, sigma * np.sqrt(s2), J, int(sol.nfev),
                    str(sol.message), float(sol.cost))


__all__ += ["OEResult", "default_starts", "instruments", "choose_substeps"]
