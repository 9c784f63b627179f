"""Run functions of a sweep: one point in, a flat dict of outcomes out (never raises on a bad point).

Outcomes of every run (:data:`OUTCOMES`, their types and the value of a run that
has not been done):

``converged``  ``|theta_hat - theta|_1 < tol`` holds from some time on until ``t_final``
               (:func:`time_to_tolerance`); for the gradient scheme the
               error is that of the recovered ``theta`` the controller uses
``error``      final max-norm error ``max_i |theta_hat_i(t_final) - theta_i|`` (inf when the run
               stopped before ``t_final``)
``t_tol``      time to tolerance (inf if never)
``min_delta``  ``min Delta(t)`` over the run's second half (it starts at 0 while the first stage fills;
               NaN without ``Delta``)
``stalled``    the stall detector's flag (:class:`~powerbalance.StallReport`)
``max_abs_u``  ``max_t |u(t)|``
``max_abs_x``  ``max_t max_i |x_i(t)|``
``l1_error``   final 1-norm error ``|theta_hat(t_final) - theta|_1``, the norm ``converged`` is judged in
               (inf when the run stopped before ``t_final``)
``error_<c>``  final signed error of component ``c`` (``theta_hat_c(t_final) - theta_c``; NaN when the
               run stopped before ``t_final``): ``c`` is the parameter's name for a model file's run,
               its index ``0, 1, ...`` otherwise (not in a run that raised)
``delta_final`` ``Delta(t_final)`` (NaN for estimators without ``Delta``)
``nfev``       evaluations of the loop's field
``status``     the run's status (:data:`~powerbalance.results.STATUS_OK` ...), :data:`STATUS_RAISED` when the
               run function raised, :data:`STATUS_NOT_RUN` for a point not yet computed
``message``    the run's message, or ``"ExceptionType: text"`` of what it raised
``engine``     the integrator that produced it
``wall_s``     wall time of the run, seconds (the only outcome that differs between two sweeps)

A user run function may return a dict instead of a :class:`~powerbalance.SimulationResult`:
its scalar entries (numbers, booleans, strings) are the outcomes; standard ones it
leaves out take their "not known" value (``converged`` then is ``error < tol`` when it
gives ``error``).
"""

from __future__ import annotations

import inspect
import math
import time
import warnings

import numpy as np

from ..noise import BandLimitedNoise
from ..results import SimulationResult
from .spec import EXAMPLE_SETTINGS, NOISE_AXES, SweepSpec, point_seed

__all__ = ["OUTCOMES", "STATUS_RAISED", "STATUS_NOT_RUN", "ExampleRun", "CallableRun", "make_runner", "run_point",
           "run_chunk", "run_engines", "outcomes_of", "time_to_tolerance", "example_arguments", "callable_arguments", "noise_rms"]

#: A run function raised (its exception is the message); the sweep goes on.
STATUS_RAISED = -99
#: The point has not been computed (a sweep read back before it finished).
STATUS_NOT_RUN = -100
#: Standard outcomes and their types; the second element is the value of a point not (yet) known.
OUTCOMES = {"converged": (bool, False), "error": (float, math.nan), "t_tol": (float, math.nan),
            "min_delta": (float, math.nan), "stalled": (bool, False), "max_abs_u": (float, math.nan),
            "max_abs_x": (float, math.nan), "l1_error": (float, math.nan), "delta_final": (float, math.nan),
            "nfev": (int, 0), "status": (int, STATUS_NOT_RUN), "message": (str, ""), "engine": (str, ""),
            "wall_s": (float, math.nan)}
#: Arguments of the examples' ``simulate`` a sweep may vary (``measurement_noise`` comes from the noise axes).
_SIMULATE = ("estimator", "t_final", "x0", "theta0", "theta_g0", "lam", "engine", "method", "rtol", "atol", "dt",
             "n_points", "noisy_control", "x_bound")
_NOT_GAINS = ("G", "G_jacobian", "theta0", "plant", "regression", "controller", "x0", "sources", "projection",
              "kwargs")
#: Estimators the compiled engine runs (``engine="auto"`` picks it for them).
FAST_ESTIMATORS = ("gd", "gradient", "lsd", "drem", "ngd")


