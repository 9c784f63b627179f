"""The output directory of a sweep, and the xarray Dataset of its results.

Layout of ``DIR``::

    spec.json            the specification, its key, the dimensions and coordinates, resolved values
                         (the noise scale), the package version
    fragments/part-*.json  finished runs, one file per commit (a run or a small batch), each written
                         atomically with its length (:func:`powerbalance.io.write_checkpoint`)
    results.parquet      the long table (one row per point: index, coordinates, outcomes), written when
                         the sweep is complete; :func:`load_sweep` rebuilds the Dataset from it
    figures/             the report's figures (PNG and SVG), see :mod:`powerbalance.sweeps.figures`

A rerun reads the fragments back: runs found there are kept, the others computed.
A corrupt or truncated fragment is reported (:class:`~powerbalance.io.CheckpointWarning`),
renamed to ``*.corrupt`` and its runs recomputed. A point found in two fragments is
taken once. A directory that holds another specification's sweep, or anything that is
not a sweep, is refused unless it is empty.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import uuid
import warnings
from pathlib import Path

import numpy as np

from .. import __version__
from ..io import CheckpointWarning, json_safe, read_checkpoint, write_atomic, write_checkpoint
from .runs import OUTCOMES

__all__ = ["SweepError", "SweepStore", "load_sweep", "read_fragments", "to_dataset", "long_table", "FORMAT"]

FORMAT = "powerbalance-sweep-1"
SPEC = "spec.json"
RESULTS = "results.parquet"
FRAGMENTS = "fragments"


class SweepError(ValueError):
    """A sweep cannot run or be read (output directory, executor, scheduler); the message names the culprit."""


def _encode(v):
    if isinstance(v, float) and not math.isfinite(v):
        return {"$float": repr(v)}
    return v


def _decode(v):
    if isinstance(v, dict) and "$float" in v:
        return float(v["$float"])
    return v


def _layout_from_json(meta: dict):
    dims = [(str(n), int(s)) for n, s in meta["dims"]]
    coords = {k: (tuple(c["dims"]), np.asarray(c["values"])) for k, c in meta["coords"].items()}
    return dims, coords


class SweepStore:
    """The output directory of one specification (see the module docstring)."""

    def __init__(self, out, spec):
        self.out = Path(out)
        self.spec = spec
        self.key = spec.key
        self.fragments = self.out / FRAGMENTS
        self.previous = None       # spec.json of an earlier run of the same spec

    # ------------------------------------------------------------------ opening

    def open(self, resume: bool, resolved: dict | None = None) -> dict:
        """Check and prepare the directory; return the resolved values stored by an earlier run (or {})."""
        out = self.out
        if out.exists() and not out.is_dir():
            raise SweepError(f"out: {str(out)!r} exists and is not a directory")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SweepError(f"out: cannot create directory {str(out)!r}: {exc.strerror or exc}") from None
        spec_file = out / SPEC
        if spec_file.exists():
            try:
                meta = json.loads(spec_file.read_text())
                if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                    raise ValueError("not a powerbalance sweep")
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise SweepError(f"out: {str(out)!r} holds a spec.json that is not a sweep's ({exc}); choose "
                                 f"another directory or empty it") from None
            if meta.get("key") != self.key:
                raise SweepError(f"out: {str(out)!r} holds the sweep of another specification (differs in "
                                 f"{_differences(meta.get('spec', {}), self.spec.to_dict())}); choose another "
                                 f"directory, or empty it to start over")
            self.previous = meta
        else:
            entries = [p for p in out.iterdir() if not p.name.startswith(".powerbalance-probe-")]
            if entries:
                raise SweepError(f"out: {str(out)!r} is not a sweep directory (no spec.json) and is not empty "
                                 f"({len(entries)} entries, e.g. {entries[0].name!r}); refusing to write into it: "
                                 f"choose a new or empty directory")
        try:
            fd, probe = tempfile.mkstemp(dir=out, prefix=".powerbalance-probe-")
            os.close(fd)
            os.unlink(probe)
            self.fragments.mkdir(exist_ok=True)
        except OSError as exc:
            raise SweepError(f"out: cannot write in {str(out)!r}: {exc.strerror or exc}") from None
        stored = dict(self.previous.get("resolved", {})) if self.previous else {}
        if not resume:
            self.clear()
            stored = {}
        return stored

    def write_spec(self, resolved: dict) -> None:
        meta = {"format": FORMAT, "key": self.key, "version": __version__, "spec": self.spec.to_dict(),
                "layout": self.spec.layout.to_json(), "n_runs": self.spec.n_runs, "resolved": json_safe(resolved)}
        text = json.dumps(meta, indent=1, allow_nan=False)
        write_atomic(self.out / SPEC, (text + "\n").encode())

    def clear(self) -> None:
        """Remove this sweep's results (fragments, results.parquet); nothing else in the directory."""
        for p in list(self.fragments.glob("part-*")):
            p.unlink()
        r = self.out / RESULTS
        if r.exists():
            r.unlink()

    # ------------------------------------------------------------------ fragments

    def load_done(self) -> dict:
        """``{index: outcomes}`` of every run committed so far (corrupt fragments warned about and skipped)."""
        return read_fragments(self.out, self.key, self.spec.n_runs)

    def commit(self, batch: list) -> None:
        """Write ``[(index, outcomes), ...]`` as one fragment, atomically."""
        if not batch:
            return
        first = min(i for i, _ in batch)
        payload = {"key": self.key, "runs": [[int(i), {k: _encode(v) for k, v in o.items()}] for i, o in batch]}
        name = f"part-{first:08d}-{len(batch):05d}-{uuid.uuid4().hex[:8]}.json"
        try:
            write_checkpoint(self.fragments / name, self.key, payload)
        except OSError as exc:
            raise SweepError(f"out: cannot write in {str(self.fragments)!r}: {exc.strerror or exc}") from None

    # ------------------------------------------------------------------ results

    def write_results(self, ds) -> None:
        df = long_table(ds)
        df.attrs = {"powerbalance_sweep_key": self.key}
        try:
            write_atomic(self.out / RESULTS, lambda fh: df.to_parquet(fh, index=False))
        except OSError as exc:
            raise SweepError(f"out: cannot write {str(self.out / RESULTS)!r}: {exc.strerror or exc}") from None


