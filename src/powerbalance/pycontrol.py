"""python-control interoperability: plants from ``control.NonlinearIOSystem``, loops and responses back to it.

* :func:`plant_from_iosys` -- an input-affine ``NonlinearIOSystem`` (its
  ``updfcn(t, x, u, params)`` is ``f(x, theta) + g(x, theta) u``, eq. (sys)) as a
  :class:`~powerbalance.model.Plant` whose unknown parameters ``theta`` are named
  entries of the system's ``params``;
* :func:`closed_loop` -- the adaptive loop of Proposition 3 (plant, regression
  filters, estimator, controller: :class:`~powerbalance.loop.ClosedLoop`) as a
  ``NonlinearIOSystem`` with named states and outputs ``(x, theta_hat, u)``,
  for ``control.input_output_response`` and python-control's plotting;
* :func:`to_time_response` -- a :class:`~powerbalance.results.SimulationResult`
  as a ``control.TimeResponseData`` with the same signals and names.

python-control is imported on first use (it is optional for the rest of the package).
"""

from __future__ import annotations

import numpy as np

from ._validation import as_vector, integer_arg, reject_unknown
from .loop import ClosedLoop
from .model import Plant, _check_order

__all__ = ["IOSystemPlant", "closed_loop", "plant_from_iosys", "to_time_response"]

#: Relative tolerance of the input-affinity check ``updfcn(x, u) = f(x) + g(x) u``.
AFFINE_RTOL = 1e-7


def _control():
    try:
        import control
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("powerbalance.pycontrol needs python-control (pip install control)") from exc
    return control


class IOSystemPlant(Plant):
    """A :class:`~powerbalance.model.Plant` evaluated through a python-control system's ``updfcn``.

    ``f(x, theta) = updfcn(0, x, 0, params)`` and the ``j``-th column of ``g`` is
    ``updfcn(0, x, e_j, params) - f``, ``params`` being the system's ``params``
    with the entries named in ``param_names`` replaced by ``theta``;
    :meth:`dynamics` calls ``updfcn(0, x, u_p, params)`` once. Built by :func:`plant_from_iosys`.

    Attributes
    ----------
    sys : control.NonlinearIOSystem
    theta : ndarray (q,)
        The values of the unknown parameters in ``sys.params`` (the true plant, for a simulation).
    """

    def __init__(self, sys, names, theta, m, port_outputs):
        self.sys = sys
        self._names = tuple(names)
        self._base = dict(sys.params or {})
        self._nin = sys.ninputs
        self.theta = theta
        h = j = None
        if port_outputs:
            h, j = self._out_f, self._out_j
        super().__init__(self._f, self._g, n=sys.nstates, m=m, q=len(names), n_p=sys.ninputs, h=h, j=j,
                         theta=theta, state_names=list(sys.state_labels), param_names=list(names),
                         port_names=list(sys.input_labels))

    def params(self, theta) -> dict:
        """The system's ``params`` with the unknown ones set to ``theta``."""
        p = dict(self._base)
        for k, v in zip(self._names, np.asarray(theta, dtype=float).reshape(-1)):
            p[k] = float(v)
        return p

    def _update(self, x, u, theta):
        return np.asarray(self.sys.updfcn(0.0, np.asarray(x, dtype=float), u, self.params(theta)),
                          dtype=float).reshape(-1)

    def _output(self, x, u, theta):
        return np.asarray(self.sys.outfcn(0.0, np.asarray(x, dtype=float), u, self.params(theta)),
                          dtype=float).reshape(-1)

    def _f(self, x, theta):
        return self._update(x, np.zeros(self._nin), theta)

    def _g(self, x, theta):
        f0 = self._f(x, theta)
        return np.column_stack([self._update(x, e, theta) - f0 for e in np.eye(self._nin)])

    def _out_f(self, x, theta):
        return self._output(x, np.zeros(self._nin), theta)

    def _out_j(self, x, theta):
        h0 = self._out_f(x, theta)
        return np.column_stack([self._output(x, e, theta) - h0 for e in np.eye(self._nin)])

    def dynamics(self, t, x, u_p, theta=None) -> np.ndarray:
        """``updfcn(0, x, u_p, params(theta))`` (equal to ``f + g u_p``: the system is input affine).

        ``t`` first, as in ``updfcn(t, x, u, params)``; unused (the system is checked to be time
        invariant, so it is evaluated at ``t = 0``). A call in the old order ``(x, u_p, theta)`` is a
        ``TypeError``.
        """
        if type(t) is not float or theta is None:
            _check_order(t, theta, "plant.dynamics(t, x, u_p, theta)")
        return self._update(x, np.asarray(u_p, dtype=float), theta)

    def output(self, t, x, u_p, theta=None) -> np.ndarray:
        """``outfcn(0, x, u_p, params(theta))`` when the outputs are the ports' (else ``h + j u_p``);
        arguments as for :meth:`dynamics`."""
        if type(t) is not float or theta is None:
            _check_order(t, theta, "plant.output(t, x, u_p, theta)")
        if self.h is not None and self.sys.outfcn is not None:
            return self._output(x, np.asarray(u_p, dtype=float), theta)
        return super().output(t, x, u_p, theta)