def example_arguments(example: str) -> set:
    """Names a sweep of an example may vary: ``simulate``'s arguments, every estimator's gains, the noise axes."""
    from .. import estimators as E

    names = set(_SIMULATE) | set(NOISE_AXES) | set(EXAMPLE_SETTINGS)
    for cls in (E.GDEstimator, E.GradientEstimator, E.LSDEstimator, E.DREMEstimator, E.NormalizedGDEstimator,
                E.IVLSDEstimator):
        names |= set(inspect.signature(cls).parameters) - set(_NOT_GAINS)
    return names


def callable_arguments(fn) -> tuple[set, list, bool]:
    """(accepted keyword names, required names, takes ``**kwargs``) of a run function."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return set(), [], True
    accepted, required, var_kw = set(), [], False
    for p in sig.parameters.values():
        if p.kind == p.VAR_KEYWORD:
            var_kw = True
        elif p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            accepted.add(p.name)
            if p.default is p.empty:
                required.append(p.name)
    return accepted, required, var_kw


def time_to_tolerance(t, err, tol) -> float:
    """First time after which ``err <= tol`` holds until the end (inf if ``err[-1] > tol``)."""
    bad = np.nonzero(~(np.asarray(err) < tol))[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == len(err) - 1:
        return float("inf")
    return float(t[bad[-1] + 1])


def _final_error(t, est, truth, tol, t_final):
    err1 = np.abs(est - truth).sum(axis=1)
    complete = t_final is None or t[-1] >= t_final * (1 - 1e-9)
    if not complete or not np.all(np.isfinite(est[-1])):
        return float("inf"), float("inf"), float("inf"), None
    return (float(np.max(np.abs(est[-1] - truth))), time_to_tolerance(t, err1, tol), float(err1[-1]),
            est[-1] - truth)


def outcomes_of(result: SimulationResult, *, tol: float, truth=None, t_final=None, names=None) -> dict:
    """The standard outcomes of one closed-loop run.

    ``truth``: the true value of the estimate compared (default ``result.theta_true``, the
    true value of ``theta_hat``); when it has the size of ``theta_used`` (and not of
    ``theta_hat``) the estimate compared is ``theta_used``. ``t_final``: the run is complete
    (its error and time to tolerance finite) when it reached it (default ``settings["t_final"]``).
    ``names``: labels of the components (``error_<name>``; default ``0, 1, ...``).
    """
    truth = result.theta_true if truth is None else truth
    t_final = result.settings.get("t_final") if t_final is None else t_final
    out = {"status": int(result.status), "message": str(result.message or ""), "engine": str(result.engine or ""),
           "stalled": bool(result.stalled), "nfev": int(result.nfev)}
    if truth is None:
        out.update(error=math.nan, t_tol=math.nan, converged=False, l1_error=math.nan)
    else:
        truth = np.asarray(truth, dtype=float).ravel()
        est = result.theta_hat
        if est.shape[1] != truth.size and result.theta_used.shape[1] == truth.size:
            est = result.theta_used
        if est.shape[1] != truth.size:
            raise ValueError(f"the true value has {truth.size} components, theta_hat {est.shape[1]}")
        error, t_tol, l1, final = _final_error(result.t, est, truth, tol, t_final)
        out.update(error=error, t_tol=t_tol, converged=bool(math.isfinite(t_tol)), l1_error=l1)
        labels = list(range(truth.size)) if names is None or len(names) != truth.size else list(names)
        for i, c in enumerate(labels):
            out[f"error_{c}"] = math.nan if final is None else float(final[i])
    delta = result.delta
    has_delta = delta is not None and np.size(delta) and not np.all(np.isnan(delta))
    if has_delta:       # Delta starts at 0 while the first stage fills: its smallest value past the run's middle
        tail = np.asarray(delta)[np.asarray(result.t) >= 0.5 * float(result.t[-1])]
        out["min_delta"] = float(np.nanmin(tail)) if tail.size and not np.all(np.isnan(tail)) else math.nan
    else:
        out["min_delta"] = math.nan
    out["delta_final"] = float(np.asarray(delta)[-1]) if has_delta else math.nan
    u = np.abs(np.asarray(result.u, dtype=float))
    out["max_abs_u"] = float(np.nanmax(u)) if u.size and not np.all(np.isnan(u)) else math.nan
    x = np.abs(np.asarray(result.x, dtype=float))
    out["max_abs_x"] = float(np.nanmax(x)) if x.size and not np.all(np.isnan(x)) else math.nan
    return out


def run_engines(engines: tuple, attempt):
    """``attempt(engine)`` for each engine in turn until one runs the point; its result.

    Whatever stops an engine that is not the last (an exception, a failed run) passes
    the point to the next one; the last engine's failure is the outcome (or raises).
    """
    for k, engine in enumerate(engines):
        last = k == len(engines) - 1
        try:
            r = attempt(engine)
        except Exception:  # noqa: BLE001 -- "auto": whatever stops the compiled run, LSODA runs the point
            if last:
                raise
            continue
        if r.status < 0 and not last:
            continue
        return r
    raise RuntimeError(f"no engine among {engines} ran the point")


def noise_rms(example: str, t_final: float | None, n_points: int) -> list:
    """RMS of each state along the example's noise-free G+D run (the scale of ``sigma`` at an SNR).

    As in :func:`powerbalance.robustness.noise_study`: ``sigma_i = RMS(x_i) / 10^(SNR/20)``,
    from the example's default G+D run (LSODA, rtol 1e-7), computed once per sweep and kept in its spec.json.
    """
    from ..diagnostics import StalledEstimatorWarning
    from ..examples import EXAMPLES

    module = EXAMPLES[example]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        ref = module.simulate("gd", engine="scipy", t_final=t_final, n_points=n_points, rtol=1e-7, atol=1e-10)
    if ref.status < 0:
        raise ValueError(f"snr_db: the noise-free reference run of {example!r} failed: {ref.message}")
    return np.sqrt(np.mean(ref.x ** 2, axis=0)).tolist()


def spec_defaults(runner, spec: SweepSpec, rms) -> None:
    """The settings a run takes from the spec unless its point overrides them (``runner.defaults``), the
    tolerance of ``converged``, the spec's seed and the noise scale ``rms``."""
    runner.defaults = {k: getattr(spec, k) for k in EXAMPLE_SETTINGS}
    runner.tol = spec.tol
    runner.seed = spec.seed
    runner.rms = None if rms is None else np.asarray(rms, dtype=float)


