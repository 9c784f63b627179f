"""What a sweep varies: :class:`SweepSpec`, its axes, and the layout of the points (dimensions, coordinates).

A specification is a mapping (a Python dict or a TOML file) with

* the run: ``example = "circuit" | "ph"`` (the run is
  ``powerbalance.examples.<name>.simulate(estimator, **point)``) or ``run = callable``
  (Python only: ``run(**point)`` returns a :class:`~powerbalance.SimulationResult`
  or a dict of scalar outcomes);
* ``[axes]``: what varies, one entry per argument of the run::

      theta0 = { grid = [[0.0, 3.0, 11], [0.0, 3.0, 11]] }   # one dimension per component: theta0_0, theta0_1
      gamma = { grid = [1.0, 100.0, 5], log = true }          # a scalar grid (geometric with log = true)
      x0 = { values = [[0.0, 0.0], [10.0, 5.0]] }             # explicit values (a bare list works too)
      estimator = ["gd", "lsd"]                               # estimator kind as an axis
      theta0 = { uniform = [[0.0, 3.0], [0.0, 3.0]], n = 50, seed = 1 }   # random draws (also normal, loguniform)
      snr_db = [60.0, 40.0]                                   # examples: measurement noise level ...
      noise_seed = [1, 2, 3]                                  # ... and seed

* ``zip``: groups of axes that vary together instead of being crossed,
  ``zip = [["x0", "theta0"]]`` (dimension ``x0_theta0``) or ``zip = { trial = ["x0", "theta0"] }``;
  the members must have the same length and be one-dimensional (values, random draws, scalar grids);
* ``[params]``: fixed arguments of the run (gains, ``x0``, ...);
* settings: ``estimator`` (``"gd"``), ``t_final``, ``engine`` (``"auto"``, ``"fast"``, ``"scipy"``),
  ``tol`` (0.01), ``seed`` (0), ``n_points`` (401), ``rtol`` / ``atol`` (scipy: 1e-7 / 1e-10),
  ``snr_db`` / ``noise_seed`` / ``noise_rate`` (fixed noise), ``name``.

Axes are crossed in the order they are given; the points are numbered in C order over
the dimensions. Every value is computed here, in the process that builds the
specification, so a point is the same whichever executor runs it. Random draws
without their own ``seed`` use one derived from the specification's ``seed`` and
the axis name.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["SweepSpec", "SpecError", "Layout", "as_spec", "point_seed", "EXAMPLE_SETTINGS", "NOISE_AXES"]

#: Top-level keys of a specification besides ``axes``, ``zip``, ``params`` and the run.
EXAMPLE_SETTINGS = ("estimator", "t_final", "engine", "n_points", "rtol", "atol", "snr_db", "noise_seed", "noise_rate")
#: Axis names the example runs understand on top of :meth:`Example.simulate`'s arguments and the gains.
NOISE_AXES = ("snr_db", "noise_seed", "noise_rate")
_KEYS = ("example", "run", "axes", "zip", "params", "tol", "seed", "name", *EXAMPLE_SETTINGS)
_RANDOM = ("uniform", "normal", "loguniform")
ENGINES = ("auto", "fast", "scipy")


class SpecError(ValueError):
    """A bad sweep specification; the message names the key at fault."""


def point_seed(seed: int, index: int) -> int:
    """The seed of point ``index`` (noise realisation, ``seed`` of a run function): from the spec's seed and index."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def _number(where: str, v, *, integer=False, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise SpecError(f"{where}: expected a number, got {v!r}")
    if integer and (not float(v).is_integer()):
        raise SpecError(f"{where}: expected an integer, got {v!r}")
    if not math.isfinite(float(v)):
        raise SpecError(f"{where}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise SpecError(f"{where}: expected a number > 0, got {v!r}")
    return int(v) if integer else float(v)


@dataclass
class _Axis:
    """One parsed axis: its values per dimension (a vector grid spans one dimension per component)."""

    name: str
    kind: str                       # "grid" | "values" | "random"
    vector: bool                    # values are vectors (a grid: one dim per component)
    values: list                    # grid: list of 1-D arrays per component (or [array] scalar); else list of values

    @property
    def length(self) -> int:
        return len(self.values[0]) if self.kind == "grid" else len(self.values)

    def one_dimensional(self) -> bool:
        return not (self.kind == "grid" and self.vector)


def _grid_component(where: str, g, log: bool) -> np.ndarray:
    if not isinstance(g, (list, tuple)) or len(g) != 3:
        raise SpecError(f"{where}: expected [lo, hi, n], got {g!r}")
    lo, hi = _number(f"{where} lo", g[0]), _number(f"{where} hi", g[1])
    n = _number(f"{where} n", g[2], integer=True, positive=True)
    if log:
        if lo <= 0 or hi <= 0:
            raise SpecError(f"{where}: a log grid needs lo, hi > 0, got {g!r}")
        return np.round(np.geomspace(lo, hi, n), 12) if n > 1 else np.array([lo])
    return np.round(np.linspace(lo, hi, n), 12) if n > 1 else np.array([lo])


def _scalar_or_vector(where: str, items: list):
    """Check a list of values: all numbers, all strings, all bools, or all vectors of one length."""
    if not items:
        raise SpecError(f"{where}: expected at least one value")
    if all(isinstance(v, str) for v in items):
        return False
    if all(isinstance(v, (bool, np.bool_)) for v in items):
        return False
    if all(isinstance(v, (list, tuple, np.ndarray)) for v in items):
        lens = {len(v) for v in items}
        if len(lens) != 1:
            raise SpecError(f"{where}: vectors of different lengths {sorted(lens)}")
        for v in items:
            for c in v:
                _number(where, c)
        return True
    for v in items:
        _number(where, v)
    return False


def _parse_axis(name: str, raw, seed: int) -> _Axis:
    where = f"axes.{name}"
    if isinstance(raw, (list, tuple)):
        raw = {"values": list(raw)}
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: expected a table {{grid = ...}}, {{values = ...}}, {{uniform = ..., n = ...}} or "
                        f"a list of values, got {raw!r}")
    kinds = [k for k in ("grid", "values", *_RANDOM) if k in raw]
    if len(kinds) != 1:
        raise SpecError(f"{where}: expected exactly one of grid, values, {', '.join(_RANDOM)}; got keys {sorted(raw)}")
    kind = kinds[0]
    allowed = {"grid": {"grid", "log"}, "values": {"values"}}.get(kind, {kind, "n", "seed"})
    extra = sorted(set(raw) - allowed)
    if extra:
        raise SpecError(f"{where}: unknown key(s) {extra} for a {kind} axis (allowed: {sorted(allowed)})")
    if kind == "grid":
        g = raw["grid"]
        log = raw.get("log", False)
        if not isinstance(log, bool):
            raise SpecError(f"{where}.log: expected true or false, got {log!r}")
        if isinstance(g, (list, tuple)) and g and all(isinstance(c, (list, tuple)) for c in g):
            comps = [_grid_component(f"{where}.grid[{i}]", c, log) for i, c in enumerate(g)]
            return _Axis(name, "grid", True, comps)
        return _Axis(name, "grid", False, [_grid_component(f"{where}.grid", g, log)])
    if kind == "values":
        vals = raw["values"]
        if not isinstance(vals, (list, tuple)):
            raise SpecError(f"{where}.values: expected a list, got {vals!r}")
        vector = _scalar_or_vector(f"{where}.values", list(vals))
        vals = [np.asarray(v, dtype=float) if vector else _plain(v) for v in vals]
        if not vector:
            seen = set()
            for v in vals:
                if v in seen:
                    raise SpecError(f"{where}.values: {v!r} appears twice (each point must differ)")
                seen.add(v)
        return _Axis(name, "values", vector, vals)
    # random draws
    n = _number(f"{where}.n", raw.get("n"), integer=True, positive=True) if "n" in raw else None
    if n is None:
        raise SpecError(f"{where}: a {kind} axis needs n (the number of draws)")
    s = raw.get("seed")
    if s is not None:
        s = _number(f"{where}.seed", s, integer=True)
        if s < 0:
            raise SpecError(f"{where}.seed: expected an integer >= 0, got {s}")
    box = raw[kind]
    vector = isinstance(box, (list, tuple)) and bool(box) and all(isinstance(c, (list, tuple)) for c in box)
    comps = box if vector else [box]
    lo, hi = [], []
    for i, c in enumerate(comps):
        w = f"{where}.{kind}" + (f"[{i}]" if vector else "")
        if not isinstance(c, (list, tuple)) or len(c) != 2:
            raise SpecError(f"{w}: expected [{'mean, sd' if kind == 'normal' else 'lo, hi'}], got {c!r}")
        a, b = _number(w, c[0]), _number(w, c[1])
        if kind == "loguniform" and (a <= 0 or b <= 0):
            raise SpecError(f"{w}: loguniform needs lo, hi > 0, got {c!r}")
        if kind == "normal" and b < 0:
            raise SpecError(f"{w}: the standard deviation must be >= 0, got {b!r}")
        lo.append(a)
        hi.append(b)
    rng = np.random.default_rng([int(seed), zlib.crc32(name.encode())] if s is None else int(s))
    lo, hi = np.array(lo), np.array(hi)
    if kind == "uniform":
        draws = rng.uniform(lo, hi, size=(n, lo.size))
    elif kind == "normal":
        draws = rng.normal(lo, hi, size=(n, lo.size))
    else:
        draws = np.exp(rng.uniform(np.log(lo), np.log(hi), size=(n, lo.size)))
    if vector:
        return _Axis(name, "random", True, [d.copy() for d in draws])
    vals = [float(v) for v in draws[:, 0]]
    if len(set(vals)) != len(vals):
        raise SpecError(f"{where}: the draws repeat a value (a zero-width range?); give a range of values")
    return _Axis(name, "random", False, vals)


