"""What identification needs from a model, derived once: names, vectorised regressors, ``G``, simulation kernels.

:class:`Problem` wraps a :class:`~powerbalance.DissipativeModel` (or a core
:class:`~powerbalance.PowerBalance` with names) and provides

* the low-pass and high-pass inputs of the PBEP (Proposition 1, eq. (dynext))
  evaluated on whole columns of a log at once (sympy ``lambdify`` at build
  time, numpy in the loop), so the regression of a 60 000-row log costs a few
  vector operations plus the filter bank;
* ``G(theta)`` of eq. (calg) and its Jacobian;
* when the model has dynamics, the compiled right-hand side of
  ``x' = f(x, theta) + g(x, theta) u_p`` (eq. (sys)) with its Jacobians in ``x``
  and ``theta``, for simulation with forward sensitivities
  (:mod:`.simulation`);
* parameter bounds: ``bounds=`` given by the user, else the model file's
  ``[bounds]``, else ``(0, inf)`` for parameters declared positive.
"""

from __future__ import annotations

import weakref

import numpy as np

from ..regression import PBEP
from .methods import IdentificationError

__all__ = ["Problem"]

# what a symbolic model gives identification, derived once per model (sympy work is milliseconds per call)
_VECTORISED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_RHS_INTO: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _broadcast_rows(vals, N):
    return np.column_stack([np.broadcast_to(np.asarray(v, dtype=float), (N,)) for v in vals]) if vals \
        else np.zeros((N, 0))


