"""Certainty-equivalent control ``u = beta(x, theta_hat, t)`` (Proposition 3).

:class:`AbstractInput` is what the loop of :mod:`powerbalance.simulate` takes
from its input; the certainty-equivalent controller is one,
:class:`powerbalance.inputs.OpenLoop` (an identification experiment) another.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import numpy as np

from ._validation import as_vector, integer_arg, real_array, reject_unknown

__all__ = ["AbstractInput", "CertaintyEquivalentController"]


class AbstractInput(ABC):
    """The plant input of a simulated loop: ``u = input(x, estimate, t)``.

    Attributes
    ----------
    m : int
        Number of controls it produces.
    """

    m: int

    @abstractmethod
    def __call__(self, x, estimate, t) -> np.ndarray:
        """The control ``u`` (m,) at state ``x``, estimator output ``estimate`` and time ``t``."""

    def parameters(self, estimate) -> np.ndarray:
        """The parameter the input uses for a given estimator output (recorded as ``theta_used``)."""
        return np.asarray(estimate, dtype=float)

    def x_star(self, t):
        """Desired state at time ``t``; None when there is none."""
        return None

    def check_horizon(self, t_final: float) -> None:
        """Raise ``ValueError`` when the input is not defined on ``[0, t_final]`` (default: it is)."""


class CertaintyEquivalentController(AbstractInput):
    """Certainty-equivalent controller of Proposition 3.

    The user's known-parameter law ``beta(x, theta, t)`` (assumption A5) is
    applied with the estimate in place of ``theta``: ``u = beta(x, theta_hat, t)``.

    Parameters
    ----------
    beta : callable ``(x, theta, t) -> (m,)``
        Stabilising law of A5 for known parameters.
    m : int >= 0
        Number of controls (an integer; ``1.0`` is accepted, ``1.7``, ``True`` or ``"1"`` are not).
    x_star : callable ``t -> (n,)`` or array_like (n,), optional
        Desired trajectory (tracking) or set point (regulation; a finite
        vector); used for the tracking error in results, not by ``beta`` itself.
    recover : callable, optional
        Map from the estimator's output to the ``theta`` that ``beta`` takes
        (e.g. from an overparameterised ``Theta = C(theta)`` back to ``theta``,
        remark P3). Identity by default.
    """

    def __init__(self, beta: Callable, *, m: int, x_star=None, recover: Callable | None = None, **kwargs):
        reject_unknown("CertaintyEquivalentController", kwargs)
        if not callable(beta):
            raise TypeError(f"beta: expected a callable (x, theta, t) -> (m,), got {type(beta).__name__}")
        m = integer_arg("m", m, 0)
        if recover is not None and not callable(recover):
            raise TypeError(f"recover: expected a callable (estimator output) -> theta or None, "
                            f"got {type(recover).__name__}")
        if x_star is not None and not callable(x_star):
            if isinstance(x_star, (str, bytes)):
                raise TypeError(f"x_star: expected a callable t -> (n,), an array_like (n,) or None, got "
                                f"{type(x_star).__name__}")
            x_star = as_vector("x_star", x_star)
        self.beta, self.m, self.recover = beta, m, recover
        self._x_star = x_star

    def parameters(self, estimate) -> np.ndarray:
        """The ``theta`` passed to ``beta`` for a given estimator output."""
        return estimate if self.recover is None else np.asarray(self.recover(estimate), dtype=float)

    def __call__(self, x, estimate, t) -> np.ndarray:
        """``u = beta(x, theta_hat, t)``."""
        u = self.beta(x, self.parameters(estimate), t)
        if type(u) is np.ndarray and u.dtype == np.float64:
            return np.atleast_1d(u)
        return np.atleast_1d(real_array("beta (controller)", u))

    def x_star(self, t):
        """Desired state at time ``t`` (None when not given)."""
        if self._x_star is None:
            return None
        if callable(self._x_star):
            xs = real_array("x_star", self._x_star(t))
            if not np.all(np.isfinite(xs)):
                raise ValueError(f"x_star: expected a finite desired state, got {xs.tolist()} at t = {float(t):.6g}")
            return xs
        return np.asarray(self._x_star, dtype=float)
