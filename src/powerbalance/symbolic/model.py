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

The derivations are delegated: the checks of the input (:mod:`.declarations`)
and of A2 (:mod:`.checks`), the separations (:mod:`.terms`, into the forms of
:mod:`.forms`) and A6 (:mod:`.standard`). All numeric functions are generated
once (:mod:`.codegen`, CSE + numba).
"""

from __future__ import annotations

import warnings

import numpy as np
import sympy as sp

from .._validation import reject_unknown
from .checks import check_input_affine, check_nonnegative, verify_power_balance
from .codegen import compile_function
from .declarations import _as_list, _check_symbols, _constants, _expr, _symbols
from .errors import AssumptionA6Error, DissipativityWarning, ModelDefinitionError, PowerBalanceError
from .forms import CombinedSeparation, Separation, StandardParameterisation
from .separation import Sampler
from .standard import derive_standard, solved_dynamics
from .terms import check_separation, separate_combined, separate_terms
from .values import rationalise, to_matrix

__all__ = ["DissipativeModel", "Separation", "CombinedSeparation", "StandardParameterisation",
           "PowerBalanceError", "AssumptionA6Error", "DissipativityWarning", "ModelDefinitionError"]

DEFAULT_PARAM_BOX = (0.5, 2.0)
DEFAULT_SIGNAL_BOX = (-2.0, 2.0)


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
            return rationalise(_expr(name_, value).xreplace(consts))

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
        _check_symbols("storage", self.storage, X | TH, U | Y, "S(x, theta) of A2 depends on the state and "
                            "the parameters only")
        _check_symbols("dissipation", self.dissipation, X | TH, U | Y, "d(x, theta) of A2 depends on the "
                            "state and the parameters only (use the combined form of P10 via supply if needed)")
        _check_symbols("supply", self.supply, X | U | TH | Y, set(), "")
        if self.outputs is not None:
            for k, e in enumerate(self.outputs):
                _check_symbols(f"outputs[{k}]", e, X | U | TH, Y, "outputs are functions of x, u_p, theta")
        self.mass_matrix = None
        self.dynamics = None
        if dynamics is not None:
            dyn = [prep(f"dynamics[{k}]", v) for k, v in enumerate(_as_list("dynamics", dynamics))]
            if len(dyn) != self.n:
                raise ModelDefinitionError(f"dynamics: expected {self.n} expression(s), one per state "
                                           f"{self.states}, got {len(dyn)}")
            for k, e in enumerate(dyn):
                _check_symbols(f"dynamics[{k}]", e, X | U | TH, Y, "x' = f(x, theta) + g(x, theta) u_p")
            self.dynamics = sp.Matrix(dyn)
            if mass_matrix is not None:
                M = rationalise(to_matrix("mass_matrix", mass_matrix).xreplace(consts))
                if M.shape != (self.n, self.n):
                    raise ModelDefinitionError(f"mass_matrix: expected shape ({self.n}, {self.n}), got {M.shape}")
                for e in M:
                    _check_symbols("mass_matrix", e, X | TH, U | Y, "M(x, theta)")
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
        self.separation = separate_terms(self)
        self.verification = {"power_balance": "not checked (no dynamics)"}
        if self.dynamics is not None:
            check_input_affine(self)
            self.verification["power_balance"] = (verify_power_balance(self) if verify
                                                  else "not checked (verify=False)")
        check_nonnegative(self)
        #: names of the parameters in no entry of G (a gyrator or transformer constant cancels in the balance)
        self.unseparated = tuple(str(s) for s in self.params
                                 if not any(s in g.free_symbols for g in self.separation.G))
        missing = list(self.unseparated)
        if missing:
            warnings.warn(f"{self.name}: parameter(s) {missing} do not enter the power balance (e.g. a gyrator "
                          "or transformer constant cancels in it): they cannot be estimated from the PBEP",
                          UserWarning, stacklevel=2)

    # ---------------------------------------------------- sampling, separation
    def _sampler(self, offset: int = 0) -> Sampler:
        return Sampler(self.domain, self._seed + offset)

    def _signals(self, kind: str):
        if kind == "x":
            return self.states
        return self.states + self.ports + self.output_symbols

    @property
    def combined(self) -> CombinedSeparation:
        """Remark P10: ``s - d`` parameterised at once (derived on first access)."""
        if self._combined is None:
            self._combined = separate_combined(self)
            check_separation(self, self._combined)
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
        exprs = [rationalise(_expr(f"beta[{k}]", e).xreplace(self.constants)) for k, e in
                 enumerate(_as_list("beta", beta))]
        if len(exprs) != self.m:
            raise ModelDefinitionError(f"beta: expected {self.m} expression(s), one per control, got {len(exprs)}")
        tt = t if t is not None else sp.Dummy("t")
        allowed = set(self.states) | set(self.params) | {tt}
        for k, e in enumerate(exprs):
            _check_symbols(f"beta[{k}]", e, allowed, set(self.ports), "beta(x, theta, t) of A5")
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
        return Plant(ff, gg, h=hh, j=jj, n=self.n, m=self.m, q=self.q, n_p=self.n_p, theta=self._theta_probe(),
                     state_names=[str(s) for s in self.states], param_names=[str(s) for s in self.params],
                     port_names=[str(s) for s in self.ports])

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
        return solved_dynamics(self)

    @property
    def theta_probe(self) -> np.ndarray:
        """The centre of the parameter box of ``domain``: where shapes are probed."""
        return self._theta_probe()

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
        self._standard = derive_standard(self, C)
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