class Problem:
    """A model prepared for identification from logs.

    Parameters
    ----------
    model : DissipativeModel or PowerBalance
    filter : LTIFilter, optional
        The regression filter ``F`` (remark P8); can be set later with :meth:`set_filter`.
    names : dict, optional
        For a core ``PowerBalance``: ``{"params": [...], "states": [...], "ports": [...]}``.
    bounds : dict name -> (lo, hi), optional
    """

    def __init__(self, model, filter=None, *, names=None, bounds=None):
        from ..model import PowerBalance

        self.symbolic = None
        if isinstance(model, PowerBalance):
            self._init_core(model, names)
        elif type(model).__name__ == "DissipativeModel":
            if names:
                raise ValueError("names: only for a core PowerBalance; a DissipativeModel names its own symbols")
            self._init_symbolic(model)
        else:
            raise TypeError(f"model: expected a DissipativeModel or a PowerBalance, got {type(model).__name__}")
        self.q = len(self.params)
        self.p = self.power_balance.p
        self.bounds = self._bounds(bounds)
        self.regression = self.filter = None
        if filter is not None:
            self.set_filter(filter)

    def set_filter(self, filter) -> None:
        """Use ``filter`` for the PBEP of Proposition 1 (any strictly proper stable filter, remark P8)."""
        self.regression = PBEP(self.power_balance, filter)
        self.filter = self.regression.filter

    # ----------------------------------------------------------------- building
    def _init_symbolic(self, model):
        import sympy as sp

        self.symbolic = model
        self.name = model.name
        self.params = tuple(str(s) for s in model.params)
        self.states = tuple(str(s) for s in model.states)
        self.ports = tuple(str(s) for s in model.ports)
        self.outputs = tuple(str(s) for s in model.output_symbols)
        G = tuple(str(g) for g in model.separation.G)
        if model.unseparated or len(G) < len(model.params):
            outside = (f"parameter(s) {list(model.unseparated)} do not enter the power balance; "
                       if model.unseparated else "")
            raise IdentificationError(
                f"model: {outside}G = {G} has {len(G)} entries for {len(model.params)} parameters "
                f"{list(self.params)} (A3 needs as many): the identification starts from the PBEP, which cannot "
                "estimate them; give them as constants (their known values) or reparameterise")
        cached = _VECTORISED.get(model)
        if cached is None:
            cached = _derive(model)
            _VECTORISED[model] = cached
        self.power_balance, self._low, self._high, self._G, self._G_jac = cached
        self.G_names = tuple(str(e) for e in model.separation.G)
        self.has_dynamics = model.dynamics is not None
        self.positive = tuple(bool(s.is_positive) for s in model.params)
        self.file_bounds = dict(getattr(model, "bounds", None) or {})
        self.verification = model.verification.get("power_balance", "")
        self._rhs = None
        self._output_exprs = None
        if model.output_symbols and model.outputs is not None:
            self._output_exprs = sp.lambdify([list(model.states), list(model.ports), list(model.params)],
                                             list(model.outputs), modules="numpy", cse=True)

    def _init_core(self, pb, names):
        names = dict(names or {})
        unknown = set(names) - {"params", "states", "ports", "outputs", "G", "model"}
        if unknown:
            raise ValueError(f"names: unknown key(s) {sorted(unknown)}; expected params, states, ports, outputs "
                             "(and optionally G, model)")
        for key, size in (("params", pb.q), ("states", pb.n), ("ports", pb.n_p)):
            got = names.get(key)
            if got is None:
                raise ValueError(f"names: a core PowerBalance needs names['{key}'] ({size} names)")
            if len(got) != size:
                raise ValueError(f"names['{key}']: expected {size} names, got {len(got)}: {list(got)}")
        self.name = str(names.get("model", "power balance"))
        self.params = tuple(map(str, names["params"]))
        self.states = tuple(map(str, names["states"]))
        self.ports = tuple(map(str, names["ports"]))
        self.outputs = tuple(map(str, names.get("outputs", ())))
        if self.outputs and len(self.outputs) != pb.n_p:
            raise ValueError(f"names['outputs']: expected {pb.n_p} names (one per port) or none, got {len(self.outputs)}")
        self.power_balance = pb
        G_names = names.get("G")
        if G_names is not None and len(G_names) != pb.p:
            raise ValueError(f"names['G']: expected {pb.p} names (one per entry of G), got {len(G_names)}")
        self.G_names = tuple(map(str, G_names)) if G_names is not None else tuple(f"G[{k}]" for k in range(pb.p))
        self._G = pb.G
        self._G_jac = None
        self.has_dynamics = False
        self.positive = (False,) * pb.q
        self.file_bounds = {}
        self.verification = "not checked (core PowerBalance given)"
        self._output_exprs = None

    def _bounds(self, bounds):
        lo = np.where(self.positive, 0.0, -np.inf)
        hi = np.full(self.q, np.inf)
        for source in (self.file_bounds, bounds or {}):
            for name, pair in source.items():
                if name not in self.params:
                    raise ValueError(f"bounds: {name!r} is not a parameter of the model (params: {list(self.params)})")
                a, b = (float(pair[0]), float(pair[1]))
                if not a < b:
                    raise ValueError(f"bounds[{name!r}]: expected lo < hi, got ({a}, {b})")
                k = self.params.index(name)
                lo[k], hi[k] = a, b
        return lo, hi

    # ----------------------------------------------------------------- numerics
    def G(self, theta) -> np.ndarray:
        """``G(theta)`` of eq. (calg)."""
        return np.asarray(self._G(np.asarray(theta, dtype=float)), dtype=float).reshape(self.p)

    def G_jacobian(self, theta) -> np.ndarray:
        """``dG/dtheta`` (p, q); central differences for a core ``PowerBalance``."""
        theta = np.asarray(theta, dtype=float)
        if self._G_jac is not None:
            return np.asarray(self._G_jac(theta), dtype=float).reshape(self.p, self.q)
        J = np.empty((self.p, self.q))
        for k in range(self.q):
            h = 1e-6 * max(1.0, abs(theta[k]))
            e = np.zeros(self.q)
            e[k] = h
            J[:, k] = (self.G(theta + e) - self.G(theta - e)) / (2 * h)
        return J

    def inputs(self, x, u_p, y_p):
        """Low-pass and high-pass filter inputs on whole columns: ``(N, n_low)``, ``(N, n_high)``."""
        N = x.shape[0]
        if self.symbolic is not None:
            args = ([x[:, k] for k in range(x.shape[1])], [u_p[:, k] for k in range(u_p.shape[1])],
                    [y_p[:, k] for k in range(y_p.shape[1])] if y_p.shape[1] else [np.zeros(N)] * u_p.shape[1])
            with np.errstate(all="ignore"):
                low = _broadcast_rows(self._low(*args), N)
                high = _broadcast_rows(self._high(*args), N)
            return low, high
        pb = self.power_balance
        yp = y_p if y_p.shape[1] else np.zeros_like(u_p)
        low = np.array([pb.lowpass_inputs(x[k], u_p[k], yp[k]) for k in range(N)])
        high = np.array([pb.highpass_inputs(x[k]) for k in range(N)])
        return low, high

    def predicted_outputs(self, x, u_p, theta):
        """Output symbols along a simulated trajectory (for instruments), or None when the supply uses none."""
        if not self.outputs:
            return np.zeros((x.shape[0], 0))
        if self._output_exprs is None:
            return None
        vals = self._output_exprs([x[:, k] for k in range(x.shape[1])], [u_p[:, k] for k in range(u_p.shape[1])],
                                  list(theta))
        return _broadcast_rows(vals, x.shape[0])

    def rhs_kernel(self):
        """Compiled ``rhs_into(x, u_p, theta, out)``: ``out = col(f + g u_p, df/dx, df/dtheta)`` (flat,
        ``n + n^2 + n q``, eq. (sys) and its Jacobians), built once per model."""
        if not self.has_dynamics:
            raise ValueError(f"{self.name}: simulation needs the model's dynamics (eq. (sys)); none were given")
        if self._rhs is None:
            m = self.symbolic
            self._rhs = _RHS_INTO.get(m)
            if self._rhs is None:
                from ..symbolic.codegen import compile_function

                F = m.explicit_dynamics()
                exprs = list(F) + list(F.jacobian(m.states)) + list(F.jacobian(m.params))
                n, q = m.n, m.q

                rhs, info = compile_function("identify_rhs", exprs, [("x", m.states), ("w", m.ports),
                                                                     ("theta", m.params)],
                                             shape=(n + n * n + n * q,), into=True)
                if info.backend != "numba":
                    raise ValueError(f"{self.name}: the simulation kernel did not compile with numba ({info.reason}); "
                                     "the instrumental-variable and output-error steps need it (use method='ls')")
                self._rhs = _RHS_INTO[m] = rhs
        return self._rhs