def plant_from_iosys(sys, unknown, *, m: int | None = None, port_outputs: bool = False, x_probe=None,
                     **kwargs) -> IOSystemPlant:
    """A ``control.NonlinearIOSystem`` as an input-affine plant of eq. (sys) with named unknown parameters.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        Time-invariant and input affine: ``updfcn(t, x, u, params) = f(x, theta) + g(x, theta) u``
        (checked numerically at the probe points, for a scaled and a random input, and at two times).
        Its inputs are the ports ``u_p = col(u, E)``.
    unknown : sequence of str
        Names of the unknown parameters ``theta`` among ``sys.params`` (in this order); their
        values in ``sys.params`` are the true ones (``plant.theta``).
    m : int, optional
        Number of controls (the first ``m`` inputs; the rest are sources ``E``); default all inputs.
    port_outputs : bool
        The system's outputs are the port outputs ``y_p`` conjugate to the inputs (``outfcn``
        must then be affine in ``u`` too, and ``noutputs = ninputs``); default False: ``y_p = 0``.
    x_probe : array_like (k, n), optional
        States where the affinity is checked (default: zero and four random states of unit size).

    Returns
    -------
    IOSystemPlant
        ``plant.theta`` holds the parameter values found in ``sys.params``.

    Raises
    ------
    TypeError
        ``sys`` is not a ``NonlinearIOSystem``, ``unknown`` not a sequence of names.
    ValueError
        A name is not among ``sys.params`` or its value is not a finite number; the update (or
        output) function is not input affine, depends on time, or does not return ``nstates``
        values at a probe point (the message says where).
    """
    reject_unknown("plant_from_iosys", kwargs)
    ct = _control()
    if not isinstance(sys, ct.NonlinearIOSystem) or sys.updfcn is None:
        raise TypeError(f"sys: expected a control.NonlinearIOSystem with an update function, got "
                        f"{type(sys).__name__}")
    if isinstance(unknown, str):
        unknown = [unknown]
    unknown = list(unknown)
    if not unknown or not all(isinstance(k, str) for k in unknown):
        raise TypeError(f"unknown: expected a non-empty sequence of parameter names (str), got {unknown!r}")
    params = dict(sys.params or {})
    theta = []
    for k in unknown:
        if k not in params:
            raise ValueError(f"unknown: {k!r} is not a parameter of sys (its params are {sorted(params)})")
        try:
            theta.append(float(params[k]))
        except (TypeError, ValueError):
            raise ValueError(f"unknown: parameter {k!r} of sys has the non-numeric value {params[k]!r}") from None
    if len(set(unknown)) != len(unknown):
        raise ValueError(f"unknown: expected distinct names, got {unknown!r}")
    theta = as_vector("theta (from sys.params)", theta)
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"unknown: expected finite values in sys.params, got {dict(zip(unknown, theta.tolist()))}")
    n, n_in = sys.nstates, sys.ninputs
    m = n_in if m is None else integer_arg("m", m, 1)
    if m > n_in:
        raise ValueError(f"m: expected at most the {n_in} inputs of sys, got {m}")
    if port_outputs and (sys.outfcn is None or sys.noutputs != n_in):
        raise ValueError(f"port_outputs: expected sys to have an output function with noutputs = ninputs = {n_in} "
                         f"(the port outputs), got noutputs = {sys.noutputs}"
                         + ("" if sys.outfcn is not None else " and no outfcn"))
    rng = np.random.default_rng(0)
    if x_probe is None:
        X = np.vstack([np.zeros(n), rng.standard_normal((4, n))])
    else:
        X = np.asarray(x_probe, dtype=float).reshape(-1, n) if np.size(x_probe) % max(n, 1) == 0 else None
        if X is None or not np.all(np.isfinite(X)):
            raise ValueError(f"x_probe: expected finite states of shape (k, {n}), got shape {np.shape(x_probe)}")
    p = dict(params, **dict(zip(unknown, theta.tolist())))
    funcs = [("updfcn", sys.updfcn, n)] + ([("outfcn", sys.outfcn, n_in)] if port_outputs else [])
    for name, fn, size in funcs:
        for x in X:
            _check_affine(name, fn, x, p, n_in, size, rng)
    return IOSystemPlant(sys, unknown, theta, m, port_outputs)


