"""Symbolic dissipative model: physics in sympy, everything the core needs derived and checked.

:class:`DissipativeModel` takes the storage ``S(x, theta)``, dissipation
``d(x, theta)`` and supply rate ``s(u_p, y_p, theta)`` of assumption A2
(eq. (powbal)) as sympy expressions, optionally with the dynamics of
eq. (sys), and derives

* the separable form of A3, eq. (linpar), with the stacked ``G`` of
  eq. (calg) (:attr:`DissipativeModel.separation`), and the combined form of
  remark P10 (:attr:`DissipativeModel.combined`);
* a check that ``dS/dt = -d + s`` along the dynamics (eq. (powbal));
* the core objects: :class:`~powerbalance.model.Plant` (eq. (sys)),
  :class:`~powerbalance.model.PowerBalance`, the PBEP of Proposition 1 and
  the standard LRE of Proposition 2 (A6, derived from the dynamics);
* ``G`` and its Jacobian compiled for :class:`~powerbalance.GDEstimator`;
* remark P9: unknown constant sources promoted to parameters.

All numeric functions are generated once (:mod:`.codegen`, CSE + numba).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .._validation import reject_unknown
from .codegen import compile_function
from .separation import Sampler, SeparationError, evaluate, fit_to_given, is_identity, separate
from .values import check_model_expr, rationalise, to_expr, to_matrix, to_number

__all__ = ["DissipativeModel", "Separation", "CombinedSeparation", "StandardParameterisation",
           "PowerBalanceError", "AssumptionA6Error", "DissipativityWarning", "ModelDefinitionError"]

DEFAULT_PARAM_BOX = (0.5, 2.0)
DEFAULT_SIGNAL_BOX = (-2.0, 2.0)


class ModelDefinitionError(ValueError):
    """The symbols or expressions given to a symbolic model are inconsistent."""


class PowerBalanceError(ValueError):
    """``dS/dt = -d + s`` (eq. (powbal)) does not hold along the given dynamics."""


class AssumptionA6Error(ValueError):
    """The dynamics do not admit the linear parameterisation of assumption A6 (eq. (linparsys))."""


class DissipativityWarning(UserWarning):
    """A storage or dissipation function took a negative value on the sample (A2 needs S, d >= 0)."""


def _matrix(v):
    return sp.Matrix(list(v)) if v else sp.zeros(0, 1)


class _Blocks:
    """Stacked view shared by the separations: ``G`` is the column of the blocks' ``G`` in ``terms()`` order."""

    def terms(self):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def G(self) -> sp.Matrix:
        """Stacked ``G`` (eq. (calg)): the blocks in the order of :meth:`terms`."""
        return sp.Matrix.vstack(*[blk[3] for blk in self.terms()])

    @property
    def sizes(self) -> dict:
        return {blk[0]: blk[3].rows for blk in self.terms()}

    @property
    def p(self) -> int:
        return self.G.rows

    def __str__(self) -> str:
        return _describe(self)


@dataclass(frozen=True)
class Separation(_Blocks):
    """The separable power balance of A3, eq. (linpar), stacked as in eq. (calg).

    ``s = phi_s^T G_s + b_s``, ``S = phi_S^T G_S + b_S``, ``d = phi_d^T G_d + b_d``
    and ``G = col(G_s, G_S, G_d)``; every ``phi`` and ``b`` is free of
    parameters, every ``G`` free of signals. ``phi_s``, ``b_s`` are functions of
    ``(x, u_p, y_p)``, the others of ``x``.

    Attributes
    ----------
    phi_s, phi_S, phi_d, G_s, G_S, G_d, G : sympy Matrix (column vectors)
    b_s, b_S, b_d : sympy expressions
    p : int                    ``p = p_s + p_S + p_d``
    sizes : dict               ``{"s": p_s, "S": p_S, "d": p_d}``
    notes : tuple of str       what the derivation merged or dropped
    """

    phi_s: sp.Matrix
    b_s: sp.Expr
    G_s: sp.Matrix
    phi_S: sp.Matrix
    b_S: sp.Expr
    G_S: sp.Matrix
    phi_d: sp.Matrix
    b_d: sp.Expr
    G_d: sp.Matrix
    notes: tuple = ()

    def terms(self):
        """``(name, phi, b, G, signal kind)`` for each term, in the stacking order ``G = col(G_s, G_S, G_d)``."""
        return (("s", self.phi_s, self.b_s, self.G_s, "all"), ("S", self.phi_S, self.b_S, self.G_S, "x"),
                ("d", self.phi_d, self.b_d, self.G_d, "x"))


@dataclass(frozen=True)
class CombinedSeparation(_Blocks):
    """Combined form of remark P10: ``s - d = phi_sd^T G_sd + b_sd``, ``S = phi_S^T G_S + b_S``.

    ``G = col(G_sd, G_S)``. Remark P10 writes ``s + d``; the power balance
    is ``dS/dt = s - d``, so the net supply ``s - d`` is what is parameterised
    (the core's :meth:`PowerBalance.combined` uses the same convention).
    """

    phi_sd: sp.Matrix
    b_sd: sp.Expr
    G_sd: sp.Matrix
    phi_S: sp.Matrix
    b_S: sp.Expr
    G_S: sp.Matrix
    notes: tuple = ()

    def terms(self):
        """``(name, phi, b, G, signal kind)`` for each term, in the stacking order ``G = col(G_sd, G_S)``."""
        return (("sd", self.phi_sd, self.b_sd, self.G_sd, "all"), ("S", self.phi_S, self.b_S, self.G_S, "x"))