def _plain(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


@dataclass
class Layout:
    """The points of a sweep: dimensions (name, size), coordinates, and how a point index becomes arguments.

    ``coords`` maps a coordinate name to ``(dims, values)``; every dimension has a
    coordinate of its own name. ``entries[d][k]`` lists the ``(axis, component, value)``
    set by index ``k`` along dimension ``d`` (``component`` None for a whole value).
    """

    dims: list
    coords: dict
    entries: list
    vector_len: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple:
        return tuple(size for _, size in self.dims)

    @property
    def n_runs(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) if self.dims else 1

    def point(self, index: int) -> dict:
        """The axis values of point ``index`` (C order over the dimensions): scalars, strings or float vectors."""
        ks = np.unravel_index(int(index), self.shape) if self.dims else ()
        out, comps = {}, {}
        for d, k in enumerate(ks):
            for axis, comp, value in self.entries[d][int(k)]:
                if comp is None:
                    out[axis] = value.copy() if isinstance(value, np.ndarray) else value
                else:
                    comps.setdefault(axis, {})[comp] = value
        for axis, parts in comps.items():
            out[axis] = np.array([parts[i] for i in range(self.vector_len[axis])], dtype=float)
        return out

    def to_json(self) -> dict:
        return {"dims": [[n, s] for n, s in self.dims],
                "coords": {k: {"dims": list(d), "values": np.asarray(v).tolist()} for k, (d, v) in self.coords.items()}}


def _layout(axes: dict, zips: dict) -> Layout:
    member_of = {}
    for group, names in zips.items():
        for n in names:
            if n in member_of:
                raise SpecError(f"zip: axis {n!r} is in two groups ({member_of[n]!r} and {group!r})")
            member_of[n] = group
    dims, entries, vector_len = [], [], {}
    coords = _Coords()
    placed = set()
    for name, ax in axes.items():
        if name in member_of:
            group = member_of[name]
            if group in placed:
                continue
            placed.add(group)
            members = [axes[m] for m in zips[group]]
            lengths = {m.name: m.length for m in members}
            if len(set(lengths.values())) != 1:
                raise SpecError(f"zip {group!r}: zipped axes must have the same length, got "
                                + ", ".join(f"{k}: {v}" for k, v in lengths.items()))
            n = members[0].length
            dims.append((group, n))
            coords[group] = ((group,), np.arange(n))
            ent = [[] for _ in range(n)]
            for m in members:
                vals = _one_dim_values(m)
                if m.vector:
                    V = np.array(vals, dtype=float)
                    for i in range(V.shape[1]):
                        coords[f"{m.name}_{i}"] = ((group,), V[:, i])
                else:
                    coords[m.name] = ((group,), np.asarray(vals))
                for k, v in enumerate(vals):
                    ent[k].append((m.name, None, v))
            entries.append(ent)
            continue
        if ax.kind == "grid" and ax.vector:
            vector_len[name] = len(ax.values)
            for i, comp in enumerate(ax.values):
                d = f"{name}_{i}"
                dims.append((d, comp.size))
                coords[d] = ((d,), comp)
                entries.append([[(name, i, float(v))] for v in comp])
            continue
        vals = _one_dim_values(ax)
        dims.append((name, len(vals)))
        if ax.vector:
            V = np.array(vals, dtype=float)
            coords[name] = ((name,), np.arange(len(vals)))
            for i in range(V.shape[1]):
                coords[f"{name}_{i}"] = ((name,), V[:, i])
        else:
            coords[name] = ((name,), np.asarray(vals))
        entries.append([[(name, None, v)] for v in vals])
    return Layout(dims, dict(coords), entries, vector_len)


class _Coords(dict):
    """Coordinates by name; a second one of the same name (``x0_0`` of a vector axis and an axis ``x0_0``) is an error."""

    def __setitem__(self, name, value):
        if name in self:
            raise SpecError(f"axes: two coordinates are named {name!r} (a vector axis names its components "
                            f"<axis>_0, <axis>_1, ...; a zip group names its dimension); rename an axis or the group")
        super().__setitem__(name, value)


def _one_dim_values(ax: _Axis) -> list:
    if ax.kind == "grid":
        if ax.vector:
            raise SpecError(f"zip: axis {ax.name!r} is a grid over {len(ax.values)} components (several "
                            f"dimensions) and cannot be zipped; give it as values or random draws")
        return [float(v) for v in ax.values[0]]
    return list(ax.values)


def _normalise(v):
    """A JSON-able, canonical copy of a spec value (for the spec key and spec.json)."""
    if isinstance(v, dict):
        return {str(k): _normalise(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_normalise(x) for x in v]
    if callable(v):
        return f"{getattr(v, '__module__', '?')}:{getattr(v, '__qualname__', repr(v))}"
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else repr(f)
    return _plain(v)


@dataclass
class SweepSpec:
    """A study: the run, the axes it varies and its settings (see the module docstring for every key)."""

    axes: dict
    example: str | None = None
    run: Callable | None = None
    zip: object = ()
    params: dict = field(default_factory=dict)
    estimator: str = "gd"
    t_final: float | None = None
    engine: str = "auto"
    tol: float = 0.01
    seed: int = 0
    n_points: int = 401
    rtol: float = 1e-7
    atol: float = 1e-10
    snr_db: float | None = None
    noise_seed: int | None = None
    noise_rate: float = 50.0
    name: str = ""

    def __post_init__(self):
        if (self.example is None) == (self.run is None):
            raise SpecError("example / run: give exactly one: example = \"circuit\" | \"ph\", or run = a callable")
        if self.run is not None and not callable(self.run):
            raise SpecError(f"run: expected a callable run(**point), got {self.run!r}")
        if self.example is not None:
            from ..examples import EXAMPLES

            if self.example not in EXAMPLES:
                raise SpecError(f"example: expected one of {sorted(EXAMPLES)}, got {self.example!r}")
        if not isinstance(self.axes, dict):
            raise SpecError(f"axes: expected a table of axes, got {self.axes!r}")
        if not isinstance(self.params, dict):
            raise SpecError(f"params: expected a table of fixed arguments, got {self.params!r}")
        self.tol = _number("tol", self.tol, positive=True)
        self.seed = _number("seed", self.seed, integer=True)
        if self.seed < 0:
            raise SpecError(f"seed: expected an integer >= 0, got {self.seed}")
        self.n_points = _number("n_points", self.n_points, integer=True, positive=True)
        if self.n_points < 2:
            raise SpecError(f"n_points: expected an integer >= 2, got {self.n_points}")
        self.rtol = _number("rtol", self.rtol, positive=True)
        self.atol = _number("atol", self.atol, positive=True)
        self.noise_rate = _number("noise_rate", self.noise_rate, positive=True)
        if self.t_final is not None:
            self.t_final = _number("t_final", self.t_final, positive=True)
        if self.snr_db is not None:
            self.snr_db = _number("snr_db", self.snr_db)
        if self.noise_seed is not None:
            self.noise_seed = _number("noise_seed", self.noise_seed, integer=True)
        if self.engine not in ENGINES:
            raise SpecError(f"engine: expected one of {ENGINES}, got {self.engine!r}")
        if not isinstance(self.name, str):
            raise SpecError(f"name: expected a string, got {self.name!r}")
        if self.example is not None:
            from ..examples._common import ESTIMATORS

            if self.estimator not in ESTIMATORS:
                raise SpecError(f"estimator: expected one of {ESTIMATORS}, got {self.estimator!r}")
        zips = self.zip
        if isinstance(zips, (list, tuple)):
            if zips and all(isinstance(z, str) for z in zips):
                zips = [zips]
            groups = {}
            for z in zips:
                if not isinstance(z, (list, tuple)) or len(z) < 2 or not all(isinstance(n, str) for n in z):
                    raise SpecError(f"zip: expected groups of at least two axis names, got {z!r}")
                groups["_".join(z)] = list(z)
            zips = groups
        elif isinstance(zips, dict):
            for g, z in zips.items():
                if not isinstance(z, (list, tuple)) or len(z) < 2 or not all(isinstance(n, str) for n in z):
                    raise SpecError(f"zip.{g}: expected at least two axis names, got {z!r}")
            zips = {str(g): list(z) for g, z in zips.items()}
        else:
            raise SpecError(f"zip: expected a list of groups of axis names or a table name = [axes], got {zips!r}")
        for g, z in zips.items():
            for n in z:
                if n not in self.axes:
                    raise SpecError(f"zip {g!r}: {n!r} is not an axis (axes: {sorted(self.axes)})")
        self._zips = zips
        self._check_names()
        parsed = {str(n): _parse_axis(str(n), raw, self.seed) for n, raw in self.axes.items()}
        self._layout = _layout(parsed, zips)

    def _check_names(self):
        both = sorted(set(self.axes) & set(self.params))
        if both:
            raise SpecError(f"params: {both} are also axes; give each argument either as an axis or fixed")
        if self.example is not None:
            from .runs import example_arguments

            known = example_arguments(self.example)
            for where, names in (("axes", self.axes), ("params", self.params)):
                bad = [n for n in names if n not in known]
                if bad:
                    raise SpecError(f"{where}: unknown axis {bad[0]!r} for example {self.example!r} (expected "
                                    f"arguments of its simulate, estimator gains or noise: "
                                    f"{', '.join(sorted(known))})")
            clash = [n for n in EXAMPLE_SETTINGS if n in self.params]
            if clash:
                raise SpecError(f"params: {clash[0]!r} is a setting of the spec; give it at the top level or as an axis")
        else:
            from .runs import callable_arguments

            accepted, required, var_kw = callable_arguments(self.run)
            given = set(self.axes) | set(self.params)
            if not var_kw:
                bad = [n for n in list(self.axes) + list(self.params) if n not in accepted]
                if bad:
                    raise SpecError(f"axes: unknown axis {bad[0]!r}: the run function "
                                    f"{_normalise(self.run)} takes {sorted(accepted)}")
            missing = [n for n in required if n not in given and n != "seed"]
            if missing:
                raise SpecError(f"params: the run function's argument {missing[0]!r} has no value; "
                                f"give it as an axis or in params")

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def n_runs(self) -> int:
        return self._layout.n_runs

    def point(self, index: int) -> dict:
        """The run's arguments at point ``index``: fixed ``params`` and the axis values."""
        p = {k: (np.asarray(v, dtype=float) if isinstance(v, (list, tuple)) else v) for k, v in self.params.items()}
        p.update(self._layout.point(index))
        return p

    def to_dict(self) -> dict:
        """The specification as JSON-able data (the run function by ``module:qualname``)."""
        d = {"example": self.example, "run": self.run, "axes": self.axes, "zip": self._zips, "params": self.params,
             "tol": self.tol, "seed": self.seed, "name": self.name}
        if self.example is not None:
            d.update(estimator=self.estimator, t_final=self.t_final, engine=self.engine, n_points=self.n_points,
                     rtol=self.rtol, atol=self.atol, snr_db=self.snr_db, noise_seed=self.noise_seed,
                     noise_rate=self.noise_rate)
        return _normalise({k: v for k, v in d.items() if v is not None})

    @property
    def key(self) -> str:
        """A digest of :meth:`to_dict` (without ``name``): two specs with the same key give the same results."""
        d = dict(self.to_dict())
        d.pop("name", None)
        text = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "spec") -> "SweepSpec":
        if not isinstance(d, dict):
            raise SpecError(f"{where}: expected a table of settings, got {type(d).__name__}")
        bad = sorted(set(d) - set(_KEYS))
        if bad:
            if "model" in bad:
                raise SpecError("model: model files are not supported by sweep yet; give example = \"circuit\" | "
                                "\"ph\", or call powerbalance.sweep with run = a Python function")
            raise SpecError(f"unknown key {bad[0]!r} (expected {', '.join(_KEYS)})")
        if "axes" not in d:
            raise SpecError("axes: missing; a sweep needs at least one axis, e.g. [axes] theta0 = { grid = ... }")
        return cls(**d)

    @classmethod
    def from_toml(cls, path) -> "SweepSpec":
        """Read a TOML file (``tomllib``: data only, nothing is evaluated)."""
        import tomllib

        path = Path(path)
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            raise SpecError(f"{str(path)!r}: no such file") from None
        except OSError as exc:
            raise SpecError(f"{str(path)!r}: cannot read ({exc.strerror or exc})") from None
        try:
            data = tomllib.loads(text.decode())
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise SpecError(f"{str(path)!r}: not valid TOML ({exc})") from None
        if "run" in data:
            raise SpecError(f"{str(path)!r}: run: a run function is given from Python only "
                            f"(powerbalance.sweep({{'run': f, ...}})); use example = \"circuit\" | \"ph\"")
        return cls.from_dict(data, where=str(path))


def as_spec(spec) -> SweepSpec:
    """A :class:`SweepSpec` from a spec, a dict or the path of a TOML file."""
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, dict):
        return SweepSpec.from_dict(spec)
    if isinstance(spec, (str, Path)):
        return SweepSpec.from_toml(spec)
    raise SpecError(f"spec: expected a SweepSpec, a dict or a TOML file, got {type(spec).__name__}")