def _check_affine(name, fn, x, params, n_in, size, rng):
    """Raise ValueError unless ``fn(t, x, u) = fn(t, x, 0) + sum_j u_j (fn(t, x, e_j) - fn(t, x, 0))`` at ``x``."""
    def call(t, u):
        try:
            out = np.asarray(fn(t, x, u, params), dtype=float).reshape(-1)
        except Exception as exc:
            raise ValueError(f"sys: its {name} raised {type(exc).__name__}: {exc} at the probe x = {x.tolist()}, "
                             f"u = {np.asarray(u).tolist()} (give x_probe where it is defined)") from exc
        if out.shape != (size,):
            raise ValueError(f"sys: expected its {name} to return {size} values, got shape {out.shape} "
                             f"at x = {x.tolist()}")
        return out

    f0 = call(0.0, np.zeros(n_in))
    g = np.column_stack([call(0.0, e) - f0 for e in np.eye(n_in)]) if n_in else np.zeros((size, 0))
    for u in (rng.standard_normal(n_in), 3.0 * rng.standard_normal(n_in), -2.0 * np.ones(n_in)):
        got, want = call(0.0, u), f0 + g @ u
        scale = np.abs(f0) + np.abs(g) @ np.abs(u) + 1e-300
        if not np.all(np.abs(got - want) <= AFFINE_RTOL * np.maximum(scale, 1e-12)):
            raise ValueError(f"sys: its {name} is not input affine (eq. (sys) needs f(x) + g(x) u): at x = "
                             f"{np.round(x, 6).tolist()}, u = {np.round(u, 6).tolist()} it returns "
                             f"{np.round(got, 9).tolist()}, f + g u gives {np.round(want, 9).tolist()}")
        later = call(1.7, u)
        if not np.allclose(later, got, rtol=AFFINE_RTOL, atol=1e-12):
            raise ValueError(f"sys: its {name} depends on time (a Plant is time invariant): at x = "
                             f"{np.round(x, 6).tolist()} it returns {np.round(got, 9).tolist()} at t = 0 and "
                             f"{np.round(later, 9).tolist()} at t = 1.7")


def _labels(loop: ClosedLoop) -> dict:
    """State and output labels of the loop: plant, filters, estimator, controller; outputs x, theta_hat, u."""
    plant, est = loop.plant, loop.estimator
    x = list(getattr(plant, "state_names", None) or [f"x[{i}]" for i in range(loop.n)])
    th = getattr(plant, "param_names", None)
    ports = list(getattr(plant, "port_names", None) or [f"u[{i}]" for i in range(plant.n_p)])
    k = np.size(est.output(est.state))
    if k != plant.q:
        hat = [f"Theta_hat[{i}]" for i in range(k)]
    else:      # the same labels as to_time_response's
        hat = [f"{v}_hat" for v in th] if th else [f"theta_hat[{i}]" for i in range(k)]
    xc = list(loop.controller.names) if loop.nc else []
    states = (x + [f"z[{i}]" for i in range(loop.nz)] + [f"estimator[{i}]" for i in range(loop.ne)] + xc)
    return dict(states=states, outputs=x + hat + ports[:plant.m], x=x, theta_hat=hat, u=ports[:plant.m], xc=xc)


