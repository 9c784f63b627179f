"""Closed-loop simulation: plant + regression filters + estimator + certainty-equivalent control.

This is the only module that knows every layer. Data flows one way:
plant state -> regression signals ``(Y, Omega)`` -> estimator -> estimate ->
controller -> plant input.

A solver integrates the loop (:mod:`powerbalance.solvers`): ``solver=`` takes
a :class:`~powerbalance.solvers.ScipySolver`, a
:class:`~powerbalance.solvers.CompiledSolver` or an
:class:`~powerbalance.solvers.AutoSolver` (the default), or ``engine=`` names
one and the integrator options are given as keywords. Every solver returns the
same :class:`~powerbalance.results.SimulationResult`; the stall report is
attached here, the same for all.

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

import warnings

import numpy as np

from ._stack import user_stacklevel
from .consistency import warn_if_mismatched
from .control import CertaintyEquivalentController
from .diagnostics import StallCriterion, StalledEstimatorWarning, check_divergence, check_stall
from .estimators.base import AbstractEstimator
from .inputs import OpenLoop
from .loop import ClosedLoop
from .model import Plant
from .regression import FilteredRegression
from .results import SimulationResult
from .solvers import ENGINES, Solver, solver_for
from .solvers.auto import ENV_ENGINE, default_engine
from .solvers.base import Problem
from .solvers.scipy_ivp import MAX_NFEV

__all__ = ["ClosedLoop", "simulate"]

#: re-exported: the environment variable naming the default engine and the engine of a call that names none
_REEXPORTED = (ENV_ENGINE, default_engine)


def simulate(plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
             controller: CertaintyEquivalentController | OpenLoop, *, theta, x0, t_final: float, sources=None,
             t_eval=None, n_points: int = 2001, method: str | None = None, rtol: float | None = None,
             atol: float | None = None, max_step: float = np.inf, allow_explicit: bool = False,
             theta_true_estimate=None, settings: dict | None = None, measurement_noise=None,
             noisy_control: bool = False, stall: StallCriterion | None = StallCriterion(),
             x_bound: float | None = None, max_nfev: int = MAX_NFEV, engine: str | None = None,
             solver: Solver | str | None = None, **kwargs) -> SimulationResult:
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
    solver : Solver or str, optional
        The integrator (:mod:`powerbalance.solvers`), with its options:
        ``ScipySolver(method="Radau", rtol=1e-10)``, ``CompiledSolver(dt=1e-3)``,
        ``AutoSolver(scipy=..., compiled=...)``, or an engine's name. With a
        solver, the integrator options below (``engine``, ``method``, ``rtol``,
        ``atol``, ``max_step``, ``allow_explicit``, ``max_nfev`` and the compiled
        engine's keywords) are not given here: they belong to the solver.
    engine : {"auto", "scipy", "fast"}, optional
        ``"auto"`` (the default, unless the environment variable
        ``POWERBALANCE_ENGINE`` names another; :class:`~powerbalance.solvers.AutoSolver`):
        the compiled engine when it supports the loop and nothing needs
        compiling -- its driver is compiled on this machine and the loop's
        model was compiled before (:mod:`powerbalance.compiled.warm`) -- or
        once the loop's scipy runs in this process have taken as long as
        compiling its model; scipy otherwise (a driver not compiled yet is
        then compiled in a background process for later runs). ``settings["engine"]`` says which
        ran and ``settings["engine_reason"]`` why. Options of one engine only
        select it. ``"scipy"``:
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
    given = [name for name, value, default in (("engine", engine, None), ("method", method, None),
                                                ("rtol", rtol, None), ("atol", atol, None),
                                                ("max_step", max_step, np.inf), ("allow_explicit", allow_explicit, False),
                                                ("max_nfev", max_nfev, MAX_NFEV))
             if value is not default] + sorted(kwargs)      # given by the caller (a default is the same object)
    if solver is None:
        solver = solver_for(engine, method=method, rtol=rtol, atol=atol, max_step=max_step,
                            allow_explicit=allow_explicit, max_nfev=max_nfev, **kwargs)
    elif given:
        raise ValueError(f"{', '.join(given)}: options of the solver, and a solver is given: pass them to it "
                         f"(e.g. ScipySolver(method='Radau'), CompiledSolver(dt=1e-3)), got solver={solver!r}")
    elif isinstance(solver, str):
        solver = solver_for(solver)
    elif not isinstance(solver, Solver):
        raise TypeError(f"solver: expected a powerbalance.solvers.Solver (ScipySolver, CompiledSolver, "
                        f"AutoSolver) or one of {', '.join(map(repr, ENGINES))}, got {type(solver).__name__}")
    if stall is not None and not isinstance(stall, StallCriterion):
        raise TypeError(f"stall: expected a StallCriterion or None, got {type(stall).__name__}")
    if isinstance(plant, Plant) and hasattr(regression, "power_balance"):
        warn_if_mismatched(plant, regression.power_balance, theta, x0)   # once per plant and power balance
    problem = Problem(plant, regression, estimator, controller, theta=theta, x0=x0, t_final=t_final,
                      sources=sources, t_eval=t_eval, n_points=n_points, theta_true_estimate=theta_true_estimate,
                      settings=dict(settings or {}, solver=repr(solver)), measurement_noise=measurement_noise,
                      noisy_control=noisy_control, x_bound=x_bound)
    result = solver.run(problem)
    attach_stall_report(result, estimator, stall)
    check_divergence(result, estimator)
    return result


def attach_stall_report(result: SimulationResult, estimator: AbstractEstimator, criterion, *,
                        stacklevel: int | None = None):
    """Run the stall detector on ``result`` (gain from ``estimator``), store it in ``result.stall``, warn if stalled.

    Shared by every engine; ``criterion`` None skips the check. On a failed run the check covers the
    outputs kept (up to the failure); it is skipped when those hold a non-finite regressor or ``Delta``.
    The warning names the caller's line outside the package unless ``stacklevel`` is given.
    """
    if criterion is None or result.t.size < 2:
        return result
    if not (np.all(np.isfinite(result.omega)) and (result.delta is None or np.all(np.isfinite(result.delta)))):
        return result
    result.stall = check_stall(result, criterion, gamma=estimator.gamma, warn=False)
    if result.stall.stalled:
        warnings.warn(result.stall.message, StalledEstimatorWarning,
                      stacklevel=user_stacklevel() if stacklevel is None else stacklevel)
    return result
