"""Solvers of the adaptive closed loop behind one interface: ``simulate(..., solver=...)``.

* :class:`ScipySolver` -- ``solve_ivp`` on the loop's field (LSODA by default): any estimator, input and
  loop option (measurement noise, ``x_bound``);
* :class:`CompiledSolver` -- the compiled partitioned scheme (:mod:`powerbalance.compiled`): closed loops
  with numba-compilable functions, ~100x faster once compiled;
* :class:`AutoSolver` -- the default: the compiled solver where nothing needs compiling (or the loop is run
  again), scipy otherwise, and why in ``settings["engine_reason"]``.

Each checks its options when made; :func:`solver_for` maps ``simulate``'s ``engine=`` name and keyword
options to the same objects.
"""

from .auto import ENGINES, AutoSolver, default_engine, solver_for
from .base import Problem, Solver
from .compiled import CompiledSolver
from .scipy_ivp import ScipySolver

__all__ = ["ENGINES", "AutoSolver", "CompiledSolver", "Problem", "ScipySolver", "Solver", "default_engine",
           "solver_for"]
