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

An identification experiment runs the same loop open: pass an
:class:`~powerbalance.inputs.OpenLoop` (e.g. :func:`~powerbalance.inputs.multisine`)
in place of the controller; the estimator still runs, the input ignores it.
"""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp

from ._validation import as_sources, as_vector, call_checked, positive_scalar, reject_unknown
from .control import AbstractInput, CertaintyEquivalentController
from .diagnostics import StallCriterion, StalledEstimatorWarning, check_stall
from .estimators.base import AbstractEstimator
from .inputs import OpenLoop
from .model import Plant
from .regression import FilteredRegression
from .results import SimulationResult

__all__ = ["ClosedLoop", "simulate"]

_EXPLICIT = {"RK45", "RK23", "DOP853"}


class ClosedLoop:
    """Plant, regression, estimator and controller wired together (Proposition 3).

    The flat state is ``[x (n), filter states, estimator state]``.

    Parameters
    ----------
    plant : Plant
    regression : FilteredRegression  (PBEP or StandardLRE)
    estimator : AbstractEstimator    started from its current state
    controller : CertaintyEquivalentController or OpenLoop (any AbstractInput)
        The certainty-equivalent law, or a prescribed open-loop input (identification experiment).
    theta : array_like (q,)          true plant parameters
    sources : callable ``t -> (n_p - m,)`` or array_like, optional
        External sources ``E`` (remark on ports ``u_p = col(u, E)``).
    measurement_noise : callable ``t -> (n,)``, optional
        Added to ``x`` where the regression measures it (and ``y_p`` for it).
    noisy_control : bool
        The controller also sees ``x + v``.
    """

    def __init__(self, plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
                 controller: CertaintyEquivalentController | OpenLoop, *, theta, sources=None,
                 measurement_noise=None, noisy_control: bool = False, **kwargs):
        reject_unknown("ClosedLoop", kwargs)
        for name, obj, cls, what in (
                ("plant", plant, Plant, "Plant"), ("regression", regression, FilteredRegression, "FilteredRegression"),
                ("estimator", estimator, AbstractEstimator, "AbstractEstimator"),
                ("controller", controller, AbstractInput,
                 "CertaintyEquivalentController or an OpenLoop (an AbstractInput)")):
            if not isinstance(obj, cls):
                raise TypeError(f"{name}: expected a {what}, got {type(obj).__name__}")
        if estimator.p != regression.p:
            raise ValueError(f"estimator: expected a regressor of length p = {regression.p} "
                             f"(from the regression), got an estimator for p = {estimator.p}")
        if controller.m != plant.m:
            raise ValueError(f"controller: expected m = {plant.m} controls, got m = {controller.m}")
        self.plant, self.regression, self.estimator, self.controller = plant, regression, estimator, controller
        self.theta = as_vector("theta", theta, plant.q)
        self._sources = as_sources(sources, plant.n_sources)
        self.n, self.nz = plant.n, regression.n_states
        self.ne = estimator.n_states
        if measurement_noise is not None:
            call_checked("measurement_noise", measurement_noise, (0.0,), (plant.n,))
        self._noise = measurement_noise
        self._noisy_control = bool(noisy_control)

    def measured(self, t, x) -> np.ndarray:
        """The state as measured at ``t``: ``x + v(t)`` (``x`` without measurement noise)."""
        return x if self._noise is None else x + np.asarray(self._noise(t), dtype=float)

    def sources(self, t) -> np.ndarray:
        return np.atleast_1d(np.asarray(self._sources(t), dtype=float))

    def _split(self, s):
        n, nz = self.n, self.nz
        return s[:n], s[n:n + nz], s[n + nz:]

    def ports(self, t, x, e):
        u = self.controller(x, self.estimator.output(e), t)
        if u.shape != (self.plant.m,):
            raise ValueError(f"beta: expected it to return shape ({self.plant.m},), got {u.shape}")
        return u, np.concatenate([u, self.sources(t)])

    def initial_state(self, x0) -> np.ndarray:
        """Flat state at t = 0, with the filters started so that the regression is exact."""
        x0 = as_vector("x0", x0, self.n)
        e0 = self.estimator.state
        xm = self.measured(0.0, x0)
        u, u_p = self.ports(0.0, xm if self._noisy_control else x0, e0)
        y_p = self.plant.output(xm, u_p, self.theta)
        z0 = self.regression.initial_state(xm, u_p, y_p)
        return np.concatenate([x0, z0, e0])

    def rhs(self, t, s) -> np.ndarray:
        """Closed-loop vector field."""
        x, z, e = self._split(s)
        xm = self.measured(t, x)
        u, u_p = self.ports(t, xm if self._noisy_control else x, e)
        y_p = self.plant.output(xm, u_p, self.theta)
        dx = self.plant.dynamics(x, u_p, self.theta)
        dz, Y, Om = self.regression.evaluate(z, xm, u_p, y_p)
        de = self.estimator.rhs(e, Y, Om)
        return np.concatenate([dx, dz, de])

    def signals(self, t, s):
        """``u, theta_used, Y, Omega, Delta`` at one instant."""
        x, z, e = self._split(s)
        xm = self.measured(t, x)
        u, u_p = self.ports(t, xm if self._noisy_control else x, e)
        y_p = self.plant.output(xm, u_p, self.theta)
        Y, Om = self.regression.signals(z, xm, u_p, y_p)
        return u, self.controller.parameters(self.estimator.output(e)), Y, Om, self.estimator.delta_of(e)


def simulate(plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
             controller: CertaintyEquivalentController | OpenLoop, *, theta, x0, t_final: float, sources=None,
             t_eval=None, n_points: int = 2001, method: str = "LSODA", rtol: float = 1e-9, atol: float = 1e-11,
             max_step: float = np.inf, allow_explicit: bool = False, theta_true_estimate=None,
             settings: dict | None = None, measurement_noise=None, noisy_control: bool = False,
             stall: StallCriterion | None = StallCriterion(), x_bound: float | None = None,
             **kwargs) -> SimulationResult:
    """Simulate the adaptive closed loop of Proposition 3 in continuous time.

    Parameters
    ----------
    plant, regression, estimator, controller
        The layers; the estimator starts from its current state and is not modified.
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
        Output times (default ``n_points`` equally spaced points).
    method : {"LSODA", "Radau", "BDF"}
        scipy integrator; stiff-capable methods only unless ``allow_explicit``.
    rtol, atol : float
        Tolerances of the integrator.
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
    stall : StallCriterion or None
        Criterion of the stall detector (None: no check). The report is
        ``result.stall``; a :class:`~powerbalance.diagnostics.StalledEstimatorWarning`
        is emitted when the run stalled.

    Returns
    -------
    SimulationResult
    """
    reject_unknown("simulate", kwargs)
    t_final = positive_scalar("t_final", t_final)
    if method in _EXPLICIT and not allow_explicit:
        raise ValueError(f"method: {method!r} is explicit and the adaptive loop is stiff (estimator modes up to "
                         "gamma_g*|Omega|^2); expected 'LSODA', 'Radau' or 'BDF', or pass allow_explicit=True")
    loop = ClosedLoop(plant, regression, estimator, controller, theta=theta, sources=sources,
                      measurement_noise=measurement_noise, noisy_control=noisy_control)
    controller.check_horizon(t_final)
    s0 = loop.initial_state(x0)
    if t_eval is None:
        t_eval = np.linspace(0.0, t_final, int(n_points))
    t_eval = np.asarray(t_eval, dtype=float)
    events = None
    if x_bound is not None:
        x_bound = positive_scalar("x_bound", x_bound)
        n = loop.n

        def events(t, s):
            return x_bound - np.max(np.abs(s[:n]))

        events.terminal = True
    sol = solve_ivp(loop.rhs, (0.0, t_final), s0, method=method, t_eval=t_eval, rtol=rtol, atol=atol,
                    max_step=max_step, events=events)
    message = str(sol.message)
    if sol.status == 1:
        message = f"stopped: max |x_i| exceeded x_bound = {x_bound:g} at t = {sol.t_events[0][0]:.6g}"
    extra = {} if measurement_noise is None else dict(measurement_noise=repr(measurement_noise),
                                                      noisy_control=bool(noisy_control))
    if x_bound is not None:
        extra["x_bound"] = x_bound
    if isinstance(controller, OpenLoop):
        extra["input"] = repr(controller)
    result = _collect(loop, sol.t, sol.y.T, status=int(sol.status), message=message,
                      counters=dict(nfev=int(sol.nfev), njev=int(sol.njev), nlu=int(sol.nlu), nsteps=0),
                      engine=f"scipy-{method}", theta_true_estimate=theta_true_estimate,
                      settings=dict(settings or {}, method=method, rtol=rtol, atol=atol, **extra))
    attach_stall_report(result, estimator, stall, stacklevel=3)
    return result


def attach_stall_report(result: SimulationResult, estimator: AbstractEstimator, criterion, *, stacklevel: int = 2):
    """Run the stall detector on ``result`` (gain from ``estimator``), store it in ``result.stall``, warn if stalled.

    Shared by every engine; ``criterion`` None skips the check.
    """
    if criterion is None or result.t.size < 2:
        return result
    result.stall = check_stall(result, criterion, gamma=estimator.gamma, warn=False)
    if result.stall.stalled:
        warnings.warn(result.stall.message, StalledEstimatorWarning, stacklevel=stacklevel)
    return result


def _collect(loop: ClosedLoop, t, S, *, status, message, counters, engine, theta_true_estimate, settings):
    """Assemble a SimulationResult from states sampled at times ``t``."""
    N = t.shape[0]
    n = loop.n
    us, thu, Ys, Oms, ds = [], [], [], [], []
    for k in range(N):
        u, th, Y, Om, d = loop.signals(t[k], S[k])
        us.append(u)
        thu.append(th)
        Ys.append(Y)
        Oms.append(Om)
        ds.append(d)
    est = np.array([loop.estimator.output(S[k, n + loop.nz:]) for k in range(N)])
    delta = np.array(ds)
    xs = None
    if loop.controller.x_star(0.0) is not None:
        xs = np.array([loop.controller.x_star(tk) for tk in t])
    return SimulationResult(
        t=t, x=S[:, :n].copy(), u=np.array(us), theta_hat=est, theta_used=np.array(thu),
        delta=None if np.all(np.isnan(delta)) else delta, y=np.array(Ys), omega=np.array(Oms), x_star=xs,
        theta_true=None if theta_true_estimate is None else np.asarray(theta_true_estimate, dtype=float),
        status=status, message=message, engine=engine, settings=settings, **counters)
