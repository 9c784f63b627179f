"""Certainty-equivalent control ``u = beta(x, theta_hat, t)`` (Proposition 3), static or dynamic (remark P1).

:class:`AbstractInput` is what the loop of :mod:`powerbalance.simulate` takes
from its input; the certainty-equivalent controller is one,
:class:`DynamicController` (a controller with its own state, e.g. integral
action) another, :class:`powerbalance.inputs.OpenLoop` (an identification
experiment) a third.

Vocabulary (as in python-control): every callable that takes the time takes it
first, then the state, the input, the parameters. Inputs are called
``controller(t, x, theta)``; a known-parameter law is given as
``law=fn`` with ``fn(t, x, theta)``, or positionally in the paper's form
``beta(x, theta, t)`` (Proposition 3, the examples of §5).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import numpy as np

from ._validation import as_vector, integer_arg, real_array, reject_unknown, time_first

__all__ = ["AbstractInput", "CertaintyEquivalentController", "DynamicController"]


class AbstractInput(ABC):
    """The plant input of a simulated loop: ``u = input(t, x, estimate)``.

    Attributes
    ----------
    m : int
        Number of controls it produces.
    """

    m: int

    @abstractmethod
    def __call__(self, t, x, estimate) -> np.ndarray:
        """The control ``u`` (m,) at time ``t``, state ``x`` and estimator output ``estimate``."""

    @property
    def x_star_is_constant(self) -> bool:
        """True when the desired state is a constant (or absent), False when it is a function of time."""
        return not callable(self._x_star)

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

    The user's known-parameter law (assumption A5) is applied with the estimate
    in place of ``theta``: ``u = beta(x, theta_hat, t)`` in the paper's notation.
    Give the law in exactly one of two forms: ``law=fn`` with ``fn(t, x, theta)``
    (the library's vocabulary: time first, as in python-control), or positionally
    as ``beta(x, theta, t)`` (the paper's form, which the §5 examples use). The
    controller calls the function in the form it was given; as an input of the
    loop it is called ``controller(t, x, theta_hat)`` either way.

    Parameters
    ----------
    beta : callable ``(x, theta, t) -> (m,)``, optional
        Stabilising law of A5 for known parameters, in the paper's argument order.
    law : callable ``(t, x, theta) -> (m,)``, optional (keyword)
        The same law in the time-first order. Exactly one of ``beta`` and ``law``.
    m : int >= 0
        Number of controls (an integer; ``1.0`` is accepted, ``1.7``, ``True`` or ``"1"`` are not).
    x_star : callable ``t -> (n,)`` or array_like (n,), optional
        Desired trajectory (tracking) or set point (regulation; a finite
        vector); used for the tracking error in results, not by the law itself.
    recover : callable, optional
        Map from the estimator's output to the ``theta`` that the law takes
        (e.g. from an overparameterised ``Theta = C(theta)`` back to ``theta``,
        remark P3). Identity by default.

    Attributes
    ----------
    form : {"law", "beta"}
        Which form the law was given in: ``"law"`` is called ``fn(t, x, theta)``,
        ``"beta"`` is called ``beta(x, theta, t)``.
    function : callable
        The user's law (``law`` or ``beta``, whichever was given).
    beta, law : callable or None
        The user's function under the name it was given; the other is None.

    Raises
    ------
    TypeError
        Both ``beta`` and ``law`` given, or neither; a law that is not callable.
    """

    def __init__(self, beta: Callable | None = None, *, law: Callable | None = None, m: int, x_star=None,
                 recover: Callable | None = None, **kwargs):
        reject_unknown("CertaintyEquivalentController", kwargs)
        if (beta is None) == (law is None):
            raise TypeError("beta / law: expected exactly one: law=fn with fn(t, x, theta) -> (m,) (time first) "
                            "or the positional beta(x, theta, t) -> (m,) (the paper's form, Proposition 3); got "
                            + ("both" if beta is not None else "neither"))
        self.form = "beta" if beta is not None else "law"
        fn = beta if beta is not None else law
        if not callable(fn):
            sig = "(x, theta, t)" if self.form == "beta" else "(t, x, theta)"
            raise TypeError(f"{self.form}: expected a callable {sig} -> (m,), got {type(fn).__name__}")
        m = integer_arg("m", m, 0)
        if recover is not None and not callable(recover):
            raise TypeError(f"recover: expected a callable (estimator output) -> theta or None, "
                            f"got {type(recover).__name__}")
        if x_star is not None and not callable(x_star):
            if isinstance(x_star, (str, bytes)):
                raise TypeError(f"x_star: expected a callable t -> (n,), an array_like (n,) or None, got "
                                f"{type(x_star).__name__}")
            x_star = as_vector("x_star", x_star)
        self.function, self.beta, self.law = fn, beta, law
        self.m, self.recover = m, recover
        self._label = f"{self.form} (controller)"
        self._x_star = x_star

    @property
    def x_star_is_constant(self) -> bool:
        """True when the desired state is a constant (or absent), False when it is a function of time."""
        return not callable(self._x_star)

    def parameters(self, estimate) -> np.ndarray:
        """The ``theta`` passed to the law for a given estimator output."""
        return estimate if self.recover is None else np.asarray(self.recover(estimate), dtype=float)

    def __call__(self, t, x, estimate) -> np.ndarray:
        """``u = beta(x, theta_hat, t)`` (Proposition 3), with ``theta_hat`` the recovered estimate.

        Parameters
        ----------
        t : float
            Time (first, as in python-control).
        x : ndarray (n,)
            Plant state.
        estimate : ndarray
            Estimator output (mapped by ``recover`` to the law's ``theta``).

        Raises
        ------
        TypeError
            ``t`` is not a real scalar (e.g. a call in the old order ``(x, theta, t)``).
        """
        if type(t) is not float:
            time_first(t, "controller(t, x, theta)", "(x, theta, t)")
        th = self.parameters(estimate)
        u = self.law(t, x, th) if self.form == "law" else self.beta(x, th, t)
        if type(u) is np.ndarray and u.dtype == np.float64:
            return np.atleast_1d(u)
        return np.atleast_1d(real_array(self._label, u))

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


