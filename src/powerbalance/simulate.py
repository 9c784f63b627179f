"""Closed-loop simulation: plant + regression filters + estimator + certainty-equivalent control.

This is the only module that knows every layer. Data flows one way:
plant state -> regression signals ``(Y, Omega)`` -> estimator -> estimate ->
controller -> plant input.

The loop is stiff with the paper's gains (closed-loop plant modes of a few
10^3 1/s, estimator modes ``gamma_g |Omega|^2`` up to ~5e6 1/s), so the
default integrator is scipy's LSODA, which switches to BDF when it detects
stiffness; ``Radau`` or ``BDF`` can be selected too. Explicit methods are
refused for that reason unless asked for with ``allow_explicit=True``.

Measurement noise (``measurement_noise``, a function ``t -> v(t)``) is added to
the state measured by the *estimator's* sensor channel: the regression filters
(and the ``y_p`` they use) see ``x + v``; the plant evolves with the true ``x``.
With ``noisy_control=True`` the controller sees ``x + v`` as well (its
high-gain feedback then turns sensor noise into large input noise).
Every result carries the outcome of the stall detector
(:func:`powerbalance.diagnostics.detect_stall`, ``result.stall``), and a
:class:`~powerbalance.diagnostics.StalledEstimatorWarning` is emitted when it fires.

Hostile runs end in a clear error or a failed result, never in a silently wrong
number: every option is checked before integrating; a user function returning
the wrong shape raises ``ValueError`` naming it (with both shapes and ``t``);
a signal that becomes non-finite (NaN or inf) during the run stops it with
``status = -1`` (``success`` False), a message naming the signal and the time
(``result.nonfinite``), and the outputs kept up to the last output time before it.

An identification experiment runs the same loop open: pass an
:class:`~powerbalance.inputs.OpenLoop` (e.g. :func:`~powerbalance.inputs.multisine`)
in place of the controller; the estimator still runs, the input ignores it.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from ._validation import (
    bound_arg,
    integer_arg,
    max_step_arg,
    output_times,
    positive_scalar,
    reject_unknown,
    tolerance_arg,
)
from .consistency import warn_if_mismatched
from .control import CertaintyEquivalentController
from .diagnostics import StallCriterion, StalledEstimatorWarning, check_stall
from .estimators.base import AbstractEstimator
from .inputs import OpenLoop
from .loop import ClosedLoop, _LoopShapeError, _NonFiniteSignal
from .model import Plant
from .regression import FilteredRegression
from .results import STATUS_INTEGRATOR, STATUS_NONFINITE, SimulationResult

__all__ = ["ClosedLoop", "simulate"]

_EXPLICIT = {"RK45", "RK23", "DOP853"}
_STIFF = ("LSODA", "Radau", "BDF")
_METHOD_NAMES = _STIFF + ("RK45", "RK23", "DOP853")

def simulate(plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
             controller: CertaintyEquivalentController | OpenLoop, *, theta, x0, t_final: float, sources=None,
             t_eval=None, n_points: int = 2001, method: str | None = None, rtol: float | None = None,
             atol: float | None = None, max_step: float = np.inf, allow_explicit: bool = False,
             theta_true_estimate=None, settings: dict | None = None, measurement_noise=None,
             noisy_control: bool = False, stall: StallCriterion | None = StallCriterion(),
             x_bound: float | None = None, max_nfev: int = 1_000_000, engine: str | None = None,
             **kwargs) -> SimulationResult:
    """Simulate the adaptive closed loop of Proposition 3 in continuous time.

    Parameters
    ----------
    plant, regression, estimator, controller
        The layers; the estimator starts from its current state and is not modified.
        ``controller`` may be a :class:`~powerbalance.control.DynamicController`
        (remark P1): its state ``xc`` is integrated with the loop, starts at its
        ``xc0`` and is returned as ``result.xc`` (N, n_c), named in
        ``settings["names"]["xc"]``.
        ``controller`` may be an :class:`~powerbalance.inputs.OpenLoop` input
        (an identification experiment): the estimator runs, the input ignores its
        estimate; ``result.x_star`` is then None, ``result.theta_used`` the estimate
        and ``settings["input"]`` describes the input. A table input must cover
        ``[0, t_final]``.
    theta : array_like (q,)
        True plant parameters.
    x0 : array_like (n,)
        Initial plant state.
    t_final : float > 0
    sources : callable or array_like, optional
        External sources ``E``.
    t_eval : array_like, optional
        Output times: finite, strictly increasing, inside ``[0, t_final]``
        (default ``n_points`` equally spaced points on ``[0, t_final]``).
    n_points : int >= 2
    engine : {"auto", "scipy", "fast"}, optional
        ``"auto"`` (the default, unless the environment variable
        ``POWERBALANCE_ENGINE`` names another): the compiled engine when it
        supports the loop and its driver is compiled on this machine
        (:mod:`powerbalance.compiled.warm`), scipy otherwise -- then the
        driver is compiled in a background process for later runs;
        ``settings["engine"]`` says which ran and ``settings["engine_reason"]``
        why. Options of one engine only select it. ``"scipy"``:
        ``solve_ivp`` on :meth:`ClosedLoop.rhs`, any
        estimator, input and option; ``"fast"``: the compiled engine
        (:func:`powerbalance.compiled.api.simulate_fast`; numba-compilable
        functions, closed loop, no measurement noise or ``x_bound``), whose
        own options (``dt``, ``first_step``, ``min_step``, ``corr_tol``,
        ``max_steps``, ``scheme``) pass through ``kwargs``. Both return the same
        result, with the stall report attached here.
    method : str, optional
        scipy integrator, default "LSODA"; stiff-capable methods only unless ``allow_explicit``
        (then also "RK45", "RK23", "DOP853"). With ``engine="fast"``: "rodas5p" (default),
        "rodas4", "ros34pw2".
    rtol, atol : float, optional
        Tolerances of the integrator (scipy defaults 1e-9, 1e-11; the compiled
        engine's per scheme): finite scalars, ``atol > 0`` and
        ``rtol >= 100 eps`` (scipy would silently raise a smaller one).
    max_step : float > 0 or inf
    theta_true_estimate : array_like, optional
        The true value of what the estimator estimates (``theta`` for G+D,
        ``C(theta)`` for the gradient on the standard LRE), for the result.
    measurement_noise : callable ``t -> (n,)``, optional
        Noise added to the state the regression measures (e.g.
        :class:`powerbalance.noise.BandLimitedNoise`). The integrator must
        resolve it: keep its bandwidth moderate.
    noisy_control : bool
        The controller sees the noisy state too (see :class:`ClosedLoop`).
    x_bound : float, optional
        Stop the run (``status = 1``, outputs up to that time) when ``max |x_i|``
        exceeds it: certainty equivalence with a wrong estimate can destabilise
        the loop (Proposition 3 is local), and an exploding run is costly to integrate.
        A start with ``max |x0_i| > x_bound`` raises ``ValueError`` (nothing to integrate).
    max_nfev : int >= 1
        Budget of evaluations of the loop's field (restarts included); when it is spent the run
        stops with ``status = -2`` and a message (the circuit's 20 s G+D run takes ~22 000).
    stall : StallCriterion or None
        Criterion of the stall detector (None: no check). The report is
        ``result.stall``; a :class:`~powerbalance.diagnostics.StalledEstimatorWarning`
        is emitted when the run stalled.

    Returns
    -------
    SimulationResult
        ``status`` 0 (reached ``t_final``), 1 (stopped by ``x_bound``) or
        negative (``success`` False): -1 when a signal of the loop became
        non-finite -- the message names the first one in data-flow order
        (``x``, ``theta_hat``, ``u (controller output)``, ``sources``, ``y_p``,
        the plant field, ``Y``, ``Omega``, ...) and the time, ``result.nonfinite``
        holds both, and the outputs end at the last output time before it;
        -2 when the integrator failed (e.g. the step size underflowed).

    Raises
    ------
    ValueError, TypeError
        Malformed arguments (checked before integrating), a signal already
        non-finite at t = 0, or a user function returning the wrong shape
        during the run (the message names the function, both shapes and ``t``).

    Notes
    -----
    A non-finite value of the field stops the integrator's step; the
    integration is then restarted from the last accepted step with steps at
    most half the distance to the failing evaluation, until that distance is
    below ``1e-9 max(1, t)`` (a genuine blow-up or a time-triggered NaN: the
    run fails) or the integration passes it (the NaN came from a trial stage
    off the trajectory: the run continues, ``settings["nonfinite_restarts"]``
    counts the restarts).
    """
    if engine is None:
        engine = default_engine()
    if engine in ("auto", "scipy", "fast") and isinstance(plant, Plant) and hasattr(regression, "power_balance"):
        warn_if_mismatched(plant, regression.power_balance, theta, x0)   # once per plant and power balance
    if engine == "auto":
        return _simulate_auto(plant, regression, estimator, controller, theta=theta, x0=x0, t_final=t_final,
                              sources=sources, t_eval=t_eval, n_points=n_points, method=method, rtol=rtol, atol=atol,
                              max_step=max_step, allow_explicit=allow_explicit,
                              theta_true_estimate=theta_true_estimate, settings=settings,
                              measurement_noise=measurement_noise, noisy_control=noisy_control, stall=stall,
                              x_bound=x_bound, max_nfev=max_nfev, **kwargs)
    if engine == "fast":
        from .compiled.api import simulate_fast

        if measurement_noise is not None or x_bound is not None or noisy_control:
            raise ValueError("measurement_noise, noisy_control, x_bound: options of engine='scipy' only")
        if allow_explicit or max_nfev != 1_000_000:
            raise ValueError("allow_explicit, max_nfev: options of engine='scipy' only (the compiled engine counts "
                             "steps: max_steps)")
        options = {k: v for k, v in (("method", method), ("rtol", rtol), ("atol", atol)) if v is not None}
        if np.isfinite(max_step):
            options["max_step"] = max_step
        result = simulate_fast(plant, regression, estimator, controller, theta=theta, x0=x0, t_final=t_final,
                               sources=sources, t_eval=t_eval, n_points=n_points,
                               theta_true_estimate=theta_true_estimate, settings=settings, **options, **kwargs)
        attach_stall_report(result, estimator, stall, stacklevel=3)
        return result
    if engine != "scipy":
        raise ValueError(f"engine: expected 'auto', 'scipy' or 'fast', got {engine!r}"
                         + (f" (from the environment variable {ENV_ENGINE})" if engine == os.environ.get(ENV_ENGINE)
                            else ""))
    reject_unknown("simulate", kwargs)
    method = "LSODA" if method is None else method
    rtol = 1e-9 if rtol is None else rtol
    atol = 1e-11 if atol is None else atol
    t_final = positive_scalar("t_final", t_final)
    max_nfev = integer_arg("max_nfev", max_nfev, 1)
    if isinstance(method, str):
        if method not in _METHOD_NAMES:
            raise ValueError(f"method: expected one of {', '.join(map(repr, _STIFF))} (or, with allow_explicit=True, "
                             f"{', '.join(map(repr, sorted(_EXPLICIT)))}), got {method!r}")
        if method in _EXPLICIT and not allow_explicit:
            raise ValueError(f"method: {method!r} is explicit and the adaptive loop is stiff (estimator modes up to "
                             "gamma_g*|Omega|^2); expected 'LSODA', 'Radau' or 'BDF', or pass allow_explicit=True")
    elif not (isinstance(method, type) and issubclass(method, _scipy_integrate().OdeSolver)):
        raise TypeError(f"method: expected one of {', '.join(map(repr, _STIFF))} or a scipy OdeSolver subclass, "
                        f"got {type(method).__name__}")
    rtol = tolerance_arg("rtol", rtol, 100 * np.finfo(float).eps)
    atol = tolerance_arg("atol", atol)
    max_step = max_step_arg(max_step)
    t_eval = output_times(t_eval, n_points, t_final)
    if stall is not None and not isinstance(stall, StallCriterion):
        raise TypeError(f"stall: expected a StallCriterion or None, got {type(stall).__name__}")
    loop = ClosedLoop(plant, regression, estimator, controller, theta=theta, sources=sources,
                      measurement_noise=measurement_noise, noisy_control=noisy_control)
    controller.check_horizon(t_final)
    s0 = loop.start(x0)
    x_bound = bound_arg(s0[:loop.n], x_bound)
    events = None
    if x_bound is not None:
        n = loop.n

        def events(t, s):
            return x_bound - np.max(np.abs(s[:n]))

        events.terminal = True
    run = _integrate(loop, s0, t_final, t_eval, method, dict(rtol=rtol, atol=atol, max_step=max_step), events,
                     max_nfev=max_nfev)
    message = run.message
    if run.status == 1:
        message = f"stopped: max |x_i| exceeded x_bound = {x_bound:g} at t = {run.t_event:.6g}"
    extra = {} if measurement_noise is None else dict(measurement_noise=repr(measurement_noise),
                                                      noisy_control=bool(noisy_control))
    if x_bound is not None:
        extra["x_bound"] = x_bound
    if isinstance(controller, OpenLoop):
        extra["input"] = repr(controller)
    if run.restarts:
        extra["nonfinite_restarts"] = run.restarts
    name = method if isinstance(method, str) else method.__name__
    result = _collect(loop, run.t, run.S_of(s0.size), status=run.status, message=message,
                      counters=dict(nfev=run.nfev, njev=run.njev, nlu=run.nlu, nsteps=0),
                      engine=f"scipy-{name}", theta_true_estimate=theta_true_estimate,
                      settings=dict(settings or {}, engine="scipy", method=name, rtol=rtol, atol=atol, **extra),
                      nonfinite=run.nonfinite, s0=s0)
    attach_stall_report(result, estimator, stall, stacklevel=3)
    return result


class _Run:
    """Outcome of :func:`_integrate`."""

    def __init__(self):
        self.ts, self.Ss = [], []
        self.status, self.message, self.t_event = 0, "", None
        self.nfev = self.njev = self.nlu = self.restarts = 0
        self.nonfinite = None

    @property
    def t(self):
        return np.concatenate(self.ts) if self.ts else np.zeros(0)

    def S_of(self, size):
        return np.concatenate(self.Ss) if self.Ss else np.zeros((0, size))


#: restarts after a non-finite evaluation: at most this many in all, and the failing distance at which the
#: non-finite value counts as reached by the trajectory (relative to max(1, t)).
_MAX_RESTARTS = 200
_NONFINITE_RTOL = 1e-9


#: environment variable naming the default engine ("auto", "scipy" or "fast")
ENV_ENGINE = "POWERBALANCE_ENGINE"
#: options only the compiled engine has: giving one selects it under engine="auto"
_FAST_OPTIONS = ("dt", "first_step", "min_step", "corr_tol", "max_steps", "scheme")


def default_engine() -> str:
    """The engine of a call that names none: ``POWERBALANCE_ENGINE`` if set, else ``"auto"``."""
    return os.environ.get(ENV_ENGINE) or "auto"


def _auto_choice(method, measurement_noise, noisy_control, x_bound, allow_explicit, max_nfev, kwargs):
    """``(engine, reason)`` of ``engine="auto"`` before trying the compiled build (see :func:`simulate`)."""
    from .compiled import warm

    scipy_only = [name for name, given in (("measurement_noise", measurement_noise is not None),
                                           ("noisy_control", noisy_control), ("x_bound", x_bound is not None),
                                           ("allow_explicit", allow_explicit), ("max_nfev", max_nfev != 1_000_000),
                                           ("method", method is not None and (not isinstance(method, str)
                                                                              or method in _METHOD_NAMES)))
                  if given]
    fast_only = [k for k in _FAST_OPTIONS if k in kwargs]
    if fast_only and not scipy_only:
        return "fast", f"option {fast_only[0]!r} is the compiled engine's"
    if scipy_only:
        return "scipy", f"option {scipy_only[0]!r} is the scipy engine's"
    if not warm.driver_ready():
        return "scipy", ("the compiled driver is not compiled on this machine yet; compiling it in the "
                         f"background: {warm.start_background_warmup()}")
    return "fast", "the compiled driver is ready"


def _simulate_auto(plant, regression, estimator, controller, *, settings, method, measurement_noise, noisy_control,
                   x_bound, allow_explicit, max_nfev, **options):
    """:func:`simulate` with ``engine="auto"``: the choice of :func:`_auto_choice`, then scipy if the compiled
    engine refuses the loop (:class:`~powerbalance.compiled.status.FastCompileError`)."""
    from .compiled.status import FastCompileError

    kwargs = {k: v for k, v in options.items() if k in _FAST_OPTIONS}
    engine, reason = _auto_choice(method, measurement_noise, noisy_control, x_bound, allow_explicit,
                                  max_nfev, kwargs)
    common = dict(options, method=method, measurement_noise=measurement_noise, noisy_control=noisy_control,
                  x_bound=x_bound, allow_explicit=allow_explicit, max_nfev=max_nfev)
    if engine == "fast" and not kwargs:
        try:
            return simulate(plant, regression, estimator, controller, engine="fast",
                            settings=dict(settings or {}, engine_requested="auto", engine_reason=reason), **common)
        except FastCompileError as exc:
            engine, reason = "scipy", f"the compiled engine cannot run this loop: {exc}"
    return simulate(plant, regression, estimator, controller, engine=engine,
                    settings=dict(settings or {}, engine=engine, engine_requested="auto", engine_reason=reason),
                    **common)


def _scipy_integrate():
    """``scipy.integrate``, imported on the first scipy-engine run (0.3 s of imports the compiled engine does
    not need)."""
    import scipy.integrate

    return scipy.integrate


def _guarded(method, holder: dict):
    """``method``'s solver class whose step fails cleanly (instead of raising) on a non-finite field."""
    base = getattr(_scipy_integrate(), method) if isinstance(method, str) else method  # OdeSolver's documented API

    class Guarded(base):
        def __init__(self, *args, **kwargs):
            holder["solver"] = self
            super().__init__(*args, **kwargs)

        def _step_impl(self):
            if self.nfev > holder.get("budget", np.inf):
                holder["budget_hit"] = True
                return False, "evaluation budget exhausted"
            try:
                return super()._step_impl()
            except _NonFiniteSignal as exc:
                holder["bad"] = exc
                return False, str(exc)

    Guarded.__name__ = Guarded.__qualname__ = base.__name__
    return Guarded


def _integrate(loop: ClosedLoop, s0, t_final, t_eval, method, options, events, max_nfev=np.inf) -> _Run:
    """``solve_ivp`` of the loop on ``[0, t_final]``, restarted after non-finite evaluations (see :func:`simulate`).

    At most ``max_nfev`` evaluations of the field in all (restarts included): a run that would need more
    (a finite-time blow-up that the step control approaches ever more slowly, an absurd ``t_final``)
    stops with ``status = -2`` and says so, instead of running for hours.
    """
    run = _Run()
    t0, y0 = 0.0, s0
    k_done = 0                 # output times already produced
    t_bound = t_final          # < t_final while closing in on a non-finite evaluation
    bracket = None             # (t_last_accepted, t_failing) of the last non-finite evaluation
    while True:
        holder = {"budget": max_nfev - run.nfev}
        te = t_eval[k_done:]
        te = te[(te >= t0) & (te <= t_bound)]
        opts = dict(options)
        if bracket is not None:
            gap = bracket[1] - bracket[0]
            opts["max_step"] = min(opts["max_step"], 0.5 * gap)
            opts["first_step"] = min(0.25 * gap, t_bound - t0)
        bad = None
        try:
            sol = _scipy_integrate().solve_ivp(loop.rhs, (t0, t_bound), y0, method=_guarded(method, holder),
                                               t_eval=te, events=events,
                                               **opts)
        except _NonFiniteSignal as exc:   # in the solver's set-up (first evaluations)
            sol, bad = None, exc
        except _LoopShapeError as exc:
            raise ValueError(str(exc)) from None
        solver = holder.get("solver")
        if solver is not None:
            run.nfev += int(solver.nfev)
            run.njev += int(solver.njev)
            run.nlu += int(solver.nlu)
        if sol is not None:
            bad = holder.get("bad")
            if len(sol.t):
                run.ts.append(np.asarray(sol.t, dtype=float))
                run.Ss.append(np.asarray(sol.y, dtype=float).T)
                k_done += len(sol.t)
        if holder.get("budget_hit"):
            t_at = float(solver.t)
            run.status = STATUS_INTEGRATOR
            run.message = (f"stopped: {run.nfev} evaluations of the loop (max_nfev = {max_nfev:g}) reached at "
                           f"t = {t_at:.6g} of t_final = {t_final:g}; the step size collapsed (a finite-time "
                           "blow-up or a singularity of the model?) or t_final is far too long; raise max_nfev "
                           "to go on")
            break
        if bad is None:
            if sol.status == 1:
                run.status, run.t_event = 1, float(sol.t_events[0][0])
                break
            if sol.status < 0:
                run.status, run.message = STATUS_INTEGRATOR, f"stopped: {sol.message} (t = {solver.t:.6g})"
                break
            if t_bound >= t_final:
                run.status, run.message = 0, str(sol.message)
                break
            # closed in on the failing time and passed it: the failing evaluation was off the trajectory
            t0, y0, t_bound, bracket = float(solver.t), np.array(solver.y, dtype=float), t_final, None
            continue
        t_acc, y_acc = (t0, y0) if sol is None else (float(solver.t), np.array(solver.y, dtype=float))
        if bad.t - t_acc <= _NONFINITE_RTOL * max(1.0, abs(bad.t)) or run.restarts >= _MAX_RESTARTS:
            t_last = float(run.ts[-1][-1]) if run.ts else None
            run.status = STATUS_NONFINITE
            run.nonfinite = dict(signal=bad.signal, t=bad.t, t_last_step=t_acc)
            kept = ("no output time reached" if t_last is None
                    else f"outputs end at t = {t_last:.6g}, the last output time before it")
            extra = "" if run.restarts < _MAX_RESTARTS else \
                f" (non-finite evaluations recurred {_MAX_RESTARTS} times; last accepted step at t = {t_acc:.9g})"
            run.message = f"stopped: {bad.signal} became non-finite (NaN or inf) at t = {bad.t:.6g}{extra}; {kept}"
            break
        run.restarts += 1
        t0, y0, t_bound, bracket = t_acc, y_acc, bad.t, (t_acc, bad.t)
    return run


def attach_stall_report(result: SimulationResult, estimator: AbstractEstimator, criterion, *, stacklevel: int = 2):
    """Run the stall detector on ``result`` (gain from ``estimator``), store it in ``result.stall``, warn if stalled.

    Shared by every engine; ``criterion`` None skips the check. On a failed run the check covers the
    outputs kept (up to the failure); it is skipped when those hold a non-finite regressor or ``Delta``.
    """
    if criterion is None or result.t.size < 2:
        return result
    if not (np.all(np.isfinite(result.omega)) and (result.delta is None or np.all(np.isfinite(result.delta)))):
        return result
    result.stall = check_stall(result, criterion, gamma=estimator.gamma, warn=False)
    if result.stall.stalled:
        warnings.warn(result.stall.message, StalledEstimatorWarning, stacklevel=stacklevel)
    return result


def _collect(loop: ClosedLoop, t, S, *, status, message, counters, engine, theta_true_estimate, settings,
             nonfinite=None, s0=None):
    """Assemble a SimulationResult from states sampled at times ``t``.

    Samples from the first one with a non-finite signal on are dropped (the run is then marked failed).
    """
    N = t.shape[0]
    n = loop.n
    if N == 0:
        S = np.zeros((0, n + loop.nz + loop.ne + loop.nc))
    us, thu, Ys, Oms, ds = [], [], [], [], []
    for k in range(N):
        u, th, Y, Om, d = loop.signals(t[k], S[k])
        us.append(u)
        thu.append(th)
        Ys.append(Y)
        Oms.append(Om)
        ds.append(d)
    est = np.array([loop.estimator.output(S[k, n + loop.nz:n + loop.nz + loop.ne]) for k in range(N)])
    if N == 0:   # a run that failed before its first output time: empty outputs of the right widths
        u, th, Y, Om, d = loop.signals(0.0, s0)
        us, thu, Ys, Oms = (np.zeros((0,) + np.shape(a)) for a in (u, th, Y, Om))
        est = np.zeros((0,) + np.shape(loop.estimator.output(loop.estimator.state)))
    delta = np.array(ds, dtype=float)
    arrays = dict(x=S[:, :n].copy(), u=np.asarray(us, dtype=float), theta_hat=est,
                  theta_used=np.asarray(thu, dtype=float), y=np.asarray(Ys, dtype=float),
                  omega=np.asarray(Oms, dtype=float))
    if N and delta.size and not np.all(np.isnan(delta)):
        arrays["delta"] = delta
    labels = dict(x="x", u="u (controller output)", theta_hat="theta_hat", theta_used="theta_used (parameter of "
                  "the controller)", y="Y", omega="Omega", delta="Delta")
    finite = np.ones(N, dtype=bool)
    first = None
    for key, arr in arrays.items():
        ok = np.all(np.isfinite(arr.reshape(N, -1)), axis=1) if N else finite
        if not ok.all():
            k_bad = int(np.argmin(ok))
            if first is None or k_bad < first[1]:
                first = (key, k_bad)
            finite &= ok
    if first is not None:
        key, k_bad = first
        keep = int(np.argmin(finite))
        if status >= 0 or nonfinite is None:
            nonfinite = dict(signal=labels[key], t=float(t[k_bad]), t_last_step=float(t[keep - 1]) if keep else 0.0)
            message = (f"stopped: {labels[key]} became non-finite (NaN or inf) at the output time t = "
                       f"{t[k_bad]:.6g}; outputs end at t = {t[keep - 1] if keep else 0.0:.6g}")
            status = STATUS_NONFINITE
        t, S = t[:keep], S[:keep]
        arrays = {key: arr[:keep] for key, arr in arrays.items()}
        N = keep
    delta_out = arrays.get("delta")
    names = loop.names()
    if names:
        settings = dict(settings, names=names)
    xs = None
    if loop.controller.x_star(0.0) is not None:
        xs = np.array([loop.controller.x_star(tk) for tk in t], dtype=float).reshape(N, n)
    result = SimulationResult(
        t=np.asarray(t, dtype=float), x=arrays["x"], u=arrays["u"], theta_hat=arrays["theta_hat"],
        theta_used=arrays["theta_used"], delta=delta_out, y=arrays["y"], omega=arrays["omega"], x_star=xs,
        theta_true=None if theta_true_estimate is None else np.asarray(theta_true_estimate, dtype=float),
        status=status, message=message, engine=engine, settings=settings, nonfinite=nonfinite, **counters,
        xc=np.asarray(S[:, n + loop.nz + loop.ne:], dtype=float).reshape(N, loop.nc).copy() if loop.nc else None)
    return result
