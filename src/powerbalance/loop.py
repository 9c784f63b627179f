"""The adaptive closed loop as one vector field: plant, regression filters, estimator, controller (Proposition 3).

:class:`ClosedLoop` stacks ``s = (x, z, e, xc)`` (plant state, filter states,
estimator state, and the state of a dynamic controller of remark P1, if any) and
evaluates ``s' = F(t, s)`` along the data flow
``x -> (Y, Omega) -> estimator -> estimate -> controller -> plant input``.
It checks, at every evaluation, the shapes returned by the user's functions
(a wrong one raises ``ValueError`` naming the function, both shapes and ``t``)
and the finiteness of the signals (the first non-finite one, in data-flow
order, raises ``_NonFiniteSignal`` naming it and ``t``; :func:`~powerbalance.simulate.simulate`
turns that into a failed result). Used by both engines.
"""

from __future__ import annotations

import numpy as np

from ._validation import all_finite, as_sources, as_vector, call_checked, real_array, reject_unknown
from .control import AbstractInput, CertaintyEquivalentController, DynamicController
from .estimators.base import AbstractEstimator
from .inputs import OpenLoop
from .model import Plant
from .regression import FilteredRegression

__all__ = ["ClosedLoop", "SIGNAL_LABELS", "UserFunctionError"]


#: Labels of the loop's signals, in data-flow order (the first non-finite one is reported).
SIGNAL_LABELS = {
    "x": "x (plant state)",
    "z": "z (regression filter state)",
    "e": "estimator state",
    "estimate": "theta_hat (estimator output)",
    "noise": "measurement_noise",
    "xc": "xc (controller state)",
    "u": "u (controller output)",
    "E": "sources (E)",
    "y_p": "y_p (plant output h + j u_p)",
    "dx": "dx/dt (plant dynamics f(x, theta) + g(x, theta) u_p)",
    "Y": "Y (regression output)",
    "Omega": "Omega (regressor)",
    "dz": "regression filter inputs (dz/dt)",
    "de": "estimator rhs (d/dt of the estimator state)",
    "dxc": "controller dynamics f_c (d/dt of the controller state)",
}


class _NonFiniteSignal(FloatingPointError):
    """A signal of the loop became non-finite inside the right-hand side (caught by :func:`simulate`)."""

    def __init__(self, signal: str, t: float):
        self.signal, self.t = signal, float(t)
        super().__init__(f"{signal} became non-finite (NaN or inf) at t = {self.t:.9g}")


class _LoopShapeError(ValueError):
    """A user function returned the wrong shape during the run (re-raised by :func:`simulate` without the
    integrator's frames)."""


class UserFunctionError(ValueError):
    """A user function (plant, controller, sources, noise) raised during the run; the message names it and ``t``."""


class _UserArithmeticError(UserFunctionError, ArithmeticError):
    """:class:`UserFunctionError` from an arithmetic error (a study may count those as failed runs)."""


def _real(name: str, out, t):
    """A user function's value as a float array: the fast path for float64 arrays, else the validation layer."""
    if type(out) is np.ndarray and out.dtype == np.float64:
        return out
    try:
        return real_array(name, out)
    except TypeError as exc:
        raise TypeError(f"{exc} at t = {float(t):.6g}") from None


def _called(name: str, func, args, t):
    """``func(*args)``; an exception from the user's code is re-raised naming ``name`` and ``t``."""
    try:
        return func(*args)
    except (_NonFiniteSignal, _LoopShapeError, UserFunctionError):
        raise
    except (TypeError, ValueError) as exc:
        if str(exc).startswith(f"{name}:"):       # already a message of the validation layer naming it
            raise type(exc)(f"{exc} at t = {float(t):.6g}") from None
        raise UserFunctionError(f"{name} raised {type(exc).__name__}: {exc} at t = {float(t):.6g}") from exc
    except Exception as exc:  # the user's code failed: say which function, where and when
        cls = _UserArithmeticError if isinstance(exc, ArithmeticError) else UserFunctionError
        raise cls(f"{name} raised {type(exc).__name__}: {exc} at t = {float(t):.6g}") from exc