@dataclass(frozen=True)
class StandardParameterisation:
    """Assumption A6, eq. (linparsys): ``f = w_f C(theta) + b_f``, ``g_ij = phi_g_ij^T C(theta) + b_g_ij``.

    Attributes
    ----------
    w_f : sympy Matrix (n, n_w)
    b_f : sympy Matrix (n, 1)
    phi_g : list of sympy Matrix, ``phi_g[k]`` is the (n, n_p) matrix of the k-th entries of ``phi_g_ij``
    B_g : sympy Matrix (n, n_p), eq. (inpmat)
    C : sympy Matrix (n_w, 1), the overparameterisation ``Theta = C(theta)`` (eq. (The))
    """

    w_f: sp.Matrix
    b_f: sp.Matrix
    phi_g: list
    B_g: sp.Matrix
    C: sp.Matrix

    @property
    def n_w(self) -> int:
        return self.C.rows


def _describe(sep) -> str:
    lines = [f"{type(sep).__name__} (p = {sep.p}):"]
    for name, phi, b, G, _ in sep.terms():
        lines.append(f"  {name}: phi_{name} = {list(phi)}, G_{name} = {list(G)}, b_{name} = {b}")
    for n in sep.notes:
        lines.append(f"  note: {n}")
    return "\n".join(lines)


def _symbols(name: str, value, allow_empty: bool) -> list:
    if value is None:
        value = []
    if isinstance(value, sp.Symbol):
        value = [value]
    if isinstance(value, sp.MatrixBase):
        value = list(value)
    try:
        out = list(value)
    except TypeError:
        raise TypeError(f"{name}: expected a sequence of sympy Symbols, got {type(value).__name__}") from None
    for s in out:
        if not isinstance(s, sp.Symbol):
            raise TypeError(f"{name}: expected sympy Symbols, got {s!r} ({type(s).__name__}); "
                            "use sympy.symbols(...) and write expressions in terms of them")
    if not out and not allow_empty:
        raise ModelDefinitionError(f"{name}: expected at least one symbol, got none")
    if len(set(out)) != len(out):
        dup = sorted({str(s) for s in out if out.count(s) > 1})
        raise ModelDefinitionError(f"{name}: symbol(s) {dup} listed twice")
    return out


_rationalise = rationalise


def _constants(constants) -> dict:
    """The ``constants`` table ``{Symbol: number}`` with each value a real number (text refused, :mod:`.values`)."""
    out = {}
    for k, v in (constants or {}).items():
        if not isinstance(k, sp.Symbol):
            raise TypeError(f"constants: expected Symbol keys, got {k!r}")
        try:
            out[k] = to_number(f"constants[{k}]", v)
        except ValueError as exc:
            raise ModelDefinitionError(str(exc)) from None
    return out


def _expr(name: str, value):
    e = to_expr(name, value)
    if isinstance(e, sp.MatrixBase):
        if e.shape == (1, 1):
            return e[0, 0]
        raise ModelDefinitionError(f"{name}: expected a scalar expression, got a matrix of shape {e.shape}")
    if not isinstance(e, sp.Expr):
        raise TypeError(f"{name}: expected a sympy expression, got {type(e).__name__}")
    try:
        return check_model_expr(name, e)
    except ValueError as exc:
        raise ModelDefinitionError(str(exc)) from None


