"""The scipy solver of the adaptive closed loop: ``solve_ivp`` on :meth:`ClosedLoop.rhs` (:class:`ScipySolver`).

The loop is stiff with the paper's gains (closed-loop plant modes of a few
10^3 1/s, estimator modes ``gamma_g |Omega|^2`` up to ~5e6 1/s), so the
default integrator is scipy's LSODA, which switches to BDF when it detects
stiffness; ``Radau`` or ``BDF`` can be selected too. Explicit methods are
refused for that reason unless asked for with ``allow_explicit=True``.

A signal that becomes non-finite during the run stops the integrator's step;
the integration is then restarted from the last accepted step with steps at
most half the distance to the failing evaluation, until that distance is below
``1e-9 max(1, t)`` (a genuine blow-up or a time-triggered NaN: the run fails
with ``status = -1``) or the integration passes it (the NaN came from a trial
stage off the trajectory: the run continues, ``settings["nonfinite_restarts"]``
counts the restarts).
"""

from __future__ import annotations

import numpy as np

from .._validation import (
    bound_arg,
    integer_arg,
    max_step_arg,
    output_times,
    positive_scalar,
    tolerance_arg,
)
from ..inputs import OpenLoop
from ..loop import ClosedLoop, _LoopShapeError, _NonFiniteSignal
from ..results import (
    STATUS_INTEGRATOR,
    STATUS_NONFINITE,
    SimulationResult,
    assemble_result,
    cut_at_nonfinite,
)
from .base import Problem, Solver

__all__ = ["METHOD_NAMES", "ScipySolver"]

_EXPLICIT = {"RK45", "RK23", "DOP853"}
_STIFF = ("LSODA", "Radau", "BDF")
#: the integrators of scipy.integrate that ScipySolver takes by name
METHOD_NAMES = _STIFF + ("RK45", "RK23", "DOP853")
#: default number of evaluations of the loop's field before a run is stopped
MAX_NFEV = 1_000_000