def read_fragments(out, key: str, n_runs: int) -> dict:
    """``{index: outcomes}`` from the fragments of ``out`` (corrupt ones warned about, renamed and skipped)."""
    out = Path(out)
    done = {}
    for path in sorted((out / FRAGMENTS).glob("part-*.json")):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", CheckpointWarning)
            payload = read_checkpoint(path, None)
        for w in caught:
            warnings.warn(f"sweep {str(out)!r}: {w.message}", CheckpointWarning, stacklevel=3)
        if payload is None:
            continue
        runs = payload.get("runs") if isinstance(payload, dict) else None
        if not isinstance(payload, dict) or payload.get("key") != key or not isinstance(runs, list):
            warnings.warn(f"sweep {str(out)!r}: fragment {path.name} belongs to another specification or is "
                          f"malformed; ignored, its runs are recomputed", CheckpointWarning, stacklevel=3)
            continue
        for item in runs:
            idx, outcome = int(item[0]), {k: _decode(v) for k, v in item[1].items()}
            if 0 <= idx < n_runs and idx not in done:
                done[idx] = outcome
    return done


def dataset_attrs(spec_dict: dict, key: str) -> dict:
    """``attrs`` of a sweep's Dataset besides the counts: the spec (JSON), its key, ``tol``, the package version."""
    return {"spec": json.dumps(spec_dict), "key": key, "tol": float(spec_dict.get("tol", 0.01)),
            "version": __version__}


def _differences(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if k != "name" and a.get(k) != b.get(k))
    return ", ".join(keys) if keys else "its key"


def _column_type(values: list):
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return bool, False
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return np.int64, 0
    if vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return float, math.nan
    return object, ""