class DynamicController(AbstractInput):
    """Dynamic certainty-equivalent controller of remark P1: a controller with its own state ``xc``.

    ``xc' = f_c(t, x, xc, theta_hat)``, ``u = h_c(t, x, xc, theta_hat)``: the
    known-parameter dynamic law (e.g. PI, with ``xc`` the integral of the
    error) applied with the estimate in place of ``theta``, as eq. (errsysada)
    does for the static law ("follows verbatim", remark P1). The closed loop of
    :func:`powerbalance.simulate` appends ``xc`` to its state; the result holds
    it as ``result.xc`` (N, n_c). Both engines run it (in the compiled one the
    controller states are integrated with the plant's, in the Rosenbrock block).

    Parameters
    ----------
    f_c : callable ``(t, x, xc, theta) -> (n_c,)``
        Controller dynamics.
    h_c : callable ``(t, x, xc, theta) -> (m,)``
        Controller output (the plant's controls).
    n_c : int >= 1
        Number of controller states.
    xc0 : array_like (n_c,), optional
        Initial controller state (default zeros).
    m : int, optional
        Number of controls; default the plant's (``h_c``'s shape is checked at every call).
    x_star : callable ``t -> (n,)`` or array_like (n,), optional
        Desired trajectory or set point (for results), as for
        :class:`CertaintyEquivalentController`.
    recover : callable, optional
        Map from the estimator's output to the ``theta`` the laws take (identity by default).
    names : sequence of str, optional
        Names of the controller states (default ``xc[0]``, ...).
    """

    dynamic = True

    def __init__(self, f_c: Callable, h_c: Callable, *, n_c: int, xc0=None, m: int | None = None, x_star=None,
                 recover: Callable | None = None, names=None, **kwargs):
        reject_unknown("DynamicController", kwargs)
        for name, func, sig in (("f_c", f_c, "(t, x, xc, theta) -> (n_c,)"), ("h_c", h_c, "(t, x, xc, theta) -> (m,)")):
            if not callable(func):
                raise TypeError(f"{name}: expected a callable {sig}, got {type(func).__name__}")
        self.n_c = integer_arg("n_c", n_c, 1)
        self.m = None if m is None else integer_arg("m", m, 0)
        self.xc0 = np.zeros(self.n_c) if xc0 is None else as_vector("xc0", xc0, self.n_c)
        if not np.all(np.isfinite(self.xc0)):
            raise ValueError(f"xc0: expected finite values, got {self.xc0.tolist()}")
        if names is None:
            names = [f"xc[{i}]" for i in range(self.n_c)]
        elif isinstance(names, str) or len(names) != self.n_c or not all(isinstance(v, str) for v in names):
            raise ValueError(f"names: expected {self.n_c} strings (one per controller state), got {names!r}")
        self.names = list(names)
        # x_star and recover are checked and stored exactly as for the static controller
        self._static = CertaintyEquivalentController(law=_no_control, m=0, x_star=x_star, recover=recover)
        self.f_c, self.h_c, self.recover = f_c, h_c, recover

    @property
    def x_star_is_constant(self) -> bool:
        """True when the desired state is a constant (or absent), False when it is a function of time."""
        return self._static.x_star_is_constant

    def parameters(self, estimate) -> np.ndarray:
        """The ``theta`` passed to ``f_c`` and ``h_c`` for a given estimator output."""
        return self._static.parameters(estimate)

    def x_star(self, t):
        """Desired state at time ``t`` (None when not given)."""
        return self._static.x_star(t)

    def output(self, t, x, xc, estimate) -> np.ndarray:
        """``u = h_c(t, x, xc, theta_hat)``."""
        u = self.h_c(t, x, xc, self.parameters(estimate))
        if type(u) is np.ndarray and u.dtype == np.float64:
            return np.atleast_1d(u)
        return np.atleast_1d(real_array("h_c (controller output)", u))

    def derivative(self, t, x, xc, estimate) -> np.ndarray:
        """``xc' = f_c(t, x, xc, theta_hat)``."""
        d = self.f_c(t, x, xc, self.parameters(estimate))
        if type(d) is np.ndarray and d.dtype == np.float64:
            return np.atleast_1d(d)
        return np.atleast_1d(real_array("f_c (controller dynamics)", d))

    def __call__(self, t, x, estimate, xc=None) -> np.ndarray:
        """``u = h_c(t, x, xc, theta_hat)``; ``xc`` is required (the control depends on the controller state).

        Raises
        ------
        TypeError
            ``t`` is not a real scalar (e.g. a call in the old order ``(x, theta, t)``), or ``xc`` is missing.
        """
        if type(t) is not float:
            time_first(t, "dynamic_controller(t, x, theta, xc=...)", "(x, theta, t, xc=...)")
        if xc is None:
            raise TypeError("DynamicController: the control depends on the controller state xc; call "
                            "controller(t, x, theta_hat, xc=...) or output(t, x, xc, theta_hat), or run it in a "
                            "loop that integrates xc (powerbalance.simulate)")
        return self.output(t, x, as_vector("xc", xc, self.n_c), estimate)


def _no_control(t, x, theta):
    """The empty control of the static part a :class:`DynamicController` keeps for ``x_star`` and ``recover``."""
    return np.zeros(0)