class DissipativeModel:
    """A dissipative system (A2) given by sympy expressions, with its A3 separation derived.

    Parameters
    ----------
    states : sequence of Symbol
        State ``x`` (n).
    controls : sequence of Symbol
        Controls ``u`` (m >= 1): the first ports of ``u_p = col(u, E)``.
    params : sequence of Symbol
        Unknown parameters ``theta`` (q). Declare them ``positive=True`` when
        they are (fractional powers then separate).
    storage : sympy expression
        ``S(x, theta)`` (eq. (powbal)); parameter-free constant terms are irrelevant.
    supply : sympy expression
        ``s(u_p, y_p, theta)``, in the states, ports and parameters (and in
        the output symbols when ``outputs`` is a dict).
    dissipation : sympy expression, default 0
        ``d(x, theta)``.
    sources : sequence of Symbol, optional
        External sources ``E``: the ports after the controls.
    dynamics : sequence of n expressions, optional
        ``x' = f(x, theta) + g(x, theta) u_p`` (eq. (sys)), or the right-hand
        side ``r`` of ``mass_matrix * x' = r`` when ``mass_matrix`` is given.
        Needed for :meth:`plant`, :meth:`standard_lre` and the check of the
        power balance.
    outputs : sequence of n_p expressions or dict Symbol -> expression, optional
        ``y_p = h(x, theta) + j(x, theta) u_p``. With a dict, the supply may
        use the output symbols directly (a measured ``y_p``); they are
        substituted for the check of the power balance.
    G : sequence, or dict with keys among "s", "S", "d", "sd", optional
        Override of the derived parameter functions: each term's parameter
        dependence is re-expressed on these entries (an error names any
        parameter function not in their span). A flat sequence is shared by
        the terms (each keeps the entries it uses); a dict fixes each block.
    constants : dict Symbol -> number, optional
        Known constants, substituted at construction.
    mass_matrix : (n, n) sympy Matrix, optional
        Dynamics in mass-matrix form ``M(x, theta) x' = r(x, u_p, theta)``.
    costate : sequence of n expressions, optional
        ``w`` with ``mass_matrix^T w = grad S`` (e.g. ``(grad_q S, qdot)`` for
        Euler-Lagrange); makes the power-balance check symbolic in mass-matrix form.
    domain : dict Symbol -> (lo, hi), optional
        Sampling box for numerical checks: default (0.5, 2) for parameters and
        (-2, 2) for signals. The parameter part is the default box of
        :meth:`check_monotone`.
    verify : bool, default True
        Check the power balance along ``dynamics`` (raise :class:`PowerBalanceError`).
    numba : bool, default True
        Compile the derived functions with numba (else plain Python/numpy).
    seed : int, default 0
        Seed of every random sample (deterministic results).
    name : str

    Attributes
    ----------
    separation : Separation         A3 form and stacked ``G`` (eq. (calg))
    combined : CombinedSeparation   remark P10 form (derived on first access)
    verification : dict             how the power balance was checked
    n, m, n_p, q : int

    Raises
    ------
    ModelDefinitionError
        Unknown or repeated symbols, wrong dimensions, a storage or dissipation
        depending on ports, non input-affine dynamics.
    SeparationError
        A term that is not separable (A3), or a ``G`` override that does not span it.
    PowerBalanceError
        ``dS/dt + d - s`` is not identically zero along ``dynamics``; the
        message gives the residual.

    Examples
    --------
    >>> import sympy as sp, powerbalance as pb
    >>> x1, x2, u, E = sp.symbols("x1 x2 u E")
    >>> t1, t2 = sp.symbols("theta1 theta2", positive=True)
    >>> m = pb.DissipativeModel(states=[x1, x2], controls=[u], sources=[E], params=[t1, t2],
    ...     storage=(t1 * x1**2 + t1**2 * x2**2) / 2, dissipation=t2 * x2**2, supply=E * x1,
    ...     dynamics=[(-x2 * u + E) / t1, (-t2 * x2 + x1 * u) / t1**2], outputs=[0, x1])
    >>> list(m.separation.G)
    [theta1, theta1**2, theta2]
    """

    def __init__(self, *, states, controls, params, storage, supply, dissipation=0, sources=(), dynamics=None,
                 outputs=None, G=None, constants=None, mass_matrix=None, costate=None, domain=None,
                 verify: bool = True, numba: bool = True, seed: int = 0, name: str = "model", **kwargs):
        reject_unknown("DissipativeModel", kwargs)
        self.name = str(name)
        self.states = _symbols("states", states, False)
        self.controls = _symbols("controls", controls, False)
        self.sources = _symbols("sources", sources, True)
        self.params = _symbols("params", params, False)
        self.ports = self.controls + self.sources
        self.n, self.m, self.q = len(self.states), len(self.controls), len(self.params)
        self.n_p = len(self.ports)
        self._numba = bool(numba)
        self._seed = int(seed)
        self._G_override = G
        consts = _constants(constants)
        self.constants = consts
        groups = [("states", self.states), ("controls", self.controls), ("sources", self.sources),
                  ("params", self.params), ("constants", list(consts))]
        seen = {}
        for gname, syms in groups:
            for s in syms:
                if s in seen:
                    raise ModelDefinitionError(f"{gname}: symbol {s} is also listed in {seen[s]}; "
                                               "each symbol must have exactly one role")
                seen[s] = gname

        def prep(name_, value):
            return _rationalise(_expr(name_, value).xreplace(consts))

        # outputs
        self.output_symbols: list = []
        if outputs is None:
            out_exprs = None
        elif isinstance(outputs, dict):
            self.output_symbols = _symbols("outputs (keys)", list(outputs), True)
            for s in self.output_symbols:
                if s in seen:
                    raise ModelDefinitionError(f"outputs: symbol {s} is also listed in {seen[s]}")
            out_exprs = [prep(f"outputs[{s}]", v) for s, v in outputs.items()]
        else:
            out_exprs = [prep(f"outputs[{k}]", v) for k, v in enumerate(_as_list("outputs", outputs))]
        if out_exprs is not None and len(out_exprs) != self.n_p:
            raise ModelDefinitionError(f"outputs: expected {self.n_p} expression(s), one per port u_p = "
                                       f"{self.ports}, got {len(out_exprs)}")
        self.outputs = None if out_exprs is None else sp.Matrix(out_exprs)
        self.storage = prep("storage", storage)
        self.dissipation = prep("dissipation", dissipation)
        self.supply = prep("supply", supply)
        X, U, TH, Y = set(self.states), set(self.ports), set(self.params), set(self.output_symbols)
        self._check_symbols("storage", self.storage, X | TH, U | Y, "S(x, theta) of A2 depends on the state and "
                            "the parameters only")
        self._check_symbols("dissipation", self.dissipation, X | TH, U | Y, "d(x, theta) of A2 depends on the "
                            "state and the parameters only (use the combined form of P10 via supply if needed)")
        self._check_symbols("supply", self.supply, X | U | TH | Y, set(), "")
        if self.outputs is not None:
            for k, e in enumerate(self.outputs):
                self._check_symbols(f"outputs[{k}]", e, X | U | TH, Y, "outputs are functions of x, u_p, theta")
        self.mass_matrix = None
        self.dynamics = None
        if dynamics is not None:
            dyn = [prep(f"dynamics[{k}]", v) for k, v in enumerate(_as_list("dynamics", dynamics))]
            if len(dyn) != self.n:
                raise ModelDefinitionError(f"dynamics: expected {self.n} expression(s), one per state "
                                           f"{self.states}, got {len(dyn)}")
            for k, e in enumerate(dyn):
                self._check_symbols(f"dynamics[{k}]", e, X | U | TH, Y, "x' = f(x, theta) + g(x, theta) u_p")
            self.dynamics = sp.Matrix(dyn)
            if mass_matrix is not None:
                M = rationalise(to_matrix("mass_matrix", mass_matrix).xreplace(consts))
                if M.shape != (self.n, self.n):
                    raise ModelDefinitionError(f"mass_matrix: expected shape ({self.n}, {self.n}), got {M.shape}")
                for e in M:
                    self._check_symbols("mass_matrix", e, X | TH, U | Y, "M(x, theta)")
                self.mass_matrix = M
        elif mass_matrix is not None:
            raise ModelDefinitionError("mass_matrix: given without dynamics (the right-hand side r of M x' = r)")
        self._costate = None if costate is None else sp.Matrix(
            [prep(f"costate[{k}]", v) for k, v in enumerate(_as_list("costate", costate))])
        if self._costate is not None and self._costate.rows != self.n:
            raise ModelDefinitionError(f"costate: expected {self.n} expressions, got {self._costate.rows}")
        # sampling domain
        dom = {s: DEFAULT_PARAM_BOX for s in self.params}
        for s in self.states + self.ports + self.output_symbols:
            dom[s] = DEFAULT_SIGNAL_BOX
        for k, v in (domain or {}).items():
            if k not in dom:
                raise ModelDefinitionError(f"domain: {k} is not a symbol of the model")
            lo, hi = (float(v[0]), float(v[1]))
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ModelDefinitionError(f"domain: expected (lo, hi) with lo < hi for {k}, got {v!r}")
            dom[k] = (lo, hi)
        self.domain = dom
        self._compiled: dict = {}
        self._combined = None
        self._standard = None
        self.separation = self._separate()
        self.verification = {"power_balance": "not checked (no dynamics)"}
        if self.dynamics is not None:
            self._input_affine()
            if verify:
                self.verification["power_balance"] = self._verify_power_balance()
        self._check_nonnegative()
        missing = [str(s) for s in self.params if not any(s in g.free_symbols for g in self.separation.G)]
        if missing:
            warnings.warn(f"{self.name}: parameter(s) {missing} do not enter the power balance (e.g. a gyrator "
                          "or transformer constant cancels in it): they cannot be estimated from the PBEP",
                          UserWarning, stacklevel=2)

    # ------------------------------------------------------------------ checks
    def _check_symbols(self, name, expr, allowed, forbidden, why):
        free = expr.free_symbols
        bad = free & forbidden
        if bad:
            raise ModelDefinitionError(f"{name}: depends on {sorted(map(str, bad))}, but {why}")
        unknown = free - allowed - forbidden
        if unknown:
            raise ModelDefinitionError(
                f"{name}: symbol(s) {sorted(map(str, unknown))} are neither states, controls, sources, outputs "
                f"nor parameters of the model; declare them (params=, sources=, ...) or give their values "
                f"in constants=")

    def _sampler(self, offset: int = 0) -> Sampler:
        return Sampler(self.domain, self._seed + offset)

    def _signals(self, kind: str):
        if kind == "x":
            return self.states
        return self.states + self.ports + self.output_symbols

    def _input_affine(self):
        r = self.dynamics
        for k in range(self.n):
            for u in self.ports:
                if sp.expand(sp.diff(r[k], u, 2)) != 0 or any(
                        sp.expand(sp.diff(r[k], u, v)) != 0 for v in self.ports if v != u):
                    raise ModelDefinitionError(
                        f"dynamics[{k}]: {r[k]} is not input affine in u_p = {self.ports} (eq. (sys) needs "
                        f"f(x, theta) + g(x, theta) u_p); it is nonlinear in {u}")

    def _supply_in_states(self):
        s = self.supply
        if self.output_symbols:
            s = s.xreplace(dict(zip(self.output_symbols, list(self.outputs))))
        return s

    def _verify_power_balance(self) -> str:
        S, d, s = self.storage, self.dissipation, self._supply_in_states()
        grad = sp.Matrix([sp.diff(S, x) for x in self.states])
        sampler = self._sampler(101)
        if self.mass_matrix is None:
            resid = (grad.T * self.dynamics)[0, 0] + d - s
        else:
            w = self._costate
            if w is not None:
                ok, how, _ = _all_identity(self.mass_matrix.T * w - grad, sampler)
                if not ok:
                    raise ModelDefinitionError("costate: mass_matrix^T w != grad S; give w with M^T w = grad S")
            elif self.n <= 3:
                w = self.mass_matrix.T.LUsolve(grad).applyfunc(sp.cancel)
            else:
                return self._verify_numerically(grad, d, s, sampler)
            resid = (w.T * self.dynamics)[0, 0] + d - s
        ok, how, res = is_identity(resid, sampler, n_points=16)
        if not ok:
            shown = sp.expand(resid)
            if sp.count_ops(shown) < 300:
                shown = sp.factor(shown)
            raise PowerBalanceError(
                f"{self.name}: the power balance dS/dt = -d + s (eq. (powbal)) does not hold along the dynamics: "
                f"dS/dt + d - s = {shown} (relative residual {res:.3g} at random points); check the signs of d "
                f"and s, the storage and the dynamics")
        return f"{how} (dS/dt + d - s == 0)" + ("" if how == "symbolic" else f", max relative residual {res:.2g}")

    def _verify_numerically(self, grad, d, s, sampler) -> str:
        syms = self.states + self.ports + self.params
        pts = sampler.points(syms, 24)
        Mv = evaluate(list(self.mass_matrix), syms, pts).reshape(-1, self.n, self.n)
        rv = evaluate(list(self.dynamics), syms, pts)
        gv = evaluate(list(grad), syms, pts)
        dv = evaluate([d], syms, pts)[:, 0]
        sv = evaluate([s], syms, pts)[:, 0]
        worst = 0.0
        for k in range(pts.shape[0]):
            xd = np.linalg.solve(Mv[k], rv[k])
            terms = np.concatenate([gv[k] * xd, [dv[k], sv[k]]])
            res = abs(gv[k] @ xd + dv[k] - sv[k]) / max(np.abs(terms).sum(), 1e-300)
            worst = max(worst, res)
        if worst > 1e-9:
            raise PowerBalanceError(f"{self.name}: the power balance dS/dt = -d + s does not hold along the "
                                    f"dynamics (relative residual {worst:.3g} at random points)")
        return f"numerical at 24 random points (mass-matrix form), max relative residual {worst:.2g}"

    def _check_nonnegative(self):
        sampler = self._sampler(202)
        for name, e in (("storage", self.storage), ("dissipation", self.dissipation)):
            syms = sorted(e.free_symbols, key=sp.default_sort_key)
            if not syms:
                if float(e) < 0:
                    warnings.warn(f"{self.name}: {name} = {e} is negative", DissipativityWarning, stacklevel=3)
                continue
            pts = sampler.points(syms, 256)
            v = evaluate([e], syms, pts)[:, 0]
            scale = np.nanmax(np.abs(v)) if np.any(np.isfinite(v)) else 1.0
            bad = np.where(v < -1e-12 * max(scale, 1e-300))[0]
            if bad.size:
                k = bad[np.argmin(v[bad])]
                at = {str(s): float(pts[k, i]) for i, s in enumerate(syms)}
                warnings.warn(f"{self.name}: {name} {'S' if name == 'storage' else 'd'} = {e} is negative on the "
                              f"sample, e.g. {v[k]:.4g} at {at}; A2 needs a nonnegative "
                              f"{name} (check the model or the sampling domain=)", DissipativityWarning, stacklevel=3)

    # -------------------------------------------------------------- separation
    def _term_given(self, term):
        G = self._G_override
        if G is None:
            return None, True
        if isinstance(G, dict):
            unknown = set(G) - {"s", "S", "d", "sd"}
            if unknown:
                raise ModelDefinitionError(f"G: unknown block(s) {sorted(unknown)}; expected keys among s, S, d, sd")
            if term not in G:
                return None, True
            return [self._given_entry(term, g) for g in _as_list(f"G[{term!r}]", G[term])], False
        return [self._given_entry("", g) for g in _as_list("G", G)], True

    def _given_entry(self, term, g):
        e = _rationalise(_expr(f"G_{term}", g).xreplace(self.constants))
        extra = e.free_symbols - set(self.params)
        if extra:
            raise ModelDefinitionError(f"G{'_' + term if term else ''}: entry {e} contains {sorted(map(str, extra))}, "
                                       "which are not parameters; G(theta) depends on theta only")
        return e

    def _separate_term(self, term, expr, kind, mod_constants):
        sampler = self._sampler(len(term) * 7 + ord(term[0]))
        try:
            cols, b, notes = separate([expr], params=self.params, signals=self._signals(kind), names=[term],
                                      sampler=sampler, mod_constants=mod_constants)
        except SeparationError:
            raise
        given, flat = self._term_given(term)
        if given is None:
            phi = [c.phi[0] for c in cols]
            G = [c.g for c in cols]
            return _matrix(phi), b[0], _matrix(G), notes
        phis, b = fit_to_given(cols, b, given, params=self.params, sampler=sampler, term=term, allow_unused=flat)
        keep = [k for k, ph in enumerate(phis) if ph is not None]
        return _matrix([phis[k][0] for k in keep]), b[0], _matrix([given[k] for k in keep]), notes

    def _check_flat_used(self, seps):
        G = self._G_override
        if G is None or isinstance(G, dict):
            return
        given = [self._given_entry("", g) for g in _as_list("G", G)]
        used = set()
        for blk in seps:
            used |= set(blk)
        unused = [g for g in given if g not in used]
        if unused:
            raise SeparationError(f"G: entr{'y' if len(unused) == 1 else 'ies'} {unused} not used by any term of the "
                                  "power balance (it would give an identically zero regressor column); remove it")

    def _separate(self) -> Separation:
        phi_s, b_s, G_s, n1 = self._separate_term("s", self.supply, "all", False)
        phi_S, b_S, G_S, n2 = self._separate_term("S", self.storage, "x", True)
        phi_d, b_d, G_d, n3 = self._separate_term("d", self.dissipation, "x", False)
        self._check_flat_used([list(G_s), list(G_S), list(G_d)])
        sep = Separation(phi_s, b_s, G_s, phi_S, b_S, G_S, phi_d, b_d, G_d, tuple(n1 + n2 + n3))
        if sep.p == 0:
            raise SeparationError(f"{self.name}: no term of the power balance depends on the parameters "
                                  f"{self.params}; there is nothing to estimate")
        self._check_separation(sep)
        return sep

    def _check_separation(self, sep):
        sampler = self._sampler(303)
        for name, phi, b, G, _ in sep.terms():
            orig = {"s": self.supply, "S": self.storage, "d": self.dissipation, "sd": self.supply - self.dissipation}[name]
            recon = (phi.T * G)[0, 0] + b if phi.rows else b
            diff = orig - recon
            # constants are irrelevant in the storage: compare its gradient
            diffs = [sp.diff(diff, x) for x in self.states] if name == "S" else [diff]
            ok, _, res = _all_identity(diffs, sampler)
            if not ok:   # pragma: no cover - an internal inconsistency
                raise SeparationError(f"{name}: internal error, the separation does not reproduce the term "
                                      f"(relative residual {res:.3g})")

    @property
    def combined(self) -> CombinedSeparation:
        """Remark P10: ``s - d`` parameterised at once (derived on first access)."""
        if self._combined is None:
            phi, b, G, n1 = self._separate_term("sd", self.supply - self.dissipation, "all", False)
            self._check_flat_used([list(G), list(self.separation.G_S)])
            sep = self.separation
            self._combined = CombinedSeparation(phi, b, G, sep.phi_S, sep.b_S, sep.G_S, tuple(n1))
            self._check_separation(self._combined)
        return self._combined

    # ------------------------------------------------------------- compilation
    def _compile(self, key, exprs, args, shape=(), solve=None):
        if key not in self._compiled:
            fn, info = compile_function(key, exprs, args, shape=shape, solve=solve, numba=self._numba)
            self._compiled[key] = (fn, info)
        return self._compiled[key][0]

    @property
    def compile_info(self) -> dict:
        """``{name: CompileInfo}`` of every function compiled so far (backend, reason, source, ops)."""
        return {k: v[1] for k, v in self._compiled.items()}

    def _args(self, kind):
        ys = self.output_symbols or [sp.Dummy(f"y{k}") for k in range(self.n_p)]
        if kind == "x":
            return [("x", self.states)]
        if kind == "all":
            return [("x", self.states), ("up", self.ports), ("yp", ys)]
        if kind == "theta":
            return [("theta", self.params)]
        if kind == "x_theta":
            return [("x", self.states), ("theta", self.params)]
        raise ValueError(kind)

    def _theta_probe(self):
        return np.array([0.5 * (self.domain[s][0] + self.domain[s][1]) for s in self.params])

    def compile_controller(self, beta, t: sp.Symbol | None = None):
        """Compile a known-parameter control law ``beta(x, theta, t)`` (assumption A5).

        Parameters
        ----------
        beta : sequence of m sympy expressions in the states, parameters and ``t``
        t : Symbol, optional   the time symbol used in ``beta``

        Returns
        -------
        callable ``(x, theta, t) -> (m,)`` for :class:`~powerbalance.CertaintyEquivalentController`
        """
        exprs = [_rationalise(_expr(f"beta[{k}]", e).xreplace(self.constants)) for k, e in
                 enumerate(_as_list("beta", beta))]
        if len(exprs) != self.m:
            raise ModelDefinitionError(f"beta: expected {self.m} expression(s), one per control, got {len(exprs)}")
        tt = t if t is not None else sp.Dummy("t")
        allowed = set(self.states) | set(self.params) | {tt}
        for k, e in enumerate(exprs):
            self._check_symbols(f"beta[{k}]", e, allowed, set(self.ports), "beta(x, theta, t) of A5")
        key = f"beta_{len(self._compiled)}"
        return self._compile(key, exprs, [("x", self.states), ("theta", self.params), ("t", tt)], shape=(self.m,))

    # ------------------------------------------------------------ core objects
    def plant(self):
        """The input-affine plant of eq. (sys) as a core :class:`~powerbalance.model.Plant`.

        ``f = r|_{u_p=0}``, ``g = dr/du_p`` (solved through the mass matrix when
        given); ``h``, ``j`` likewise from ``outputs``.
        """
        from ..model import Plant

        if self.dynamics is None:
            raise ModelDefinitionError(f"{self.name}: plant() needs dynamics= (eq. (sys))")
        r = self.dynamics
        zero = {u: 0 for u in self.ports}
        f = r.xreplace(zero)
        g = r.jacobian(self.ports) if self.ports else sp.zeros(self.n, 0)
        args = self._args("x_theta")
        solve = None if self.mass_matrix is None else (self.mass_matrix, self.n)
        ff = self._compile("f", f, args, shape=(self.n,), solve=solve)
        gg = self._compile("g", g, args, shape=(self.n, self.n_p), solve=solve)
        hh = jj = None
        if self.outputs is not None:
            h = self.outputs.xreplace(zero)
            j = self.outputs.jacobian(self.ports)
            for k in range(self.n_p):
                if any(sp.expand(sp.diff(j[k, i], u)) != 0 for i in range(self.n_p) for u in self.ports):
                    raise ModelDefinitionError(f"outputs[{k}]: not affine in u_p (eq. (sys): y_p = h + j u_p)")
            hh = self._compile("h", h, args, shape=(self.n_p,))
            if any(sp.expand(e) != 0 for e in j):
                jj = self._compile("j", j, args, shape=(self.n_p, self.n_p))
        return Plant(ff, gg, h=hh, j=jj, n=self.n, m=self.m, q=self.q, n_p=self.n_p, theta=self._theta_probe())

    def _term_functions(self, sep):
        out = {}
        for name, phi, b, G, kind in sep.terms():
            if G.rows:
                out[f"phi_{name}"] = self._compile(f"phi_{name}{self._tag(sep)}", list(phi), self._args(kind),
                                                   shape=(G.rows,))
                out[f"G_{name}"] = self._compile(f"G_{name}{self._tag(sep)}", list(G), self._args("theta"),
                                                 shape=(G.rows,))
            if sp.expand(b) != 0:
                out[f"b_{name}"] = self._compile(f"b_{name}{self._tag(sep)}", b, self._args(kind))
        return out

    @staticmethod
    def _tag(sep):
        return "_c" if isinstance(sep, CombinedSeparation) else ""

    def power_balance(self, combined: bool = False):
        """The separable power balance as a core :class:`~powerbalance.model.PowerBalance` (A3, eq. (calg)).

        Parameters
        ----------
        combined : bool
            Use the form of remark P10 (:attr:`combined`) instead of A3's three terms.
        """
        from ..model import PowerBalance

        sep = self.combined if combined else self.separation
        fns = self._term_functions(sep)
        if not any(k.startswith("b_") for k in fns):
            warnings.warn(f"{self.name}: every term of the power balance is parameterised (no known b term), so "
                          "Y = 0 and Y = Omega^T G(theta) determines G(theta) at most up to scale; keep some "
                          "known power (a known source, a known storage) in the model", UserWarning, stacklevel=2)
        kw = dict(q=self.q, n=self.n, n_p=self.n_p, theta=self._theta_probe())
        if combined:
            return PowerBalance.combined(**kw, **fns)
        return PowerBalance(**kw, **fns)

    def pbep(self, filter, combined: bool = False):
        """The PBEP of Proposition 1 (eq. (dynext)) as a core :class:`~powerbalance.PBEP`.

        Parameters
        ----------
        filter : float, (num, den), LTIFilter or control.TransferFunction   (eq. (f), remark P8)
        combined : bool   use remark P10's form
        """
        from ..regression import PBEP

        return PBEP(self.power_balance(combined), filter)

    def G_function(self, combined: bool = False, jacobian: bool = False):
        """Compiled ``G(theta)`` of eq. (calg) (and its Jacobian ``(p, q)``) for :class:`~powerbalance.GDEstimator`.

        Returns
        -------
        G : callable ``theta -> (p,)``, or ``(G, G_jacobian)`` when ``jacobian``
        """
        sep = self.combined if combined else self.separation
        Gm = sep.G
        tag = self._tag(sep)
        G = self._compile(f"G{tag}", list(Gm), self._args("theta"), shape=(Gm.rows,))
        if not jacobian:
            return G
        J = Gm.jacobian(self.params)
        return G, self._compile(f"G_jacobian{tag}", J, self._args("theta"), shape=(Gm.rows, self.q))

    def check_monotone(self, T=None, P=None, *, box=None, combined: bool = False, **kwargs):
        """Assumption A4 for the derived ``G`` (see :func:`powerbalance.check_monotone`).

        ``box`` defaults to the parameter part of ``domain``.
        """
        from .monotone import check_monotone

        G = (self.combined if combined else self.separation).G
        if box is None:
            box = {s: self.domain[s] for s in self.params}
        elif not isinstance(box, dict):
            box = dict(zip(self.params, box))
        return check_monotone(G, box, T=T, P=P, **kwargs)

    # ------------------------------------------------------------ standard LRE
    def explicit_dynamics(self) -> sp.Matrix:
        """``x' = f(x, theta) + g(x, theta) u_p`` solved for ``x'`` (eq. (sys)): ``M^{-1} r`` in mass-matrix form.

        Raises
        ------
        AssumptionA6Error
            Without dynamics, or when a parameter-dependent mass matrix is too large to invert symbolically.
        """
        return self._explicit_dynamics()

    @property
    def theta_probe(self) -> np.ndarray:
        """The centre of the parameter box of ``domain``: where shapes are probed."""
        return self._theta_probe()

    def _explicit_dynamics(self):
        if self.dynamics is None:
            raise AssumptionA6Error(f"{self.name}: the standard LRE (A6) is derived from the dynamics; give dynamics=")
        if self.mass_matrix is None:
            return self.dynamics
        M = self.mass_matrix
        if not (set().union(*[e.free_symbols for e in M]) & set(self.params)) or self.n <= 4:
            Minv = M.inv(method="ADJ") if self.n <= 4 else M.inv()
            return (Minv * self.dynamics)
        raise AssumptionA6Error(
            f"{self.name}: assumption A6 fails: the mass matrix depends on the parameters, so f = M^-1 r involves "
            "1/det M(x, theta), which mixes states and parameters (no linear C(theta) exists); use the PBEP")

    def standard_parameterisation(self, C=None) -> StandardParameterisation:
        """Derive A6 (eq. (linparsys)) from the dynamics: ``f = w_f C + b_f``, ``g_ij = phi_g_ij^T C + b_g_ij``.

        Parameters
        ----------
        C : sequence of parameter expressions, optional
            Fix ``Theta = C(theta)`` (order and choice); derived (minimal) otherwise.

        Raises
        ------
        AssumptionA6Error
            When an entry of ``f`` or ``g`` is not separable, or ``n_w < q``.
        """
        r = self._explicit_dynamics()
        zero = {u: 0 for u in self.ports}
        f = list(r.xreplace(zero))
        g = r.jacobian(self.ports)
        entries = f + [g[i, j] for i in range(self.n) for j in range(self.n_p)]
        names = [f"f[{i}]" for i in range(self.n)] + [f"g[{i}, {j}]" for i in range(self.n) for j in range(self.n_p)]
        sampler = self._sampler(404)
        try:
            cols, b, _ = separate(entries, params=self.params, signals=self.states, names=names, sampler=sampler,
                                  what="A6")
        except SeparationError as exc:
            raise AssumptionA6Error(
                f"{self.name}: assumption A6 (eq. (linparsys)) fails, so the standard LRE of Proposition 2 does not "
                f"exist for this model: {exc}. The PBEP (model.pbep) needs only A3") from None
        if C is not None:
            given = [self._given_entry("", c) for c in _as_list("C", C)]
            phis, b = fit_to_given(cols, b, given, params=self.params, sampler=sampler, term="f, g",
                                   allow_unused=False)
            Cm = sp.Matrix(given)
        else:
            phis = [c.phi for c in cols]
            Cm = _matrix([c.g for c in cols])
        n_w = Cm.rows
        if n_w < self.q:
            absent = [str(s) for s in self.params if not any(s in c.free_symbols for c in Cm)]
            raise AssumptionA6Error(f"{self.name}: A6 gives only n_w = {n_w} parameter function(s) C = {list(Cm)} for "
                                    f"q = {self.q} parameters (absent from f and g: {absent}); Proposition 2 needs "
                                    "n_w >= q")
        n, n_p = self.n, self.n_p
        w_f = sp.Matrix(n, n_w, lambda i, k: phis[k][i])
        b_f = sp.Matrix(b[:n])
        phi_g = [sp.Matrix(n, n_p, lambda i, j: phis[k][n + i * n_p + j]) for k in range(n_w)]
        B_g = sp.Matrix(n, n_p, lambda i, j: b[n + i * n_p + j])
        self._standard = StandardParameterisation(w_f, b_f, phi_g, B_g, Cm)
        return self._standard

    def standard_lre(self, filter, C=None):
        """The standard LRE of Proposition 2 (eqs. (dynexts), (The)) as a core :class:`~powerbalance.StandardLRE`.

        Raises :class:`AssumptionA6Error` with the reason when A6 fails.
        """
        from ..regression import StandardLRE

        sp6 = self.standard_parameterisation(C)
        n, n_p, n_w = self.n, self.n_p, sp6.n_w
        x = self._args("x")
        tag = f"_{abs(hash(tuple(sp6.C))) % 10**8}"
        w_f = self._compile("w_f" + tag, sp6.w_f, x, shape=(n, n_w))
        b_f = None if all(e == 0 for e in sp6.b_f) else self._compile("b_f" + tag, list(sp6.b_f), x, shape=(n,))
        pg = [[[sp6.phi_g[k][i, j] for k in range(n_w)] for j in range(n_p)] for i in range(n)]
        phi_g = None if all(e == 0 for M in sp6.phi_g for e in M) else self._compile(
            "phi_g" + tag, pg, x, shape=(n, n_p, n_w))
        B_g = None if all(e == 0 for e in sp6.B_g) else self._compile("B_g" + tag, sp6.B_g, x, shape=(n, n_p))
        C_fn = self._compile("C" + tag, list(sp6.C), self._args("theta"), shape=(n_w,))
        return StandardLRE(w_f=w_f, b_f=b_f, phi_g=phi_g, B_g=B_g, C=C_fn, n=n, n_p=n_p, n_w=n_w, q=self.q,
                           filter=filter, theta=self._theta_probe())

    # ---------------------------------------------------------- remark P9
    def promote_sources(self, *sources, domain=None, G=None, name=None) -> "DissipativeModel":
        """Remark P9: treat unknown *constant* sources as parameters; returns a new model.

        The sources are removed from the ports ``u_p`` (their outputs too) and
        appended to ``params``; the supply ``s = s_k + s_u^T E`` then has ``E`` in
        its parameter functions.

        Parameters
        ----------
        *sources : Symbol       sources of this model to promote
        domain : dict, optional sampling box of the new parameters (default (0.5, 2))
        G : optional            ``G`` override for the new model
        """
        for s in sources:
            if s not in self.sources:
                raise ModelDefinitionError(f"promote_sources: {s} is not a source of this model (sources: "
                                           f"{self.sources})")
        keep = [k for k, u in enumerate(self.ports) if u not in sources]
        supply = self.supply
        outputs = None
        if self.outputs is not None:
            if self.output_symbols:
                gone = {self.output_symbols[k]: self.outputs[k] for k in range(self.n_p) if k not in keep}
                supply = supply.xreplace(gone)
                outputs = {self.output_symbols[k]: self.outputs[k] for k in keep}
            else:
                outputs = [self.outputs[k] for k in keep]
        dom = {k: v for k, v in self.domain.items() if k not in sources}
        dom.update(domain or {})
        return DissipativeModel(
            states=self.states, controls=self.controls, sources=[s for s in self.sources if s not in sources],
            params=self.params + list(sources), storage=self.storage, dissipation=self.dissipation, supply=supply,
            dynamics=None if self.dynamics is None else list(self.dynamics), outputs=outputs, G=G,
            mass_matrix=self.mass_matrix, costate=None if self._costate is None else list(self._costate),
            domain=dom, numba=self._numba, seed=self._seed, name=name or f"{self.name} (P9: {list(sources)} unknown)")

    def __repr__(self) -> str:
        return (f"DissipativeModel({self.name!r}: n={self.n}, m={self.m}, n_p={self.n_p}, q={self.q}, "
                f"p={self.separation.p}, G={list(self.separation.G)})")


def _as_list(name, v):
    if isinstance(v, sp.MatrixBase):
        return list(v)
    if isinstance(v, (list, tuple)):
        return list(v)
    if isinstance(v, np.ndarray):
        return list(v.ravel())
    raise TypeError(f"{name}: expected a sequence or sympy Matrix, got {type(v).__name__}")


def _all_identity(M, sampler):
    for e in M:
        ok, how, res = is_identity(e, sampler)
        if not ok:
            return False, how, res
    return True, "symbolic", 0.0
