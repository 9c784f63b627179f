"""The compiled solver of the adaptive closed loop (:class:`CompiledSolver`, ``engine="fast"``).

It runs :func:`powerbalance.compiled.api.simulate_fast`: the smooth block
(plant, controller state, filters, second stage) with an L-stable Rosenbrock
method and the estimator's first stage by its own collocation step, compiled
with numba (:mod:`powerbalance.compiled`). numba is imported on the first run.
"""

from __future__ import annotations

import numpy as np

from .._validation import (
    integer_arg,
    max_step_arg,
    nonnegative_scalar,
    positive_scalar,
    tolerance_arg,
)
from .base import Problem, Solver

__all__ = ["COMPILED_METHODS", "CompiledSolver"]

#: the Rosenbrock methods of the compiled engine (:mod:`powerbalance.compiled.tableaus`)
COMPILED_METHODS = ("rodas5p", "rodas4", "ros34pw2")
_SCHEMES = ("auto", "partitioned", "block")


class CompiledSolver(Solver):
    """The compiled partitioned scheme (:func:`powerbalance.compiled.api.simulate_fast`).

    Closed loops only (a static or dynamic certainty-equivalent controller),
    numba-compilable user functions, no measurement noise or ``x_bound``;
    G+D, normalised G+D, LS+D, DREM, the gradient estimator and box
    projections. Its first run of a loop compiles the loop's model (seconds;
    then cached on disk, keyed by the model's content).

    Parameters
    ----------
    method : {"rodas5p", "rodas4", "ros34pw2"}, default "rodas5p"
        Rosenbrock method of the smooth block.
    rtol, atol : float, optional
        Tolerances of the local error estimates; None: the engine's default for the estimator
        (:func:`~powerbalance.compiled.api.simulate_fast`).
    dt : float, optional
        Fixed step instead of error control.
    first_step, max_step, min_step : float
        Step-size bounds of the adaptive mode.
    corr_tol : float
        Redo a smooth step with the new first-stage polynomial when the prediction error exceeds
        ``corr_tol`` times the tolerance.
    max_steps : int >= 1
    scheme : {"auto", "partitioned", "block"}
        Where the estimator's first stage is integrated.

    Raises
    ------
    ValueError, TypeError
        An option out of its domain, named with what was expected and what was given.
    """

    name = "fast"

    def __init__(self, method: str | None = None, *, rtol: float | None = None, atol: float | None = None,
                 dt: float | None = None, first_step: float = 1e-5, max_step: float = np.inf,
                 min_step: float = 1e-12, corr_tol: float = 0.3, max_steps: int = 10_000_000, scheme: str = "auto"):
        self._given = dict(method=method, rtol=rtol, atol=atol, dt=dt, first_step=first_step, max_step=max_step,
                           min_step=min_step, corr_tol=corr_tol, max_steps=max_steps, scheme=scheme)
        method = "rodas5p" if method is None else method
        if not isinstance(method, str) or method not in COMPILED_METHODS:
            raise ValueError(f"method: expected one of {sorted(COMPILED_METHODS)}, got {method!r}")
        if not isinstance(scheme, str) or scheme not in _SCHEMES:
            raise ValueError(f"scheme: expected 'auto', 'partitioned' or 'block', got {scheme!r}")
        self._kwargs = dict(
            method=method, scheme=scheme,
            rtol=None if rtol is None else tolerance_arg("rtol", rtol),
            atol=None if atol is None else tolerance_arg("atol", atol),
            dt=None if dt is None else positive_scalar("dt", dt),
            first_step=positive_scalar("first_step", first_step), max_step=max_step_arg(max_step),
            min_step=nonnegative_scalar("min_step", min_step), corr_tol=positive_scalar("corr_tol", corr_tol),
            max_steps=integer_arg("max_steps", max_steps, 1))

    def options(self) -> dict:
        return dict(self._given)

    def refusal(self, problem: Problem) -> str | None:
        given = problem.loop_options()
        if given:
            return f"{', '.join(given)}: options of the scipy solver only"
        from ..control import CertaintyEquivalentController, DynamicController

        if not isinstance(problem.controller, (CertaintyEquivalentController, DynamicController)):
            return (f"controller: an input of type {type(problem.controller).__name__} (open loop) is not "
                    "implemented in the compiled loop")
        return _estimator_refusal(problem.estimator)

    def kernel_scheme(self, problem: Problem) -> int:
        """Where ``problem``'s estimator runs its first stage in the compiled loop (``Dims.fs``, which selects the
        kernels the run needs: :func:`powerbalance.compiled.calls.kernels_of`); nothing is compiled."""
        from ..compiled.api import scheme_of

        return scheme_of(problem.estimator, self._kwargs["scheme"])[0]

    def run(self, problem: Problem):
        """The compiled run of ``problem`` (raises :class:`~powerbalance.compiled.status.FastCompileError` for a
        loop the engine does not support, ``ValueError`` for a loop option it does not offer)."""
        return self._run(problem, None)

    def _run(self, problem: Problem, key: str | None):
        """:meth:`run`; ``key`` is the loop's :func:`~powerbalance.compiled.warm.loop_key` where the caller has it."""
        given = problem.loop_options()
        if given:
            raise ValueError(f"{', '.join(given)}: options of engine='scipy' only")
        from ..compiled import warm
        from ..compiled.api import simulate_fast

        p = problem
        result = simulate_fast(p.plant, p.regression, p.estimator, p.controller, theta=p.theta, x0=p.x0,
                               t_final=p.t_final, sources=p.sources, t_eval=p.t_eval, n_points=p.n_points,
                               theta_true_estimate=p.theta_true_estimate, settings=p.settings, **self._kwargs)
        warm.mark_model_ready(key if key is not None else
                              warm.loop_key(p.plant, p.regression, p.estimator, p.controller, p.sources))
        return result


def _estimator_refusal(estimator) -> str | None:
    """Why the compiled engine cannot integrate ``estimator`` (None if it can): the estimator offers no compiled
    field, or its projection is not a box (both asked of the estimator's own faces, nothing compiled)."""
    from ..estimators.gd import GDEstimator, NormalizedGDEstimator
    from ..estimators.gradient import GradientEstimator

    kind = type(estimator).__name__
    if not isinstance(estimator, (GDEstimator, NormalizedGDEstimator, GradientEstimator)):
        try:
            estimator.compiled_field()
        except (AttributeError, TypeError) as exc:
            return f"estimator of type {kind} is not supported ({exc})"
    if getattr(estimator, "projection", None) is not None:
        try:
            estimator.compiled_projection()
        except (AttributeError, TypeError) as exc:
            return f"the parameter projection of {kind} is not implemented in the compiled loop ({exc})"
    return None
