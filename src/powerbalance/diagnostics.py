"""Excitation diagnostics (assumption A7) and the stall detector.

Assumption A7 asks for *interval excitation*: ``int_0^{t_c} Omega Omega^T ds >= C_c I_p``
for some ``t_c``, ``C_c > 0`` (the paper writes ``I_q``; ``Omega`` lives in
``R^p``). What the second stage of the mixing estimators actually sees is the
scalar ``Delta(t)``: the error obeys ``e' = -gamma Delta^2 P T (G(theta_hat) - G(theta))``,
so with ``rho`` the monotonicity constant of A4 it shrinks at least like
``exp(-rho int_0^t gamma Delta^2 ds)``. This module measures, for any run or
any record ``(t, Omega)``:

* ``Delta(t)`` and the *effective rate* ``gamma Delta(t)^2`` (1/s);
* ``lambda_min(int_{t-w}^t Omega Omega^T ds)``, the excitation over a sliding window ``w``;
* ``lambda_min(int_0^t Omega Omega^T ds)`` and the first time ``t_c`` at which
  it reaches a level ``C_c`` (A7's ``t_c``);
* a stall detector: :func:`detect_stall` flags a run whose rate stayed below a
  threshold over a trailing interval *and* whose accumulated rate (the
  "contraction budget" ``int gamma Delta^2 dt``, the exponent above with
  ``rho = 1``) is too small to have converged. :func:`powerbalance.simulate`
  runs it on every result (``result.stall``) and emits a
  :class:`StalledEstimatorWarning`.

For the gradient estimator (no ``Delta``) the rate is ``gamma lambda_min`` of the
windowed mean of ``Omega Omega^T``, the rate that the gradient error is
guaranteed to decay at.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np

from ._stack import user_stacklevel
from ._validation import finite_array, positive_scalar, real_array, reject_unknown

__all__ = ["StalledEstimatorWarning", "StallCriterion", "StallReport", "ExcitationDiagnostics",
           "windowed_gram", "cumulative_gram", "lambda_min_window", "excitation_time", "effective_rate",
           "excitation", "detect_stall", "check_stall", "DivergingEstimateWarning", "regression_misfit",
           "check_divergence"]


class StalledEstimatorWarning(UserWarning):
    """The estimator's excitation stayed below the threshold: its estimate has (probably) stopped converging."""


class DivergingEstimateWarning(UserWarning):
    """The estimate grew by orders of magnitude and no longer explains the regression that drives it."""


@dataclass(frozen=True)
class StallCriterion:
    """When a run counts as stalled (see :func:`detect_stall`).

    Attributes
    ----------
    rate_threshold : float, 1/s
        The effective rate (``gamma Delta^2``) counts as "no excitation" below this.
    duration : float, s
        ... when it stays below for at least this long, up to the end of the run.
    budget : float
        ... and ``int gamma Delta^2 dt`` over the whole run is below this
        (default ``ln 100``: not even a 100-fold error reduction is guaranteed for ``rho = 1``).
    window : float, s
        Window of the excitation integral used for estimators without ``Delta`` (gradient).
    """

    rate_threshold: float = 1e-2
    duration: float = 5.0
    budget: float = math.log(100.0)
    window: float = 1.0

    def __post_init__(self):
        for name in ("rate_threshold", "duration", "budget", "window"):
            positive_scalar(name, getattr(self, name))


@dataclass
class StallReport:
    """Outcome of :func:`detect_stall`.

    Attributes
    ----------
    stalled : bool
    since : float or None      start of the final interval with rate below the threshold (None: rate above at the end)
    rate_final : float         effective rate at the last sample, 1/s
    rate_max : float
    budget : float             ``int_0^T rate dt``
    criterion : StallCriterion
    message : str
    """

    stalled: bool
    since: float | None
    rate_final: float
    rate_max: float
    budget: float
    criterion: StallCriterion = field(default_factory=StallCriterion)
    message: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["criterion"] = asdict(self.criterion)
        return d


@dataclass
class ExcitationDiagnostics:
    """Excitation of one run (see :func:`excitation`).

    Attributes
    ----------
    t : ndarray (N,)
    delta : ndarray (N,) or None          ``Delta(t)`` of a mixing estimator
    rate : ndarray (N,) or None           effective rate ``gamma Delta^2`` (or the gradient's), 1/s
    lambda_min_window : ndarray (N,)      ``lambda_min(int_{t-w}^t Omega Omega^T)``
    lambda_min_cumulative : ndarray (N,)  ``lambda_min(int_0^t Omega Omega^T)``
    window : float
    level : float or None                 the level ``C_c`` asked for
    t_c : float or None                   first time ``lambda_min_cumulative >= level`` (None: never, or no level)
    """

    t: np.ndarray
    delta: np.ndarray | None
    rate: np.ndarray | None
    lambda_min_window: np.ndarray
    lambda_min_cumulative: np.ndarray
    window: float
    level: float | None
    t_c: float | None