class ExampleRun:
    """``powerbalance.examples.<example>.simulate(estimator, **point)`` with the spec's settings.

    Engine ``"auto"``: the compiled engine for the estimators it runs (G+D, gradient,
    LS+D, DREM, normalised G+D, with their box projections) on the examples whose
    ``study_engines`` allow it, without measurement noise; LSODA (``rtol``, ``atol``,
    ``x_bound`` of the example)
    otherwise, and when the compiled run fails or raises (``engine`` records which ran). ``"fast"`` / ``"scipy"``: that engine only.
    """

    def __init__(self, spec: SweepSpec, rms=None):
        self.example = spec.example
        spec_defaults(self, spec, rms)

    def __call__(self, index: int, point: dict) -> dict:
        from ..examples import EXAMPLES

        module = EXAMPLES[self.example]
        ex = module.EXAMPLE
        kw = dict(point)
        s = {k: kw.pop(k, v) for k, v in self.defaults.items()}
        t_final = ex.t_final if s["t_final"] is None else float(s["t_final"])
        noise = None
        if s["snr_db"] is not None and math.isfinite(float(s["snr_db"])):
            if self.rms is None:
                raise ValueError("snr_db: the noise scale (RMS of the noise-free run) was not computed")
            seed = point_seed(self.seed, index) if s["noise_seed"] is None else int(s["noise_seed"])
            noise = BandLimitedNoise(self.rms / 10 ** (float(s["snr_db"]) / 20), t_final=t_final,
                                     rate=float(s["noise_rate"]), seed=seed)
        name = ex.resolve(s["estimator"], noisy=noise is not None)
        th0 = kw.get("theta0")
        if name == "gradient" and th0 is not None and np.size(th0) == ex.theta.size and ex.C is not None:
            th = np.array(th0, dtype=float)           # a start of theta: the gradient's Theta_hat(0) = C(theta_hat(0))
            if ex.gradient_theta1_floor is not None:
                th[0] = max(th[0], ex.gradient_theta1_floor)
            kw["theta0"] = np.asarray(ex.C(th), dtype=float)
        if s["engine"] == "auto":
            fast_ok = (name in FAST_ESTIMATORS and noise is None and "x_bound" not in kw
                       and "fast" in ex.study_engines)
            engines = ("fast", "scipy") if fast_ok else ("scipy",)
        else:
            engines = (s["engine"],)

        def attempt(engine):
            opts = dict(kw)
            if engine == "scipy":
                opts.setdefault("x_bound", ex.x_bound)
                opts.setdefault("rtol", s["rtol"])
                opts.setdefault("atol", s["atol"])
                if noise is not None:
                    opts["measurement_noise"] = noise
            return module.simulate(s["estimator"], engine=engine, t_final=t_final, n_points=int(s["n_points"]),
                                   **opts)

        return outcomes_of(run_engines(engines, attempt), tol=self.tol, truth=ex.theta, t_final=t_final)