def _derive(model):
    """Power balance, vectorised PBEP inputs (low-pass, high-pass), ``G`` and ``dG`` of a symbolic model.

    Everything is built with numpy ``lambdify`` (no numba compile): identification
    evaluates the regressors on whole columns, and ``G`` a few hundred times.
    The core :class:`~powerbalance.PowerBalance` carries the stacking order
    ``G = col(G_s, G_S, G_d)`` of eq. (calg), the same as ``model.power_balance()``.
    """
    import sympy as sp

    from ..model import PowerBalance

    sep = model.separation
    x, up = list(model.states), list(model.ports)
    yp = list(model.output_symbols) or [sp.Dummy(f"y{k}") for k in range(model.n_p)]
    th = list(model.params)

    def vec(args, exprs):
        f = sp.lambdify(args, list(exprs), modules="numpy", cse=True)
        return lambda *a: np.array(f(*a), dtype=float)

    def scal(args, expr):
        f = sp.lambdify(args, expr, modules="numpy")
        return lambda *a: float(f(*a))

    fns = {}
    for name, phi, b, G, kind in sep.terms():
        args = [x] if kind == "x" else [x, up, yp]
        if G.rows:
            fns[f"phi_{name}"] = vec(args, phi)
            fns[f"G_{name}"] = vec([th], G)
        if sp.expand(b) != 0:
            fns[f"b_{name}"] = scal(args, b)
    pb = PowerBalance(q=model.q, n=model.n, n_p=model.n_p, theta=model.theta_probe, **fns)
    low, high = [], []
    for t in pb.terms:
        (high if t.highpass else low).extend(t.sign * e for e in getattr(sep, f"phi_{t.name}"))
    low.append(sep.b_s - sep.b_d)
    high.append(sep.b_S)
    signals = [x, up, yp]
    return (pb, sp.lambdify(signals, low, modules="numpy", cse=True),
            sp.lambdify(signals, high, modules="numpy", cse=True),
            vec([th], sep.G), vec([th], sep.G.jacobian(th)))
