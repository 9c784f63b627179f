"""The axes of a sweep: parsing one axis (grid, values, random draws) and the layout of the points.

An axis is parsed into :class:`_Axis` (values per dimension, computed here, in the
process that builds the specification); :func:`layout` crosses or zips the axes into a
:class:`Layout`: dimensions, coordinates and how a point index becomes arguments.
A vector axis names its components ``<axis>_<label>``: the labels are ``0, 1, ...``
unless given (the model's parameter or state names for a model file's sweep); an
axis of one component of a vector argument, ``theta.k``, spans the dimension ``theta_k``.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SpecError", "Layout", "parse_axis", "layout", "dim_name", "RANDOM", "AXIS_KINDS"]

RANDOM = ("uniform", "normal", "loguniform")
#: Keys that make a table an axis (exactly one of them).
AXIS_KINDS = ("grid", "values", *RANDOM)


class SpecError(ValueError):
    """A bad sweep specification; the message names the key at fault."""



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


def _scalar_or_vector(where: str, items: list, allow_inf: bool = False):
    """Check a list of values: all numbers, all strings, all bools, or all vectors of one length (``allow_inf``:
    ``inf`` among the numbers, a noise-free level of ``snr_db``)."""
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
        if not (allow_inf and isinstance(v, float) and v == math.inf):
            _number(where, v)
    return False


def parse_axis(name: str, raw, seed: int) -> _Axis:
    """Parse the axis ``name`` (a table or a list of values); random draws use ``seed`` unless they give their own."""
    where = f"axes.{name}"
    if isinstance(raw, (list, tuple)):
        raw = {"values": list(raw)}
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: expected a table {{grid = ...}}, {{values = ...}}, {{uniform = ..., n = ...}} or "
                        f"a list of values, got {raw!r}")
    kinds = [k for k in ("grid", "values", *RANDOM) if k in raw]
    if len(kinds) != 1:
        raise SpecError(f"{where}: expected exactly one of grid, values, {', '.join(RANDOM)}; got keys {sorted(raw)}")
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
        vector = _scalar_or_vector(f"{where}.values", list(vals), allow_inf=name == "snr_db")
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


def dim_name(name: str) -> str:
    """The dimension (and coordinate) name of an axis: ``theta.k`` (one component of ``theta``) spans ``theta_k``."""
    return name.replace(".", "_")


def _label(labels: dict, name: str, i: int, size: int):
    own = labels.get(name)
    if own is None:
        return i
    if len(own) != size:
        raise SpecError(f"axes.{name}: expected vectors of {len(own)} components ({', '.join(own)}), got {size}")
    return own[i]


def layout(axes: dict, zips: dict, labels: dict | None = None) -> Layout:
    """Cross the parsed ``axes`` (in order), zipping the groups of ``zips``; ``labels`` names vector components."""
    labels = labels or {}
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
            gdim = dim_name(group)
            dims.append((gdim, n))
            coords[gdim] = ((gdim,), np.arange(n))
            ent = [[] for _ in range(n)]
            for m in members:
                vals = _one_dim_values(m)
                if m.vector:
                    V = np.array(vals, dtype=float)
                    for i in range(V.shape[1]):
                        coords[f"{dim_name(m.name)}_{_label(labels, m.name, i, V.shape[1])}"] = ((gdim,), V[:, i])
                else:
                    coords[dim_name(m.name)] = ((gdim,), np.asarray(vals))
                for k, v in enumerate(vals):
                    ent[k].append((m.name, None, v))
            entries.append(ent)
            continue
        if ax.kind == "grid" and ax.vector:
            vector_len[name] = len(ax.values)
            for i, comp in enumerate(ax.values):
                d = f"{dim_name(name)}_{_label(labels, name, i, len(ax.values))}"
                dims.append((d, comp.size))
                coords[d] = ((d,), comp)
                entries.append([[(name, i, float(v))] for v in comp])
            continue
        vals = _one_dim_values(ax)
        d = dim_name(name)
        dims.append((d, len(vals)))
        if ax.vector:
            V = np.array(vals, dtype=float)
            coords[d] = ((d,), np.arange(len(vals)))
            for i in range(V.shape[1]):
                coords[f"{d}_{_label(labels, name, i, V.shape[1])}"] = ((d,), V[:, i])
        else:
            coords[d] = ((d,), np.asarray(vals))
        entries.append([[(name, None, v)] for v in vals])
    return Layout(dims, dict(coords), entries, vector_len)


class _Coords(dict):
    """Coordinates by name; a second one of the same name (``x0_0`` of a vector axis and an axis ``x0_0``) is an error."""

    def __setitem__(self, name, value):
        if name in self:
            raise SpecError(f"axes: two coordinates are named {name!r} (a vector axis names its components "
                            f"<axis>_0, <axis>_1, ... or <axis>_<name>; a zip group names its dimension); "
                            f"rename an axis or the group")
        super().__setitem__(name, value)


def _one_dim_values(ax: _Axis) -> list:
    if ax.kind == "grid":
        if ax.vector:
            raise SpecError(f"zip: axis {ax.name!r} is a grid over {len(ax.values)} components (several "
                            f"dimensions) and cannot be zipped; give it as values or random draws")
        return [float(v) for v in ax.values[0]]
    return list(ax.values)

