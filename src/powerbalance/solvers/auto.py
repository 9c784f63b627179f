"""The default solver: the one that is fastest end to end for the call (:class:`AutoSolver`), and the engine names.

The compiled solver runs the circuit's 20 s loop in ~3 ms against ~0.5 s on
scipy, but its first use on a machine compiles the driver (40-60 s, once per
installation) and its first run of a loop compiles the loop's model (4-6 s,
once per model; both then cached on disk). :class:`AutoSolver` therefore runs
a loop compiled when nothing needs compiling; a loop whose model is not
compiled runs on scipy until its scipy runs in this process have taken as long
as a model's compilation, and is compiled then (the rent-or-buy rule: whatever
the number of runs, never more than twice the time of the better of "compile
at once" and "never compile"; BENCHMARKS.md measures both); while the driver
is not compiled, scipy runs and the driver is compiled in a background process
for later runs (:mod:`powerbalance.compiled.warm`). ``settings["engine"]``
says which solver ran and ``settings["engine_reason"]`` why.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .base import Problem, Solver
from .compiled import COMPILED_METHODS, CompiledSolver
from .scipy_ivp import MAX_NFEV, METHOD_NAMES, ScipySolver

__all__ = ["ENGINES", "ENV_ENGINE", "AutoSolver", "default_engine", "solver_for"]

#: environment variable naming the default engine ("auto", "scipy" or "fast")
ENV_ENGINE = "POWERBALANCE_ENGINE"
#: the engine names of ``simulate(engine=...)``
ENGINES = ("auto", "scipy", "fast")
#: options of the compiled solver only: giving one to ``engine="auto"`` selects it
FAST_OPTIONS = ("dt", "first_step", "min_step", "corr_tol", "max_steps", "scheme")
#: options of the scipy solver only
SCIPY_OPTIONS = ("allow_explicit", "max_nfev")
#: seconds spent in this process on scipy runs of each loop (:func:`powerbalance.compiled.warm.loop_key`)
#: whose model was not compiled
_SCIPY_SECONDS: dict = {}
#: the expected cost of compiling a loop's model on this machine [s]: the last compilation measured in this
#: process (``settings["build_seconds"]`` of a compiled run that compiled), 4 s before one
_COMPILE_SECONDS = [4.0]
#: a build that took longer than this compiled (loading a cached model takes ~0.03 s)
_BUILD_COMPILED = 0.5
#: loop keys the compiled engine refused in this process (a function numba cannot compile), with the reason:
#: not tried again
_REFUSED: dict = {}


def default_engine() -> str:
    """The engine of a call that names none: ``POWERBALANCE_ENGINE`` if set, else ``"auto"``."""
    return os.environ.get(ENV_ENGINE) or "auto"


class AutoSolver(Solver):
    """The compiled solver where it runs the loop without compiling, scipy otherwise (the default of ``simulate``).

    For each run, in order: a loop option only scipy has (measurement noise,
    ``x_bound``) selects ``scipy``; a driver not compiled on this machine
    selects ``scipy`` and starts its compilation in a background process; a
    loop whose compiled model is cached (run compiled before, in this or any
    process) selects ``compiled``; a loop whose model is not compiled runs on
    ``scipy`` until its scipy runs in this process have taken as long as one
    compilation of a model (measured: the last one in this process, 4 s before
    one), and then on ``compiled``, whose first run compiles the model (the
    rent-or-buy rule: for any number of runs of the loop, at most twice the
    time of the better of compiling at once and never compiling). A loop the
    compiled engine does not support (open loop,
    IV-LS+D, a function numba cannot compile) runs on scipy.
    ``settings["engine_requested"]`` is ``"auto"`` and
    ``settings["engine_reason"]`` says why.

    Parameters
    ----------
    scipy : ScipySolver, optional
        The scipy solver to use (default ``ScipySolver()``).
    compiled : CompiledSolver, optional
        The compiled solver to use (default ``CompiledSolver()``).
    """

    name = "auto"

    def __init__(self, scipy: ScipySolver | None = None, compiled: CompiledSolver | None = None, *,
                 _only: str | None = None, _why: str | None = None):
        if scipy is not None and not isinstance(scipy, ScipySolver):
            raise TypeError(f"scipy: expected a ScipySolver, got {type(scipy).__name__}")
        if compiled is not None and not isinstance(compiled, CompiledSolver):
            raise TypeError(f"compiled: expected a CompiledSolver, got {type(compiled).__name__}")
        self.scipy = ScipySolver() if scipy is None else scipy
        self.compiled = CompiledSolver() if compiled is None else compiled
        self._only, self._why = _only, _why

    def options(self) -> dict:
        return dict(scipy=self.scipy, compiled=self.compiled)

    def choose(self, problem: Problem) -> tuple[Solver, str]:
        """``(solver, reason)``: the solver this call would start with, and why (nothing is compiled)."""
        return self._choose(problem)[:2]

    def _choose(self, problem: Problem) -> tuple[Solver, str, str | None]:
        """:meth:`choose` and the loop's key (:func:`powerbalance.compiled.warm.loop_key`; None if not needed)."""
        if self._only is not None:
            return (self.compiled if self._only == "fast" else self.scipy), self._why, None
        if problem.loop_options():
            return self.scipy, f"option {problem.loop_options()[0]!r} is the scipy engine's", None
        why = self.compiled.refusal(problem)
        if why is not None:
            return self.scipy, f"the compiled engine cannot run this loop: {why}", None
        from ..compiled import warm

        fs = self.compiled.kernel_scheme(problem)
        if not warm.driver_ready(fs):
            what = ("the compiled driver is" if not warm.driver_ready(0) else
                    f"the compiled driver's kernels for this estimator's scheme ({warm.scheme_group(fs)}) are")
            return self.scipy, (f"{what} not compiled on this machine yet; compiling it in the "
                                f"background: {warm.start_background_warmup()}"), None
        try:
            key = warm.loop_key(problem.plant, problem.regression, problem.estimator, problem.controller,
                                problem.sources)
        except (AttributeError, TypeError):      # a layer the compiled engine does not know: let it say so
            return self.compiled, "the compiled driver is ready", None
        if key in _REFUSED:
            return self.scipy, f"the compiled engine cannot run this loop: {_REFUSED[key]}", key
        if warm.model_ready(key):
            return self.compiled, "the compiled driver is ready", key
        spent, cost = _SCIPY_SECONDS.get(key, 0.0), _COMPILE_SECONDS[0]
        if spent >= cost:
            return self.compiled, (f"the compiled driver is ready; this loop's scipy runs took {spent:.3g} s in this "
                                   f"process, as long as compiling its model (~{cost:.2g} s, once per model, then "
                                   "cached): compiled now"), key
        _SCIPY_SECONDS.setdefault(key, 0.0)
        return self.scipy, (f"this loop's compiled model is not compiled on this machine yet (~{cost:.2g} s, once "
                            "per model): it runs on scipy until its scipy runs in this process have taken as long "
                            f"({spent:.3g} s so far), then it is compiled (engine='fast' compiles it now)"), key

    def run(self, problem: Problem):
        """Run ``problem`` on the solver of :meth:`choose`; scipy if the compiled engine refuses the loop."""
        from dataclasses import replace

        solver, reason, key = self._choose(problem)
        if solver is self.compiled:
            from ..compiled.status import FastCompileError

            try:
                result = solver._run(replace(problem, settings=dict(problem.settings or {}, engine_requested="auto",
                                                                    engine_reason=reason)), key)
                build = result.settings.get("build_seconds") or 0.0
                if build > _BUILD_COMPILED:
                    _COMPILE_SECONDS[0] = float(build)
                return result
            except FastCompileError as exc:
                if self._only is not None:
                    raise
                solver, reason = self.scipy, f"the compiled engine cannot run this loop: {exc}"
                if key is not None:       # not tried again in this process
                    _REFUSED[key] = str(exc)
        t0 = time.perf_counter()
        result = solver.run(replace(problem, settings=dict(problem.settings or {}, engine="scipy",
                                                           engine_requested="auto", engine_reason=reason)))
        if key in _SCIPY_SECONDS:     # the loop waits for its model's compilation: count the rent
            _SCIPY_SECONDS[key] += time.perf_counter() - t0
        return result


