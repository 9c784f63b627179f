"""A model file in a sweep: what the file gives, what the sweep configuration must add, and its checks.

A model file (:func:`powerbalance.load_model`) holds the plant and its power balance:
names of the states, inputs, sources and parameters, the storage, dissipation and supply,
the dynamics, bounds and constants. It holds no parameter *values*, no initial state, no
controller and no input signal, so a sweep configuration with ``model = "file.toml"``
(a path relative to the configuration file; from Python, to the working directory)
adds them:

``controller``   ``u = beta(x, theta, t)``: one expression per input (a string when there is
                 one), in the model's states, parameters, constants and ``t``; the loop is
                 closed with the estimate (certainty equivalence, Proposition 3). Or
``input``        ``u(t)``: one expression per input in ``t`` (and constants): an open-loop
                 experiment (the estimator runs, the input ignores it); scipy engine only.
``sources``      the values of the model's sources ``E`` (a list in the model's order or a
                 table by name); required when the model has sources.
``x_star``       optional set point of the controller (a list or table by state name),
                 for the tracking error of the results.

and as ``[params]`` or ``[axes]`` the run's arguments:

``theta``        the true parameter values (required): a list in the model's order, a table
                 by name (``theta = { m = 2.0, c = 0.5 }``), or one component at a time
                 (``theta.c = [0.1, 0.5]`` under ``[axes]``: dimension ``theta_c``);
``theta0``       the initial estimate (default: the centre of the sampling box of the model's
                 ``[bounds]``, the model's ``theta_probe``); ``x0`` (default 0); both also by
                 name or component;
``lam``          the filter ``F(p)`` (default 10: ``10/(p+10)``, or ``[num, den]``);
``T``, ``P``     the monotone combination of A4; default, when every parameter is an entry of
                 ``G(theta)``, the selection ``T G(theta) = theta`` and ``P = I`` (otherwise
                 required);
gains            of the estimator (``gamma``, ``gamma_g``, ``f0``, ``mu``, ``a``, ``scale``,
                 ``theta_g0``, ...; defaults :data:`DEFAULT_GAINS`, the circuit's), ``x_bound``,
                 the noise axes as for the examples.

The estimators are those on the PBEP: ``"gd"``, ``"lsd"``, ``"drem"``, ``"ngd"`` and
``"default"`` (LS+D). Vector components take the model's names in the Dataset:
``theta0 = { grid = [[...], [...]] }`` spans ``theta0_m`` and ``theta0_c``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .axes import AXIS_KINDS, SpecError, _number

__all__ = ["ModelSetup", "load_cached", "MODEL_KEYS", "VECTOR_ARGS", "MODEL_ESTIMATORS", "DEFAULT_GAINS",
           "DEFAULT_FILTER", "model_arguments"]

#: Top-level keys of a sweep configuration that only a model run takes.
MODEL_KEYS = ("controller", "input", "sources", "x_star")
#: Vector arguments of a model run and what names their components.
VECTOR_ARGS = {"theta": "params", "theta0": "params", "x0": "states"}
#: Estimators a model run builds on the PBEP ("default": LS+D).
MODEL_ESTIMATORS = ("gd", "lsd", "drem", "ngd", "default")
#: Gains used unless given (the circuit example's), with ``T``, ``P`` and ``theta0`` of the run.
DEFAULT_GAINS = {"gd": dict(gamma_g=100.0, gamma=50.0), "lsd": dict(f0=1e4, gamma=50.0),
                 "drem": dict(a=0.0, mu=1.0, gamma=50.0), "ngd": dict(gamma_g=1e4, mu=1.0, gamma=50.0)}
#: The filter ``F(p) = 10/(p+10)`` unless ``lam`` is given.
DEFAULT_FILTER = 10.0
_RUN_ARGS = ("theta", "theta0", "x0", "theta_g0", "lam", "x_bound", "method", "dt")
_NOT_GAINS = ("G", "G_jacobian", "theta0", "kwargs")

_CACHE: dict = {}


def _digest(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except FileNotFoundError:
        raise SpecError(f"model: {str(path)!r}: no such file") from None
    except OSError as exc:
        raise SpecError(f"model: {str(path)!r}: cannot read ({exc.strerror or exc})") from None


def load_cached(path, sha256: str | None = None):
    """The model of the file ``path`` (loaded once per process and content); SpecError naming ``model`` if bad.

    ``sha256``: the digest the file must still have (a worker checks it reads the file the spec was built on).
    """
    from ..modelfile import ModelFileError, load_model
    from ..symbolic.parse import ExpressionError

    path = Path(path)
    digest = _digest(path)
    if sha256 is not None and digest != sha256:
        raise SpecError(f"model: {str(path)!r} changed since the sweep was specified (sha256 {digest[:12]}, "
                        f"expected {sha256[:12]}); rebuild the specification")
    key = (str(path), digest)
    if key not in _CACHE:
        try:
            model = load_model(path)
        except (ModelFileError, ExpressionError, ValueError) as exc:   # also the model's own definition errors
            raise SpecError(f"model: {exc}") from None
        _CACHE[key] = model
    return _CACHE[key]


def model_arguments(params: list, states: list) -> set:
    """Names a model run takes: its arguments, every PBEP estimator's gains, components ``theta.<name>``, noise."""
    import inspect

    from .. import estimators as E
    from .spec import EXAMPLE_SETTINGS, NOISE_AXES

    names = set(_RUN_ARGS) | set(NOISE_AXES) | set(EXAMPLE_SETTINGS)
    for cls in (E.GDEstimator, E.LSDEstimator, E.DREMEstimator, E.NormalizedGDEstimator):
        names |= set(inspect.signature(cls).parameters) - set(_NOT_GAINS)
    for vec, role in VECTOR_ARGS.items():
        names |= {f"{vec}.{n}" for n in (params if role == "params" else states)}
    return names