def to_dataset(dims, coords, outcomes: dict, n_runs: int, attrs: dict | None = None):
    """The xarray Dataset of a sweep: one data variable per outcome, shaped by ``dims``; ``done`` marks computed points."""
    import xarray as xr

    shape = tuple(s for _, s in dims)
    names = list(OUTCOMES)
    for o in outcomes.values():
        for k in o:
            if k not in names:
                names.append(k)
    idx = np.fromiter(outcomes.keys(), dtype=np.int64, count=len(outcomes))
    data = {}
    for k in names:
        col = [o.get(k) for o in outcomes.values()]
        if k in OUTCOMES:
            typ, fill = OUTCOMES[k]
            typ = {int: np.int64, str: object}.get(typ, typ)
        else:
            typ, fill = _column_type(col)
        arr = np.full(n_runs, fill, dtype=typ)
        if len(idx):
            if typ is object:
                vals = np.empty(len(col), dtype=object)
                vals[:] = ["" if v is None else str(v) for v in col]
            else:
                vals = np.array([fill if v is None else v for v in col], dtype=typ)
            arr[idx] = vals
        data[k] = (tuple(d for d, _ in dims), arr.reshape(shape))
    done = np.zeros(n_runs, dtype=bool)
    done[idx] = True
    data["done"] = (tuple(d for d, _ in dims), done.reshape(shape))
    ds = xr.Dataset(data, coords={k: (d, np.asarray(v)) for k, (d, v) in coords.items()})
    n_done = int(done.sum())
    status = data["status"][1].ravel()
    ds.attrs.update(dict(attrs or {}), n_runs=int(n_runs), n_done=n_done,
                    n_failed=int(np.sum(done & (status < 0))),
                    n_converged=int(np.sum(data["converged"][1].ravel() & done)))
    return ds


def long_table(ds):
    """One row per point: ``index``, every coordinate, every data variable (a pandas DataFrame)."""
    import pandas as pd

    dims = list(ds.sizes)
    shape = tuple(ds.sizes[d] for d in dims)
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    cols = {"index": np.arange(n)}
    for name, c in ds.coords.items():
        arr = np.broadcast_to(c.transpose(*[d for d in dims if d in c.dims]).values.reshape(
            [ds.sizes[d] if d in c.dims else 1 for d in dims]), shape)
        cols[f"coord:{name}"] = arr.ravel()
    for name, v in ds.data_vars.items():
        cols[name] = v.transpose(*dims).values.ravel()
    return pd.DataFrame(cols)


def load_sweep(out):
    """The Dataset of the sweep stored in ``out`` (:func:`powerbalance.sweep.sweep` with ``out=``).

    From ``results.parquet`` when the sweep is complete; otherwise from the committed
    fragments (points not yet computed have ``done == False``), with a warning.
    """
    import pandas as pd

    out = Path(out)
    try:
        meta = json.loads((out / SPEC).read_text())
        if meta.get("format") != FORMAT:
            raise ValueError("not a powerbalance sweep")
    except FileNotFoundError:
        raise SweepError(f"out: {str(out)!r} holds no sweep (no spec.json)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SweepError(f"out: {str(out / SPEC)!r} is not a sweep's spec.json ({exc})") from None
    dims, coords = _layout_from_json(meta["layout"])
    n_runs = int(meta["n_runs"])
    attrs = dataset_attrs(meta["spec"], meta["key"])
    results = out / RESULTS
    if results.exists():
        try:
            df = pd.read_parquet(results)
            ok = len(df) == n_runs and df.attrs.get("powerbalance_sweep_key") == meta["key"]
        except Exception:  # noqa: BLE001 -- an unreadable table: fall back to the fragments
            ok = False
        if ok:
            names = [c for c in df.columns if c != "index" and not c.startswith("coord:") and c != "done"]
            done = df["done"].to_numpy(dtype=bool)
            rows = df.loc[done, names]
            outcomes = {}
            records = rows.to_dict("records")
            for i, rec in zip(df["index"].to_numpy()[done], records):
                outcomes[int(i)] = {k: _pyval(v) for k, v in rec.items()}
            return to_dataset(dims, coords, outcomes, n_runs, attrs)
    outcomes = read_fragments(out, meta["key"], n_runs)
    if len(outcomes) < n_runs:
        warnings.warn(f"sweep {str(out)!r} is incomplete: {len(outcomes)} of {n_runs} runs done (rerun the sweep "
                      f"to finish it)", UserWarning, stacklevel=2)
    return to_dataset(dims, coords, outcomes, n_runs, attrs)


def _pyval(v):
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v