#: solvers made by solver_for, by their options (a solver holds no run state: one object serves every call)
_MADE: dict = {}
_MADE_MAX = 64


def solver_for(engine: str | None, *, method=None, rtol=None, atol=None, max_step=np.inf,
               allow_explicit: bool = False, max_nfev: int = MAX_NFEV, **fast_options) -> Solver:
    """The solver of ``simulate(engine=..., <options>)``: the engine's name and its options as keywords.

    ``engine`` None: :func:`default_engine`. Under ``"auto"`` an option of one
    solver only (``method`` of that solver, :data:`FAST_OPTIONS`, :data:`SCIPY_OPTIONS`)
    selects it; ``rtol``, ``atol`` and ``max_step`` go to whichever runs. The
    same options give the same object (made and checked once: ~0.15 ms a call otherwise).
    """
    engine = default_engine() if engine is None else engine
    options = dict(method=method, rtol=rtol, atol=atol, max_step=max_step, allow_explicit=allow_explicit,
                   max_nfev=max_nfev, **fast_options)
    try:
        key = (engine, *((k, type(v).__name__, v) for k, v in sorted(options.items())))
        made = _MADE.get(key)
    except TypeError:                        # an unhashable option: made (and refused or not) every time
        return _make_solver(engine, **options)
    if made is None:
        made = _make_solver(engine, **options)
        if len(_MADE) >= _MADE_MAX:
            _MADE.clear()
        _MADE[key] = made
    return made