def _selection(model) -> list | None:
    """``T`` with ``T G(theta) = theta`` when every parameter is an entry of ``G`` (else None)."""
    G = list(model.separation.G)
    T = []
    for s in model.params:
        hits = [i for i, g in enumerate(G) if g == s]
        if not hits:
            return None
        row = [0.0] * len(G)
        row[hits[0]] = 1.0
        T.append(row)
    return T


def _named_vector(where: str, value, names: list, what: str) -> list:
    """A list in ``names`` order from a list or a table by name; SpecError naming ``where``."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, dict):
        bad = [k for k in value if k not in names]
        if bad:
            raise SpecError(f"{where}: unknown {what} {bad[0]!r} (the model's {what}s: {', '.join(names)})")
        missing = [n for n in names if n not in value]
        if missing:
            raise SpecError(f"{where}: missing value(s) for {', '.join(map(repr, missing))} (a table needs every "
                            f"{what}: {', '.join(names)})")
        value = [value[n] for n in names]
    if isinstance(value, (int, float)) and not isinstance(value, bool) and len(names) == 1:
        value = [value]
    if not isinstance(value, (list, tuple)) or len(value) != len(names):
        raise SpecError(f"{where}: expected {len(names)} number(s), one per {what} ({', '.join(names)}), "
                        f"got {value!r}")
    return [_number(f"{where}[{i}]", v) for i, v in enumerate(value)]


def _expressions(where: str, value, m: int, inputs: list) -> list:
    if isinstance(value, (str, int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)) or len(value) != m:
        raise SpecError(f"{where}: expected {m} expression(s), one per input ({', '.join(inputs)}), got {value!r}")
    for i, e in enumerate(value):
        if isinstance(e, bool) or not isinstance(e, (str, int, float)):
            raise SpecError(f"{where}[{i}]: expected an expression (string) or a number, got {e!r}")
    return [e if isinstance(e, str) else repr(float(e)) for e in value]


@dataclass
class ModelSetup:
    """What a sweep needs to know of a model file, checked when the specification is built (picklable).

    Built by :meth:`from_spec`, which also rewrites the spec's axes and params: tables by
    name and dotted keys become component entries ``theta.<name>``.
    """

    path: str
    sha256: str
    name: str
    states: list
    params: list
    inputs: list
    sources: list
    T: list | None
    theta_probe: list
    controller: list | None
    input: list | None
    source_values: list | None
    x_star: list | None

    @property
    def labels(self) -> dict:
        """Component names of the vector arguments (the Dataset's ``theta0_<name>``, ...)."""
        return {v: list(self.params if r == "params" else self.states) for v, r in VECTOR_ARGS.items()}

    def names_of(self, vec: str) -> list:
        return self.params if VECTOR_ARGS[vec] == "params" else self.states

    # ------------------------------------------------------------------ building

    @classmethod
    def from_spec(cls, spec) -> ModelSetup:
        if not isinstance(spec.model, (str, Path)):
            raise SpecError(f"model: expected the path of a model file (TOML), got {spec.model!r}")
        path = Path(spec.model).expanduser()
        path = path if path.is_absolute() else (Path.cwd() / path)
        path = path.resolve()
        model = load_cached(path)
        if model.dynamics is None:
            raise SpecError(f"model: {str(path)!r} has no dynamics; a sweep simulates the plant x' = f + g u_p: "
                            f"add dynamics = [...] to the model file (one expression per state: "
                            f"{', '.join(map(str, model.states))})")
        states = [str(s) for s in model.states]
        params = [str(s) for s in model.params]
        inputs = [str(s) for s in model.controls]
        sources = [str(s) for s in model.sources]
        setup = cls(path=str(path), sha256=_digest(path), name=model.name, states=states, params=params,
                    inputs=inputs, sources=sources, T=_selection(model),
                    theta_probe=[float(v) for v in model.theta_probe], controller=None, input=None,
                    source_values=None, x_star=None)
        setup._loop(spec, model)
        spec.axes = setup._components("axes", spec.axes, axes=True)
        spec.params = setup._components("params", spec.params, axes=False)
        setup._check_arguments(spec)
        return setup

    def _loop(self, spec, model):
        if spec.controller is None and spec.input is None:
            raise SpecError(f"controller: missing: the model file {Path(self.path).name!r} holds the plant and its "
                            f"power balance, not a controller; give controller = [\"...\"] (u = beta(x, theta, t), "
                            f"one expression per input: {', '.join(self.inputs)}) for a closed-loop run, or "
                            f"input = [\"...\"] (u(t)) for an open-loop run")
        if spec.controller is not None and spec.input is not None:
            raise SpecError("controller / input: give one: controller (closed loop) or input (open loop), not both")
        from ..symbolic.parse import ExpressionError

        try:
            if spec.controller is not None:
                self.controller = _expressions("controller", spec.controller, len(self.inputs), self.inputs)
                parse_controller(model, self.controller)
            else:
                self.input = _expressions("input", spec.input, len(self.inputs), self.inputs)
                parse_input(model, self.input)
        except ExpressionError as exc:
            raise SpecError(f"{'controller' if spec.controller is not None else 'input'}: {exc}") from None
        if self.input is not None and spec.engine == "fast":
            raise SpecError("engine: 'fast' runs closed loops only; an open-loop input runs with engine 'scipy' "
                            "(or 'auto')")
        if self.sources:
            if spec.sources is None:
                raise SpecError(f"sources: missing: the model has sources ({', '.join(self.sources)}); give their "
                                f"values, sources = [...] or {{ {self.sources[0]} = ... }}")
            self.source_values = _named_vector("sources", spec.sources, self.sources, "source")
        elif spec.sources is not None:
            raise SpecError(f"sources: the model {self.name!r} has no sources; got {spec.sources!r}")
        if spec.x_star is not None:
            self.x_star = _named_vector("x_star", spec.x_star, self.states, "state")

    def _components(self, where: str, table: dict, *, axes: bool) -> dict:
        """Component entries ``theta.m``, also from a table of axes by name ``theta = { m = [...] }``; unknown
        names refused. (A fixed table by name, ``[params] theta = { m = 2.0, ... }``, is the whole vector.)"""
        out = {}
        for key, raw in table.items():
            key = str(key)
            base, dot, comp = key.partition(".")
            if dot:
                self._check_component(where, base, comp, key)
                out[key] = raw
            elif axes and key in VECTOR_ARGS and isinstance(raw, dict) and not set(raw) & set(AXIS_KINDS):
                for comp, v in raw.items():
                    self._check_component(where, key, str(comp), f"{key}.{comp}")
                    out[f"{key}.{comp}"] = v
            else:
                out[key] = raw
        return out

    def _check_component(self, where, base, comp, key):
        if base not in VECTOR_ARGS:
            raise SpecError(f"{where}: unknown axis {key!r}: only {', '.join(VECTOR_ARGS)} take components by name")
        names = self.names_of(base)
        if comp not in names:
            what = "parameter" if VECTOR_ARGS[base] == "params" else "state"
            raise SpecError(f"{where}: unknown {what} {comp!r} in {key!r} for model {self.name!r} (the model's "
                            f"{what}s: {', '.join(names)})")

    def _check_arguments(self, spec):
        from .spec import check_arguments

        check_arguments(spec, model_arguments(self.params, self.states), f"model {self.name!r}",
                        "theta, theta0, x0 (or their components theta.<name>, ...), lam, T, P, estimator gains, "
                        "x_bound or noise: see powerbalance.sweeps.modelspec")
        for vec in VECTOR_ARGS:
            fixed = spec.params.get(vec)
            rest = [n for n in self.names_of(vec) if not isinstance(fixed, dict) or n not in fixed]
            if isinstance(fixed, dict) and fixed and rest and all(f"{vec}.{n}" in spec.axes for n in rest):
                # [params.theta] c = 0.5 beside the axis "theta.k" (the rest): those components fixed
                for comp in fixed:
                    self._check_component(f"params.{vec}", vec, str(comp), f"{vec}.{comp}")
                del spec.params[vec]
                spec.params.update({f"{vec}.{comp}": v for comp, v in fixed.items()})
        given = set(spec.axes) | set(spec.params)
        for vec in VECTOR_ARGS:
            comps = [n for n in self.names_of(vec) if f"{vec}.{n}" in spec.axes]
            if vec in spec.axes and comps:
                raise SpecError(f"axes: {vec!r} and {vec}.{comps[0]} both set {vec}'s component {comps[0]!r}")
            if vec in spec.axes and any(f"{vec}.{c}" in spec.params for c in self.names_of(vec)):
                raise SpecError(f"params: a component of {vec!r} is fixed while the axis {vec!r} varies the whole "
                                f"vector; give it in the axis values")
            if vec in spec.params:
                spec.params[vec] = _named_vector(f"params.{vec}", spec.params[vec], self.names_of(vec),
                                                 "parameter" if VECTOR_ARGS[vec] == "params" else "state")
        missing = [n for n in self.params if "theta" not in given and f"theta.{n}" not in given]
        if missing:
            table = ", ".join(f"{p} = ..." for p in self.params)
            raise SpecError(f"theta: missing true value(s) of {', '.join(map(repr, missing))} (a model file holds no "
                            f"parameter values): give [params] theta = {{ {table} }}, or an axis theta / theta.<name>")
        if self.T is None and "T" not in given:
            raise SpecError(f"T: the model's G(theta) has no entry equal to each parameter ({', '.join(self.params)}), "
                            f"so there is no default T; give T (q x p) and P with T G(theta) monotone (A4, see "
                            f"powerbalance.check_monotone)")
        names = spec.axes.get("estimator", {"values": [spec.estimator]})
        vals = names.get("values", []) if isinstance(names, dict) else names
        for e in ([spec.estimator] + list(vals if isinstance(vals, (list, tuple)) else [])):
            if e not in MODEL_ESTIMATORS:
                raise SpecError(f"estimator: a model run builds one of {MODEL_ESTIMATORS} on the PBEP, got {e!r}")

    def check_parsed(self, parsed: dict) -> None:
        """A scalar axis for a vector argument of more than one component is an error."""
        for vec in VECTOR_ARGS:
            ax = parsed.get(vec)
            if ax is not None and not ax.vector and len(self.names_of(vec)) != 1:
                raise SpecError(f"axes.{vec}: expected vectors of {len(self.names_of(vec))} components "
                                f"({', '.join(self.names_of(vec))}), got numbers; vary one component with "
                                f"{vec}.<name>")

    def to_dict(self) -> dict:
        return {"path": self.path, "sha256": self.sha256, "controller": self.controller, "input": self.input,
                "sources": self.source_values, "x_star": self.x_star}


def _symbols(model, *, with_signals: bool):
    import sympy as sp

    syms = {str(s): s for s in model.constants}
    if with_signals:
        syms.update({str(s): s for s in [*model.states, *model.params]})
    if "t" in syms:
        raise SpecError(f"model: the model names a symbol 't', which the controller and input use for time; "
                        f"rename it in {model.name!r}")
    t = sp.Symbol("t", real=True)
    syms["t"] = t
    return syms, t


def parse_controller(model, exprs: list):
    """``beta(x, theta, t)`` parsed (AST whitelist, nothing evaluated); returns ``(expressions, t)``."""
    from ..symbolic.parse import parse_expression

    syms, t = _symbols(model, with_signals=True)
    return [parse_expression(e, syms, key=f"controller[{i}]") for i, e in enumerate(exprs)], t


def parse_input(model, exprs: list):
    """``u(t)`` parsed (in ``t`` and the constants only); returns ``(expressions, t)``."""
    from ..symbolic.parse import parse_expression

    syms, t = _symbols(model, with_signals=False)
    return [parse_expression(e, syms, key=f"input[{i}]") for i, e in enumerate(exprs)], t


def vector(setup: ModelSetup, vec: str, point: dict, default):
    """The vector argument ``vec`` of a point: the whole value (or ``default``), its components set by name."""
    names = setup.names_of(vec)
    whole = point.pop(vec, None)
    comps = {n: point.pop(f"{vec}.{n}") for n in names if f"{vec}.{n}" in point}
    if whole is None and default is None and len(comps) < len(names):
        raise ValueError(f"{vec}: no value for {', '.join(n for n in names if n not in comps)}")
    base = np.full(len(names), np.nan) if whole is None and default is None else (default if whole is None else whole)
    out = np.array(np.atleast_1d(base), dtype=float).copy()
    if out.shape != (len(names),):
        raise ValueError(f"{vec}: expected {len(names)} components ({', '.join(names)}), got shape {out.shape}")
    for i, n in enumerate(names):
        if n in comps:
            out[i] = float(comps[n])
    return out