def closed_loop(plant, regression, estimator, controller, *, theta, x0, sources=None, name: str = "adaptive_loop",
                **kwargs):
    """The adaptive closed loop of Proposition 3 as a ``control.NonlinearIOSystem``.

    The state is that of :class:`~powerbalance.loop.ClosedLoop` (``x``, filter
    states ``z``, estimator state, and a dynamic controller's state), the field
    its :meth:`~powerbalance.loop.ClosedLoop.rhs`; the system has no inputs
    (sources ``E`` as for :func:`powerbalance.simulate`) and the outputs
    ``(x, theta_hat, u)``, named after the plant's states and parameters.
    The loop is stiff: integrate it with ``solve_ivp_method="LSODA"`` (or
    ``"Radau"``/``"BDF"``) and tight tolerances, from ``sys.x0``.

    Parameters
    ----------
    plant, regression, estimator, controller, theta, sources
        As for :func:`powerbalance.simulate` (the estimator starts from its current state).
    x0 : array_like (n,)
        Initial plant state: the filters start exactly (``sys.x0`` is the full initial state).
    name : str
        The system's name.

    Returns
    -------
    control.NonlinearIOSystem
        With attributes ``x0`` (its initial state) and ``loop`` (the ``ClosedLoop``).
    """
    reject_unknown("closed_loop", kwargs)
    ct = _control()
    loop = ClosedLoop(plant, regression, estimator, controller, theta=theta, sources=sources)
    s0 = loop.start(x0)
    labels = _labels(loop)
    n, nz, ne = loop.n, loop.nz, loop.ne

    def updfcn(t, s, u, params):
        return loop.rhs(t, np.asarray(s, dtype=float))

    def outfcn(t, s, u, params):
        s = np.asarray(s, dtype=float)
        e = s[n + nz:n + nz + ne]
        xc = loop.controller_state(s) if loop.nc else None
        uc, _ = loop.ports(t, s[:n], e, xc)
        return np.concatenate([s[:n], np.atleast_1d(estimator.output(e)), uc])

    sys = ct.nlsys(updfcn, outfcn, inputs=0, outputs=labels["outputs"], states=labels["states"], name=name)
    sys.x0 = s0
    sys.loop = loop
    return sys


def to_time_response(result, *, title: str | None = None):
    """A :class:`~powerbalance.results.SimulationResult` as a ``control.TimeResponseData``.

    Outputs ``(x, theta_hat, u)`` (as for :func:`closed_loop`), states ``x`` (and
    a dynamic controller's ``xc``), inputs ``u``; names from ``result.settings["names"]``
    (set by :func:`powerbalance.simulate` from the plant's names), else ``x[i]``, ``theta[i]``, ``u[i]``.

    Returns
    -------
    control.TimeResponseData
        ``params`` holds the true values (``<name>_hat_true``) when the result knows them;
        ``sysname`` is the example's name (``settings["example"]``), else ``"powerbalance"``.
    """
    ct = _control()
    names = dict(result.settings.get("names", {}))
    n, m, k = result.x.shape[1], result.u.shape[1], result.theta_hat.shape[1]
    x = names.get("x") or [f"x[{i}]" for i in range(n)]
    th = names.get("theta")
    hat = [f"{v}_hat" for v in th] if th is not None and len(th) == k else [f"theta_hat[{i}]" for i in range(k)]
    u = names.get("u") or [f"u[{i}]" for i in range(m)]
    xc = getattr(result, "xc", None)
    states = result.x if xc is None else np.hstack([result.x, xc])
    state_labels = x + ([] if xc is None else list(names.get("xc") or [f"xc[{i}]" for i in range(xc.shape[1])]))
    outputs = np.hstack([result.x, result.theta_hat, result.u])
    params = None
    if result.theta_true is not None:
        params = {f"{v}_true": float(val) for v, val in zip(hat, np.asarray(result.theta_true).reshape(-1))} \
            if len(hat) == np.size(result.theta_true) else None
    sysname = result.settings.get("example") or "powerbalance"
    return ct.TimeResponseData(result.t, outputs.T, states.T, result.u.T, output_labels=x + hat + u,
                               state_labels=state_labels, input_labels=u, sysname=sysname,
                               title=title or f"{sysname}: {result.engine}", params=params,
                               success=result.success, message=result.message or None)