# ----------------------------------------------------------------------------- integrals of Omega Omega^T


def _record(t, Omega):
    t = np.asarray(t, dtype=float)
    Om = np.asarray(Omega, dtype=float)
    if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
        raise ValueError(f"t: expected a strictly increasing finite vector of >= 2 samples, got shape {t.shape}")
    if Om.ndim == 2:
        Om = Om[:, :, None]
    if Om.ndim != 3 or Om.shape[0] != t.size:
        raise ValueError(f"Omega: expected shape (N, p) or (N, p, m) with N = {t.size}, got {Om.shape}")
    if not np.all(np.isfinite(Om)):
        raise ValueError("Omega: expected finite values, got NaN or inf")
    return t, Om


def cumulative_gram(t, Omega) -> np.ndarray:
    """``int_0^{t_k} Omega Omega^T ds`` at every sample (trapezoidal rule), shape (N, p, p)."""
    t, Om = _record(t, Omega)
    outer = np.einsum("kim,kjm->kij", Om, Om)
    inc = 0.5 * (outer[1:] + outer[:-1]) * np.diff(t)[:, None, None]
    out = np.zeros_like(outer)
    np.cumsum(inc, axis=0, out=out[1:])
    return out


def windowed_gram(t, Omega, window: float) -> np.ndarray:
    """``int_{max(0, t_k - w)}^{t_k} Omega Omega^T ds`` at every sample, shape (N, p, p).

    The cumulative integral is interpolated linearly at ``t_k - w``.
    """
    window = positive_scalar("window", window)
    t, Om = _record(t, Omega)
    C = cumulative_gram(t, Om)
    start = np.maximum(t - window, t[0])
    flat = C.reshape(C.shape[0], -1)
    back = np.stack([np.interp(start, t, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return C - back.reshape(C.shape)


def _lambda_min(grams) -> np.ndarray:
    sym = 0.5 * (grams + np.swapaxes(grams, 1, 2))
    return np.linalg.eigvalsh(sym)[:, 0]


def lambda_min_window(t, Omega, window: float) -> np.ndarray:
    """``lambda_min(int_{t-w}^t Omega Omega^T ds)`` at every sample (0 where some direction is unexcited)."""
    return _lambda_min(windowed_gram(t, Omega, window))


def excitation_time(t, Omega, level: float) -> float | None:
    """A7's ``t_c``: the first sample time with ``lambda_min(int_0^t Omega Omega^T) >= level`` (None if never)."""
    level = positive_scalar("level", level)
    lam = _lambda_min(cumulative_gram(t, Omega))
    hit = np.nonzero(lam >= level)[0]
    return None if hit.size == 0 else float(np.asarray(t, dtype=float)[hit[0]])


def effective_rate(delta, gamma) -> np.ndarray:
    """``gamma Delta^2``: the rate of the second stage (eq. (thet)), 1/s."""
    return positive_scalar("gamma", gamma) * np.square(np.asarray(delta, dtype=float))


def excitation(result=None, *, t=None, omega=None, delta=None, gamma=None, window: float = 1.0,
               level: float | None = None, **kwargs) -> ExcitationDiagnostics:
    """Excitation diagnostics of a :class:`~powerbalance.SimulationResult` or of a record ``(t, omega)``.

    Parameters
    ----------
    result : SimulationResult, optional
        Gives ``t``, ``omega``, ``delta`` and (from ``settings``) ``gamma``.
    t, omega : array_like (N,), (N, p) or (N, p, m)
        A record (instead of ``result``).
    delta : array_like (N,), optional
    gamma : float, optional
        Second-stage gain (for the effective rate).
    window : float
        Sliding window of the excitation integral, s.
    level : float, optional
        ``C_c`` of A7 for ``t_c``.

    Returns
    -------
    ExcitationDiagnostics
    """
    reject_unknown("excitation", kwargs)
    if result is not None:
        if t is not None or omega is not None:
            raise ValueError("t, omega: pass either a result or a record (t, omega), not both")
        t, omega = result.t, result.omega
        delta = result.delta if delta is None else delta
        gamma = result.settings.get("gamma") if gamma is None else gamma
    if t is None or omega is None:
        raise ValueError("t, omega: expected a SimulationResult or both t and omega")
    t, Om = _record(t, omega)
    lam_w = lambda_min_window(t, Om, window)
    lam_c = _lambda_min(cumulative_gram(t, Om))
    t_c = None
    if level is not None:
        hit = np.nonzero(lam_c >= positive_scalar("level", level))[0]
        t_c = None if hit.size == 0 else float(t[hit[0]])
    d = None if delta is None else np.asarray(delta, dtype=float)
    if d is not None and d.shape != t.shape:
        raise ValueError(f"delta: expected shape {t.shape}, got {d.shape}")
    rate = None
    if gamma is not None:
        rate = effective_rate(d, gamma) if d is not None else float(gamma) * lam_w / window
    return ExcitationDiagnostics(t=t, delta=d, rate=rate, lambda_min_window=lam_w, lambda_min_cumulative=lam_c,
                                 window=float(window), level=None if level is None else float(level), t_c=t_c)


# ----------------------------------------------------------------------------- stall detector


def detect_stall(t, rate, criterion: StallCriterion | None = None) -> StallReport:
    """Flag a stalled estimator from its effective rate ``rate(t)`` (1/s).

    Stalled when (i) the rate stays below ``criterion.rate_threshold`` from some
    time ``since <= t_end - criterion.duration`` to the end, and (ii)
    ``int rate dt < criterion.budget``. (ii) keeps runs that converged and then
    lost excitation (e.g. DREM with forgetting after regulation) from counting.
    """
    crit = StallCriterion() if criterion is None else criterion
    t = finite_array("t", t)
    r = real_array("rate", rate)
    if t.ndim != 1 or r.shape != t.shape or t.size < 2:
        raise ValueError(f"t, rate: expected two vectors of the same length >= 2, got {t.shape} and {r.shape}")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"t: expected strictly increasing times, got t[{k + 1}] = {t[k + 1]!r} <= t[{k}] = {t[k]!r}")
    if not np.any(np.isfinite(r)):
        raise ValueError("rate: expected finite values, got none (all NaN or inf): nothing to judge a stall by")
    r = np.where(np.isfinite(r), r, 0.0)      # a few undefined rows (e.g. Delta at a singular instant) count as 0
    budget = float(np.sum(0.5 * (r[1:] + r[:-1]) * np.diff(t)))
    above = np.nonzero(r >= crit.rate_threshold)[0]
    if above.size == 0:
        since = float(t[0])
    elif above[-1] == t.size - 1:
        since = None
    else:
        since = float(t[above[-1] + 1])
    low_long = since is not None and t[-1] - since >= crit.duration
    stalled = bool(low_long and budget < crit.budget)
    if stalled:
        msg = (f"estimator stalled: effective rate (gamma*Delta^2; gradient: gamma*lambda_min) below "
               f"{crit.rate_threshold:g} 1/s since t = {since:.3g} s (final {r[-1]:.3g} 1/s) and only "
               f"int rate dt = {budget:.3g} (< {crit.budget:.3g}) accumulated: the regressor is not exciting "
               "enough (A7) for the estimate to converge; excite the loop longer or more richly, or use an "
               "estimator whose first stage keeps the excitation (e.g. LSDEstimator)")
    else:
        msg = "not stalled"
    return StallReport(stalled=stalled, since=since, rate_final=float(r[-1]), rate_max=float(np.max(r)),
                       budget=budget, criterion=crit, message=msg)


def check_stall(result, criterion: StallCriterion | None = None, *, gamma=None, warn: bool = True) -> StallReport:
    """:func:`detect_stall` on a :class:`~powerbalance.SimulationResult`; warns (:class:`StalledEstimatorWarning`) if stalled.

    ``gamma`` defaults to ``result.settings["gamma"]``; the rate is ``gamma Delta^2``
    when the run has ``Delta``, else ``gamma lambda_min`` of the windowed mean of ``Omega Omega^T``.
    """
    crit = StallCriterion() if criterion is None else criterion
    gamma = result.settings.get("gamma") if gamma is None else gamma
    if gamma is None:
        raise ValueError("gamma: expected the second-stage gain (not in result.settings); pass gamma=")
    if result.t.size < 2:
        raise ValueError("result: expected a run with at least 2 samples")
    delta = None if result.delta is None else np.asarray(result.delta, dtype=float)
    if delta is not None and delta.shape == result.t.shape:
        # the rate gamma Delta^2 needs no excitation integrals: the eigenvalues of the N grams that
        # excitation() also computes cost 2-5 ms a run, more than a compiled run itself
        rate = effective_rate(delta, gamma)
    else:
        rate = excitation(result, gamma=gamma, window=crit.window).rate
    report = detect_stall(result.t, rate, crit)
    if warn and report.stalled:
        warnings.warn(report.message, StalledEstimatorWarning, stacklevel=2)
    return report


# -- divergence: does the estimate still explain its regression? -------------------------------------------------
def regression_misfit(result, G=None, *, tail: float = 0.1, points: int = 8) -> float | None:
    """``rms(Y - Omega^T G(theta_hat)) / rms(Y)`` over the last ``tail`` of a run, at ``points`` output samples.

    How much worse than the zero prediction the estimate predicts the regression ``Y = Omega^T G(theta)`` it is
    driven by (eq. (dynext), Proposition 1): below 1 for an estimate near the truth, O(1) for one that is merely
    poor, far above 1 for one that diverged.

    Parameters
    ----------
    result : SimulationResult
    G : callable ``theta -> (p,)``, optional
        The estimator's ``G`` (the mixing estimators); None when ``theta_hat`` estimates ``G(theta)`` itself
        (the gradient estimator).
    tail : float in (0, 1]
        Fraction of the output samples, from the end.
    points : int >= 1

    Returns
    -------
    float or None
        None when it cannot be told: fewer than 2 samples, ``Y`` zero on the tail, a non-finite value, or ``G``
        raising at the estimate.
    """
    N = result.t.size
    if N < 2:
        return None
    idx = np.unique(np.linspace(N - max(1, int(tail * N)), N - 1, points).astype(int))
    Y = np.asarray(result.y, dtype=float)[idx].reshape(idx.size, -1)
    Om = np.asarray(result.omega, dtype=float)[idx]
    with np.errstate(all="ignore"):
        try:
            Gh = np.array([result.theta_hat[k] if G is None else np.asarray(G(result.theta_hat[k]), dtype=float)
                           for k in idx], dtype=float)
        except Exception:  # noqa: BLE001 -- a user's G failing at a wild estimate: nothing to tell
            return None
        if Gh.shape != (idx.size, Om.shape[1]):
            return None
        err = Y - np.einsum("kpm,kp->km", Om, Gh)
        y_rms = float(np.sqrt(np.mean(Y ** 2)))
        e_rms = float(np.sqrt(np.mean(err ** 2)))
    if not (y_rms > 0.0 and math.isfinite(y_rms)):
        return None
    return e_rms / y_rms if math.isfinite(e_rms) else math.inf


def check_divergence(result, estimator, *, growth: float = 100.0, ratio: float = 10.0, warn: bool = True,
                     stacklevel: int | None = None) -> float | None:
    """Warn (:class:`DivergingEstimateWarning`) when a run's estimate diverged; returns the misfit computed.

    Two tests, the second only when the first holds (it costs ``G`` evaluations): the final estimate is more
    than ``growth`` times larger than ``max(1, |theta_hat(0)|)`` (max norms), and it predicts the regression more
    than ``ratio`` times worse than zero does (:func:`regression_misfit`). An estimate that is legitimately
    large passes the first and fails the second. The misfit, when computed, is stored in
    ``result.settings["regression_misfit"]``. For the mixing estimators the usual cause is a ``T`` for which
    ``T G`` is not P-monotone (A4). The warning names the caller's line outside the package unless
    ``stacklevel`` is given.
    """
    th = result.theta_hat
    if th.shape[0] < 2 or th.shape[1] == 0:
        return None
    start, end = float(np.abs(th[0]).max()), float(np.abs(th[-1]).max())   # a few us: runs after every run
    if not (math.isfinite(start) and math.isfinite(end)) or end <= growth * max(1.0, start):
        return None
    misfit = regression_misfit(result, getattr(estimator, "G", None))
    if misfit is None:
        return None
    result.settings["regression_misfit"] = misfit
    if warn and misfit > ratio:
        names = result.settings.get("names", {}).get("theta")
        final = (", ".join(f"{n} = {v:.3g}" for n, v in zip(names, th[-1])) if names and len(names) == th.shape[1]
                 else np.array2string(th[-1], precision=3))
        warnings.warn(
            f"the estimate diverged: theta_hat grew from max |.| = {start:.3g} to {final} and "
            f"predicts its regression {misfit:.3g} times worse than zero does (rms of Y - Omega^T G(theta_hat) "
            "over rms of Y, the last 10% of the run). For G+D and the mixing estimators T G(theta) must be "
            "P-monotone (A4) with G's blocks in their order (G_s, G_S, G_d): check T and P with "
            "pb.check_monotone(G, box); too large a gain does this too", DivergingEstimateWarning,
            stacklevel=user_stacklevel() if stacklevel is None else stacklevel)
    return misfit