class CallableRun:
    """A user's ``run(**point)``; it also gets ``seed`` (derived from the spec's seed and the point) if it takes one."""

    def __init__(self, spec: SweepSpec):
        self.fn = spec.run
        self.tol = spec.tol
        self.seed = spec.seed
        accepted, _, var_kw = callable_arguments(spec.run)
        self.pass_seed = "seed" in accepted and "seed" not in spec.axes and "seed" not in spec.params

    def __call__(self, index: int, point: dict) -> dict:
        kw = dict(point)
        if self.pass_seed:
            kw["seed"] = point_seed(self.seed, index)
        out = self.fn(**kw)
        if isinstance(out, SimulationResult):
            return outcomes_of(out, tol=self.tol)
        if not isinstance(out, dict):
            raise TypeError(f"the run function returned {type(out).__name__}; expected a SimulationResult or a "
                            f"dict of scalar outcomes")
        res = {}
        for k, v in out.items():
            if not isinstance(k, str) or not k.isidentifier():
                raise TypeError(f"outcome name {k!r}: expected an identifier")
            if isinstance(v, (bool, np.bool_)):
                res[k] = bool(v)
            elif isinstance(v, (int, np.integer)):
                res[k] = int(v)
            elif isinstance(v, (float, np.floating)):
                res[k] = float(v)
            elif isinstance(v, str):
                res[k] = v
            else:
                raise TypeError(f"outcome {k!r}: expected a number, bool or string, got {type(v).__name__}")
        res.setdefault("status", 0)
        if "converged" not in res and isinstance(res.get("error"), float):
            res["converged"] = bool(res["error"] < self.tol)
        return res


def make_runner(spec: SweepSpec, rms=None):
    """The run function of a spec (picklable: it is sent to the worker processes)."""
    if spec.model is not None:
        from .modelrun import ModelRun

        return ModelRun(spec, rms)
    return ExampleRun(spec, rms) if spec.example is not None else CallableRun(spec)


def run_point(runner, index: int, point: dict) -> dict:
    """One run: its outcomes (all standard keys present), a failure recorded instead of raised."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # Warnings inside runs are not shown (a study has thousands) and never turn into errors, whatever
            # the caller's filters: a run gives the same outcomes in any process. Stalls are recorded in `stalled`.
            warnings.simplefilter("ignore")
            out = runner(index, point)
    except Exception as exc:  # noqa: BLE001 -- any failure of one point is data, the sweep goes on
        out = {"status": STATUS_RAISED, "message": f"{type(exc).__name__}: {exc}"}
    for k, (typ, fill) in OUTCOMES.items():
        out.setdefault(k, fill)
    if out["status"] == STATUS_RAISED and out.get("engine", "") == "":
        out["converged"] = False
    out["wall_s"] = time.perf_counter() - t0
    return out


def run_chunk(runner, items) -> list:
    """Run ``[(index, point), ...]``; ``[(index, outcomes), ...]`` (what an executor's worker does)."""
    return [(i, run_point(runner, i, p)) for i, p in items]