class ScipySolver(Solver):
    """``solve_ivp`` on the whole loop's field (:meth:`ClosedLoop.rhs`): any estimator, input and loop option.

    Parameters
    ----------
    method : str or scipy OdeSolver subclass, default "LSODA"
        Stiff-capable methods ("LSODA", "Radau", "BDF") unless ``allow_explicit``
        (then also "RK45", "RK23", "DOP853"), or an ``OdeSolver`` subclass.
    rtol, atol : float, default 1e-9, 1e-11
        Finite scalars, ``atol > 0`` and ``rtol >= 100 eps`` (scipy would silently raise a smaller one).
    max_step : float > 0 or inf
    allow_explicit : bool
        Accept an explicit method on the stiff loop.
    max_nfev : int >= 1
        Budget of evaluations of the loop's field (restarts included); when it is spent the run
        stops with ``status = -2`` and a message (the circuit's 20 s G+D run takes ~22 000).

    Raises
    ------
    ValueError, TypeError
        An option out of its domain, named with what was expected and what was given.
    """

    name = "scipy"

    def __init__(self, method=None, *, rtol: float | None = None, atol: float | None = None,
                 max_step: float = np.inf, allow_explicit: bool = False, max_nfev: int = MAX_NFEV):
        self._given = dict(method=method, rtol=rtol, atol=atol, max_step=max_step, allow_explicit=allow_explicit,
                           max_nfev=max_nfev)
        method = "LSODA" if method is None else method
        if isinstance(method, str):
            if method not in METHOD_NAMES:
                raise ValueError(f"method: expected one of {', '.join(map(repr, _STIFF))} (or, with "
                                 f"allow_explicit=True, {', '.join(map(repr, sorted(_EXPLICIT)))}), got {method!r}")
            if method in _EXPLICIT and not allow_explicit:
                raise ValueError(f"method: {method!r} is explicit and the adaptive loop is stiff (estimator modes up "
                                 "to gamma_g*|Omega|^2); expected 'LSODA', 'Radau' or 'BDF', or pass "
                                 "allow_explicit=True")
        elif not (isinstance(method, type) and issubclass(method, _scipy_integrate().OdeSolver)):
            raise TypeError(f"method: expected one of {', '.join(map(repr, _STIFF))} or a scipy OdeSolver subclass, "
                            f"got {type(method).__name__}")
        self.method = method
        self.rtol = tolerance_arg("rtol", 1e-9 if rtol is None else rtol, 100 * np.finfo(float).eps)
        self.atol = tolerance_arg("atol", 1e-11 if atol is None else atol)
        self.max_step = max_step_arg(max_step)
        self.max_nfev = integer_arg("max_nfev", max_nfev, 1)

    def options(self) -> dict:
        return dict(self._given)

    def run(self, problem: Problem) -> SimulationResult:
        """``solve_ivp`` of the loop on ``[0, t_final]`` (restarted after non-finite evaluations), assembled."""
        p = problem
        t_final = positive_scalar("t_final", p.t_final)
        t_eval = output_times(p.t_eval, p.n_points, t_final)
        loop = ClosedLoop(p.plant, p.regression, p.estimator, p.controller, theta=p.theta, sources=p.sources,
                          measurement_noise=p.measurement_noise, noisy_control=p.noisy_control)
        p.controller.check_horizon(t_final)
        s0 = loop.start(p.x0)
        x_bound = bound_arg(s0[:loop.n], p.x_bound)
        events = None
        if x_bound is not None:
            n = loop.n

            def events(t, s):
                return x_bound - np.max(np.abs(s[:n]))

            events.terminal = True
        run = _integrate(loop, s0, t_final, t_eval, self.method,
                         dict(rtol=self.rtol, atol=self.atol, max_step=self.max_step), events, max_nfev=self.max_nfev)
        message = run.message
        if run.status == 1:
            message = f"stopped: max |x_i| exceeded x_bound = {x_bound:g} at t = {run.t_event:.6g}"
        extra = {} if p.measurement_noise is None else dict(measurement_noise=repr(p.measurement_noise),
                                                            noisy_control=bool(p.noisy_control))
        if x_bound is not None:
            extra["x_bound"] = x_bound
        if isinstance(p.controller, OpenLoop):
            extra["input"] = repr(p.controller)
        if run.restarts:
            extra["nonfinite_restarts"] = run.restarts
        name = self.method if isinstance(self.method, str) else self.method.__name__
        return _collect(loop, run.t, run.S_of(s0.size), status=run.status, message=message,
                        counters=dict(nfev=run.nfev, njev=run.njev, nlu=run.nlu, nsteps=0),
                        engine=f"scipy-{name}", theta_true_estimate=p.theta_true_estimate,
                        settings=dict(p.settings or {}, engine="scipy", method=name, rtol=self.rtol, atol=self.atol,
                                      **extra),
                        nonfinite=run.nonfinite, s0=s0)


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



#: the signals of a result, as named in the message of a run whose outputs end at a non-finite one
_LABELS = dict(x="x", u="u (controller output)", theta_hat="theta_hat",
               theta_used="theta_used (parameter of the controller)", y="Y", omega="Omega", delta="Delta")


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
    arrays, first = cut_at_nonfinite(dict(arrays, t=t, S=S), unchecked=("t", "S"))
    if first is not None and (status >= 0 or nonfinite is None):
        key, keep = first
        nonfinite = dict(signal=_LABELS[key], t=float(t[keep]), t_last_step=float(t[keep - 1]) if keep else 0.0)
        message = (f"stopped: {_LABELS[key]} became non-finite (NaN or inf) at the output time t = "
                   f"{t[keep]:.6g}; outputs end at t = {t[keep - 1] if keep else 0.0:.6g}")
        status = STATUS_NONFINITE
    S = arrays["S"]
    N = S.shape[0]
    return assemble_result(
        loop, np.asarray(arrays["t"], dtype=float), x=arrays["x"], u=arrays["u"], theta_hat=arrays["theta_hat"],
        theta_used=arrays["theta_used"], delta=arrays.get("delta"), y=arrays["y"], omega=arrays["omega"],
        xc=np.asarray(S[:, n + loop.nz + loop.ne:], dtype=float).reshape(N, loop.nc).copy() if loop.nc else None,
        settings=settings, theta_true=theta_true_estimate, status=status, message=message, engine=engine,
        nonfinite=nonfinite, **counters)