def _make_solver(engine, *, method, rtol, atol, max_step, allow_explicit, max_nfev, **fast_options) -> Solver:
    """:func:`solver_for` without the memo."""
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValueError(f"engine: expected 'auto', 'scipy' or 'fast', got {engine!r}"
                         + (f" (from the environment variable {ENV_ENGINE})" if engine == os.environ.get(ENV_ENGINE)
                            else ""))
    unknown = {k: v for k, v in fast_options.items() if k not in FAST_OPTIONS}
    if unknown:
        raise TypeError(f"simulate: unexpected keyword argument(s): {', '.join(sorted(unknown))}")
    scipy_given = [name for name, given in (("allow_explicit", bool(allow_explicit)), ("max_nfev", max_nfev != MAX_NFEV),
                                            ("method", _is_scipy_method(method))) if given]
    fast_given = sorted(fast_options) + (["method"] if isinstance(method, str) and method in COMPILED_METHODS else [])
    common = dict(rtol=rtol, atol=atol, max_step=max_step)
    if engine == "auto" and scipy_given and fast_options:
        raise ValueError(f"{', '.join(scipy_given)} (scipy's) and {', '.join(sorted(fast_options))} (the compiled "
                         "solver's): options of two solvers in one call; name the engine, or pass a solver")
    if engine == "scipy":
        if fast_options:
            raise ValueError(f"{', '.join(sorted(fast_options))}: options of engine='fast' only (the compiled "
                             "solver); scipy's integrators choose their own steps")
        return ScipySolver(method, allow_explicit=allow_explicit, max_nfev=max_nfev, **common)
    if engine == "fast":
        if allow_explicit or max_nfev != MAX_NFEV:
            raise ValueError("allow_explicit, max_nfev: options of engine='scipy' only (the compiled engine counts "
                             "steps: max_steps)")
        return CompiledSolver(method, **common, **fast_options)
    if fast_given and not scipy_given:
        return AutoSolver(compiled=CompiledSolver(method, **common, **fast_options), _only="fast",
                          _why=f"option {fast_given[0]!r} is the compiled engine's")
    if scipy_given:
        return AutoSolver(scipy=ScipySolver(method, allow_explicit=allow_explicit, max_nfev=max_nfev, **common),
                          _only="scipy", _why=f"option {scipy_given[0]!r} is the scipy engine's")
    return AutoSolver(scipy=ScipySolver(**common), compiled=CompiledSolver(**common))


def _is_scipy_method(method) -> bool:
    """Whether ``method`` names (or is) a scipy integrator rather than a compiled one."""
    if method is None:
        return False
    return not isinstance(method, str) or method in METHOD_NAMES
