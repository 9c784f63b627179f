"""What a solver of the adaptive closed loop receives (:class:`Problem`) and the interface it offers (:class:`Solver`).

A solver integrates the loop of Proposition 3 -- plant, regression filters,
estimator, certainty-equivalent controller -- on ``[0, t_final]`` and returns a
:class:`~powerbalance.results.SimulationResult` with its status and message
(:mod:`powerbalance.results`: 0 reached ``t_final``, 1 stopped by ``x_bound``,
negative failed). :func:`powerbalance.simulate` builds the :class:`Problem`,
asks the solver for the result and attaches the stall report, the same for
every solver.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Problem", "Solver"]


@dataclass(frozen=True)
class Problem:
    """One run of the adaptive closed loop: its layers and the run's loop-level options.

    The fields are those of :func:`powerbalance.simulate` (same meaning, not yet
    validated: each solver checks what it uses before integrating).

    Attributes
    ----------
    plant, regression, estimator, controller
        The layers; the estimator starts from its current state and is not modified.
    theta : array_like (q,)
        True plant parameters.
    x0 : array_like (n,)
    t_final : float
    sources, t_eval, n_points, theta_true_estimate, settings
        As in :func:`powerbalance.simulate`.
    measurement_noise, noisy_control, x_bound
        Options of the loop that not every solver offers (:meth:`Solver.refusal`).
    """

    plant: Any
    regression: Any
    estimator: Any
    controller: Any
    theta: Any
    x0: Any
    t_final: Any
    sources: Any = None
    t_eval: Any = None
    n_points: Any = 2001
    theta_true_estimate: Any = None
    settings: dict = field(default_factory=dict)
    measurement_noise: Any = None
    noisy_control: bool = False
    x_bound: Any = None

    def loop_options(self) -> list[str]:
        """Names of the loop-level options this run sets (measurement noise, noisy control, ``x_bound``)."""
        return [name for name, given in (("measurement_noise", self.measurement_noise is not None),
                                         ("noisy_control", bool(self.noisy_control)),
                                         ("x_bound", self.x_bound is not None)) if given]


class Solver(abc.ABC):
    """An integrator of the adaptive closed loop (:class:`Problem`) behind one interface.

    Subclasses: :class:`~powerbalance.solvers.ScipySolver` (``solve_ivp`` on
    the loop's field, any layer and option), :class:`~powerbalance.solvers.CompiledSolver`
    (the compiled partitioned scheme, :mod:`powerbalance.compiled`) and
    :class:`~powerbalance.solvers.AutoSolver` (the default: the one that is
    fastest end to end for the call). Options are checked when the solver is
    made, so a bad option fails before anything runs; a solver holds no state
    of a run and can be reused and shared (its options are fixed when it is made).
    """

    #: the engine's name in ``result.settings["engine"]``
    name: str = ""

    @abc.abstractmethod
    def options(self) -> dict:
        """The solver's options as given (None: the solver's default for the loop), for ``repr`` and settings."""

    def refusal(self, problem: Problem) -> str | None:
        """Why this solver cannot run ``problem`` (None if it can), decided without running anything."""
        return None

    @abc.abstractmethod
    def run(self, problem: Problem):
        """Integrate ``problem``; returns a :class:`~powerbalance.results.SimulationResult` (no stall report)."""

    def __repr__(self) -> str:
        text = self.__dict__.get("_repr")
        if text is None:                # options are fixed when the solver is made
            opts = ", ".join(f"{k}={v!r}" for k, v in self.options().items())
            text = self.__dict__["_repr"] = f"{type(self).__name__}({opts})"
        return text

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other.options() == self.options()

    def __hash__(self) -> int:
        return hash((type(self).__name__, repr(self)))