class ClosedLoop:
    """Plant, regression, estimator and controller wired together (Proposition 3).

    The flat state is ``[x (n), filter states, estimator state, controller state (n_c)]``; ``n_c = 0``
    except for a :class:`~powerbalance.control.DynamicController` (remark P1), whose state follows
    ``xc' = f_c(t, x, xc, theta_hat)`` and starts at its ``xc0``.

    Every evaluation checks the shapes of what the user's functions return
    (``f``, ``g``, ``h``, ``j``, the controller, ``sources``,
    ``measurement_noise``; a wrong shape raises ``ValueError`` naming the
    function, the expected and the returned shape and ``t``), and :meth:`rhs`
    checks that the field is finite: a non-finite field raises a
    ``FloatingPointError`` naming the first non-finite signal in data-flow order
    (``x``, filter state, estimator state, ``theta_hat``, noise, ``u``, sources,
    ``y_p``, plant field, ``Y``, ``Omega``, filter and estimator fields) and ``t``.

    Parameters
    ----------
    plant : Plant
    regression : FilteredRegression  (PBEP or StandardLRE)
    estimator : AbstractEstimator    started from its current state
    controller : CertaintyEquivalentController, DynamicController or OpenLoop (any AbstractInput)
        The certainty-equivalent law (static, or dynamic as in remark P1), or a prescribed open-loop
        input (identification experiment).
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
        self._dynamic = isinstance(controller, DynamicController)
        if controller.m != plant.m and not (self._dynamic and controller.m is None):
            raise ValueError(f"controller: expected m = {plant.m} controls, got m = {controller.m}")
        self.plant, self.regression, self.estimator, self.controller = plant, regression, estimator, controller
        self.theta = as_vector("theta", theta, plant.q)
        self._sources = as_sources(sources, plant.n_sources)
        self.n, self.nz = plant.n, regression.n_states
        self.ne = estimator.n_states
        self.nc = controller.n_c if self._dynamic else 0
        if measurement_noise is not None:
            call_checked("measurement_noise", measurement_noise, (0.0,), (plant.n,))
        self._noise = measurement_noise
        self._noisy_control = bool(noisy_control)
        # f, g, h, j are called (and their shapes checked) here unless the plant overrides Plant's maps
        self._plain_dynamics = type(plant).dynamics is Plant.dynamics
        self._plain_output = type(plant).output is Plant.output
        self._u_name = (f"{controller.form} (controller)" if isinstance(controller, CertaintyEquivalentController) else
                        "h_c (controller output)" if self._dynamic else "controller")
        xs = controller.x_star(0.0)
        if xs is not None:
            xs = np.asarray(xs, dtype=float)
            if xs.shape != (self.n,):
                raise ValueError(f"x_star: expected shape ({self.n},) (the plant state), got shape {xs.shape}")
        if isinstance(controller, (CertaintyEquivalentController, DynamicController)):
            est0 = estimator.output(estimator.state)
            th_used = np.asarray(_called("recover" if controller.recover is not None else "estimator output",
                                         controller.parameters, (est0,), 0.0))
            if th_used.shape != (plant.q,):
                who = "recover" if controller.recover is not None else "estimator"
                raise ValueError(f"{who}: the controller needs theta of shape ({plant.q},) (the plant's q), got "
                                 f"shape {th_used.shape} from the estimator's initial output")

    def measured(self, t, x) -> np.ndarray:
        """The state as measured at ``t``: ``x + v(t)`` (``x`` without measurement noise)."""
        if self._noise is None:
            return x
        v = _real("measurement_noise", _called("measurement_noise", self._noise, (t,), t), t)
        if v.shape != (self.n,):
            raise _LoopShapeError(f"measurement_noise: expected it to return shape ({self.n},), got shape "
                                  f"{v.shape} at t = {float(t):.6g}")
        return x + v

    def sources(self, t) -> np.ndarray:
        E = np.atleast_1d(_real("sources", _called("sources", self._sources, (t,), t), t))
        if E.shape != (self.plant.n_sources,):
            raise _LoopShapeError(f"sources: expected shape ({self.plant.n_sources},) (the plant's n_p - m "
                                  f"external sources), got shape {E.shape} at t = {float(t):.6g}")
        return E

    def _split(self, s):
        n, nz = self.n, self.nz
        return s[:n], s[n:n + nz], s[n + nz:n + nz + self.ne]

    def controller_state(self, s) -> np.ndarray:
        """The dynamic controller's state ``xc`` in a flat state (empty for a static controller)."""
        return s[self.n + self.nz + self.ne:]

    def _controls(self, t, x, estimate, xc=None):
        if self._dynamic:
            u = _called(self._u_name, self.controller.output, (t, x, xc, estimate), t)
        else:
            u = _called(self._u_name, self.controller, (t, x, estimate), t)
        if u.shape != (self.plant.m,):
            raise _LoopShapeError(f"{self._u_name}: expected it to return shape ({self.plant.m},), got shape "
                                  f"{u.shape} at t = {float(t):.6g}")
        return u, np.concatenate([u, self.sources(t)])

    def ports(self, t, x, e, xc=None):
        """Controls ``u`` and ports ``u_p = col(u, E)`` at state ``x``, estimator state ``e`` (and controller
        state ``xc``, for a dynamic controller) and time ``t``."""
        return self._controls(t, x, self.estimator.output(e), xc)

    def _controller_field(self, t, x, xc, estimate) -> np.ndarray:
        """``xc' = f_c(t, x, xc, theta_hat)`` with its shape checked."""
        dxc = _real("f_c (controller dynamics)", _called("f_c (controller dynamics)", self.controller.derivative,
                                                          (t, x, xc, estimate), t), t)
        if dxc.shape != (self.nc,):
            raise _LoopShapeError(f"f_c (controller dynamics): expected it to return shape ({self.nc},), got shape "
                                  f"{dxc.shape} at t = {float(t):.6g}")
        return dxc

    def dynamics(self, t, x, u_p) -> np.ndarray:
        """Plant field ``f(x, theta) + g(x, theta) u_p``, with the shapes of ``f`` and ``g`` checked."""
        plant, n = self.plant, self.n
        if not self._plain_dynamics:
            dx = _real("plant.dynamics", _called("plant.dynamics", plant.dynamics, (t, x, u_p, self.theta), t), t)
            if dx.shape != (n,):
                raise _LoopShapeError(f"plant.dynamics: expected shape ({n},), got shape {dx.shape} "
                                      f"at t = {float(t):.6g}")
            return dx
        fx = _real("plant f", _called("plant f", plant.f, (x, self.theta), t), t)
        if fx.shape != (n,):
            if not (n == 1 and fx.shape == ()):
                raise _LoopShapeError(f"plant f: expected f(x, theta) to return shape ({n},), got shape "
                                      f"{fx.shape} at t = {float(t):.6g}")
        gx = _real("plant g", _called("plant g", plant.g, (x, self.theta), t), t)
        if gx.shape != (n, plant.n_p):
            raise _LoopShapeError(f"plant g: expected g(x, theta) to return shape ({n}, {plant.n_p}), got shape "
                                  f"{gx.shape} at t = {float(t):.6g}")
        return fx + gx @ u_p

    def output(self, t, x, u_p) -> np.ndarray:
        """Port outputs ``y_p = h(x, theta) + j(x, theta) u_p``, with the shapes of ``h`` and ``j`` checked."""
        plant, n_p = self.plant, self.plant.n_p
        if not self._plain_output:
            y = _real("plant.output", _called("plant.output", plant.output, (t, x, u_p, self.theta), t), t)
            if y.shape != (n_p,):
                raise _LoopShapeError(f"plant.output: expected shape ({n_p},), got shape {y.shape} "
                                      f"at t = {float(t):.6g}")
            return y
        if plant.h is None:
            y = np.zeros(n_p)
        else:
            y = _real("plant h", _called("plant h", plant.h, (x, self.theta), t), t)
            if y.size != n_p:
                raise _LoopShapeError(f"plant h: expected h(x, theta) to return shape ({n_p},), got shape "
                                      f"{y.shape} at t = {float(t):.6g}")
            y = y.reshape(n_p)
        if plant.j is not None:
            jx = _real("plant j", _called("plant j", plant.j, (x, self.theta), t), t)
            if jx.shape != (n_p, n_p):
                raise _LoopShapeError(f"plant j: expected j(x, theta) to return shape ({n_p}, {n_p}), got shape "
                                      f"{jx.shape} at t = {float(t):.6g}")
            y = y + jx @ u_p
        return y

    def initial_state(self, x0) -> np.ndarray:
        """Flat state at t = 0, with the filters started so that the regression is exact.

        Raises ``ValueError`` naming the signal when one is non-finite at t = 0.
        """
        x0 = as_vector("x0", x0, self.n)
        e0 = self.estimator.state
        xc0 = self.controller.xc0 if self._dynamic else np.zeros(0)
        xm = self.measured(0.0, x0)
        estimate = self.estimator.output(e0)
        u, u_p = self._controls(0.0, xm if self._noisy_control else x0, estimate, xc0)
        y_p = self.output(0.0, xm, u_p)
        z0 = np.asarray(self.regression.initial_state(xm, u_p, y_p), dtype=float)
        for key, val in (("e", e0), ("estimate", estimate), ("noise", xm), ("u", u), ("E", u_p), ("y_p", y_p),
                         ("z", z0)):
            if not all_finite(np.asarray(val, dtype=float)):
                if key == "z":
                    raise ValueError(f"x0: the regression's maps overflow at x0 = {x0.tolist()} (the filter start "
                                     f"{SIGNAL_LABELS['z']} is {np.asarray(val).tolist()}); expected a start where "
                                     "phi(x0) is finite (rescale the model's units?)")
                raise ValueError(f"{SIGNAL_LABELS[key]}: expected finite values at t = 0, got {np.asarray(val)!r}")
        return np.concatenate([x0, z0, e0, xc0])

    def start(self, x0, *, check_field: bool = True) -> np.ndarray:
        """:meth:`initial_state` and one evaluation of :meth:`rhs` at t = 0; a bad shape or a non-finite
        signal there is a ``ValueError`` naming it (both engines call this before integrating).

        ``check_field=False`` leaves out the evaluation of :meth:`rhs` (the compiled engine checks the field
        in its run, and calls this again with the check where that finds it non-finite)."""
        try:
            s0 = self.initial_state(x0)
            if check_field:
                self.rhs(0.0, s0)
        except _LoopShapeError as exc:
            raise ValueError(str(exc)) from None
        except _NonFiniteSignal as exc:
            raise ValueError(f"{exc.signal}: expected finite values at t = 0, got NaN or inf") from None
        return s0

    def rhs(self, t, s) -> np.ndarray:
        """Closed-loop vector field (raises ``FloatingPointError`` naming the signal when it is non-finite)."""
        x, z, e = self._split(s)
        xc = self.controller_state(s) if self._dynamic else None
        xm = self.measured(t, x)
        estimate = self.estimator.output(e)
        xu = xm if self._noisy_control else x
        u, u_p = self._controls(t, xu, estimate, xc)
        if not np.isfinite(u_p).all():   # before it spreads (and numpy warns about it)
            self._raise_nonfinite(t, x, (("x", x), ("e", e), ("xc", np.zeros(0) if xc is None else xc),
                                      ("estimate", estimate), ("noise", xm), ("u", u), ("E", u_p)))
        y_p = self.output(t, xm, u_p)
        dx = self.dynamics(t, x, u_p)
        dz, Y, Om = self.regression.evaluate(z, xm, u_p, y_p)
        de = self.estimator.rhs(e, Y, Om)
        if self._dynamic:
            dxc = self._controller_field(t, xu, xc, estimate)
            ds = np.concatenate([dx, dz, de, dxc])
        else:
            dxc = np.zeros(0)
            ds = np.concatenate([dx, dz, de])
        if not np.isfinite(ds).all():
            self._raise_nonfinite(t, x, (("x", x), ("z", z), ("e", e), ("xc", np.zeros(0) if xc is None else xc),
                                      ("estimate", estimate), ("noise", xm), ("y_p", y_p), ("dx", dx), ("Y", Y),
                                      ("Omega", Om), ("dz", dz), ("de", de), ("dxc", dxc)))
        return ds

    def _raise_nonfinite(self, t, x, pairs):
        """Raise :class:`_NonFiniteSignal` for the first non-finite signal of ``pairs`` (data-flow order)."""
        for key, val in pairs:
            if not np.all(np.isfinite(val)):
                raise _NonFiniteSignal(self._plant_label(x) if key == "dx" else SIGNAL_LABELS[key], t)
        raise _NonFiniteSignal("the closed-loop field", t)

    def _plant_label(self, x) -> str:
        """Label of a non-finite plant field: which of ``f``, ``g`` is non-finite, when they can be told apart."""
        if self._plain_dynamics:
            if not np.all(np.isfinite(np.asarray(self.plant.f(x, self.theta), dtype=float))):
                return "plant f(x, theta) (dx/dt)"
            if not np.all(np.isfinite(np.asarray(self.plant.g(x, self.theta), dtype=float))):
                return "plant g(x, theta) (dx/dt)"
        return SIGNAL_LABELS["dx"]

    def first_nonfinite(self, t, x, estimate, xc=None) -> str | None:
        """The first non-finite signal among those computable from ``x``, the estimator output and, for a
        dynamic controller, its state ``xc`` alone (``u``, sources, ``y_p``, plant field, controller field)
        at ``t``; None when all are finite. Used by ``engine="fast"``."""
        xm = self.measured(t, x)
        xu = xm if self._noisy_control else x
        u, u_p = self._controls(t, xu, estimate, xc)
        pairs = [("x", x), ("estimate", estimate), ("u", u), ("E", u_p), ("y_p", self.output(t, xm, u_p)),
                 ("dx", self.dynamics(t, x, u_p))]
        if self._dynamic:
            pairs[2:2] = [("xc", xc)]          # after the estimate, in data-flow order (SIGNAL_LABELS)
            pairs.append(("dxc", self._controller_field(t, xu, xc, estimate)))
        for key, val in pairs:
            if not np.all(np.isfinite(val)):
                return self._plant_label(x) if key == "dx" else SIGNAL_LABELS[key]
        return None

    def names(self) -> dict:
        """Names of the run's signals from the plant (``state_names``, ``param_names``, ``port_names``) and a
        dynamic controller (``names``), for ``settings["names"]``; empty when the plant has none."""
        plant, out = self.plant, {}
        for key, attr in (("x", "state_names"), ("theta", "param_names"), ("u_p", "port_names")):
            val = getattr(plant, attr, None)
            if val is not None:
                out[key] = list(val)
        if "u_p" in out:
            out["u"] = out["u_p"][:plant.m]
        if self.nc:
            out["xc"] = list(self.controller.names)
        return out

    def signals(self, t, s):
        """``u, theta_used, Y, Omega, Delta`` at one instant."""
        x, z, e = self._split(s)
        xm = self.measured(t, x)
        u, u_p = self.ports(t, xm if self._noisy_control else x, e, self.controller_state(s) if self._dynamic else None)
        y_p = self.output(t, xm, u_p)
        Y, Om = self.regression.signals(z, xm, u_p, y_p)
        return u, self.controller.parameters(self.estimator.output(e)), Y, Om, self.estimator.delta_of(e)


# -- argument checks shared with engine="fast" ---------------------------------------------------------------
