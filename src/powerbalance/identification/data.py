"""Measured logs: reading a table, mapping its columns to a model's symbols, checking every row.

A log is a table with a time column ``t`` and one column per state, control,
source and (when the supply uses them) output symbol of the model, named
after the symbols. Everything a rig's log can get wrong is reported here,
naming the column and the row, before any number is computed:

* missing, extra-but-ambiguous, non-numeric columns;
* NaN or inf values (the first offending row and column);
* duplicated or decreasing time stamps;
* gaps (a step larger than ``max_gap`` times the median step), refused by
  default (``gaps="error"``) or kept with ``gaps="keep"``;
* too few samples.

Irregular stamps are accepted: the regression filters are advanced exactly
for each step (:mod:`powerbalance.filterbank`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LogData", "LogError", "read_log"]

MIN_SAMPLES = 20


class LogError(ValueError):
    """A measured log that cannot be used as given (the message names the column and row)."""


@dataclass(frozen=True)
class LogData:
    """A checked log as arrays, in the model's symbol order.

    Attributes
    ----------
    t : ndarray (N,)        strictly increasing time stamps
    x : ndarray (N, n)      states, columns in ``states`` order
    u_p : ndarray (N, n_p)  ports ``col(u, E)``
    y_p : ndarray (N, k)    measured output symbols (``k = 0`` when the supply uses none)
    states, ports, outputs : tuple of str
    source : str            where the log came from (path or "DataFrame")
    notes : tuple of str    what was accepted and how (e.g. gaps kept, extra columns ignored)
    """

    t: np.ndarray
    x: np.ndarray
    u_p: np.ndarray
    y_p: np.ndarray
    states: tuple
    ports: tuple
    outputs: tuple
    source: str = "DataFrame"
    notes: tuple = field(default_factory=tuple)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> np.ndarray:
        return np.diff(self.t)


def _load_table(data):
    import pandas as pd

    if isinstance(data, pd.DataFrame):
        return data, "DataFrame", None
    if isinstance(data, (str, os.PathLike)):
        path = os.fspath(data)
        if not os.path.exists(path):
            raise FileNotFoundError(f"data: no such file {path!r}")
        ext = os.path.splitext(path)[1].lower()
        try:
            if ext in (".parquet", ".pq"):
                return pd.read_parquet(path), path, None
            if ext in (".csv", ".txt"):
                df = pd.read_csv(path)
                sep = _other_separator(df.columns)
                if sep is None:
                    return df, path, None
                # one column holding every name: another separator (a European CSV, maybe decimal commas)
                df = pd.read_csv(path, sep=sep)
                text = sum(df[c].dtype.kind not in "biuf" for c in df.columns)
                comma = pd.read_csv(path, sep=sep, decimal=",") if text else None
                if comma is not None and sum(comma[c].dtype.kind not in "biuf" for c in comma.columns) < text:
                    df, sep_text = comma, f"{sep!r}-separated, with decimal commas"
                else:
                    sep_text = f"{sep!r}-separated"
                return df, path, f"the file's columns are not separated by commas: {path} (read as {sep_text})"
        except (ValueError, OSError, pd.errors.ParserError) as exc:
            raise LogError(f"data: could not read {path!r}: {exc}") from None
        raise LogError(f"data: expected a .csv or .parquet file, got {path!r}")
    raise TypeError(f"data: expected a pandas DataFrame or a path to a CSV / Parquet file, got {type(data).__name__}")


def read_log(data, *, states, ports, outputs=(), time="t", columns=None, gaps: str = "error",
             max_gap: float = 10.0, min_samples: int = MIN_SAMPLES) -> LogData:
    """Read and check a log against a model's symbol names.

    Parameters
    ----------
    data : pandas.DataFrame or path (.csv, .parquet)
    states, ports, outputs : sequence of str
        Names of the model's states, ports ``col(u, E)`` and measured output symbols.
    time : str
        Name of the time column (after renaming).
    columns : dict, optional
        Renaming ``{column in the data: model name}`` (as ``DataFrame.rename``).
    gaps : {"error", "keep"}
        What to do with a time step larger than ``max_gap`` times the median step.
    max_gap : float
    min_samples : int

    Returns
    -------
    LogData

    Raises
    ------
    LogError
        Naming the column and the first offending row.
    """
    import pandas as pd

    df, source, note = _load_table(data)
    if gaps not in ("error", "keep"):
        raise ValueError(f"gaps: expected 'error' or 'keep', got {gaps!r}")
    notes = [] if note is None else [note]
    if columns:
        if not isinstance(columns, dict):
            raise TypeError(f"columns: expected a dict {{column in the data: model name}}, got {type(columns).__name__}")
        unknown = [c for c in columns if c not in df.columns]
        if unknown:
            raise LogError(f"columns: {unknown} not in the data (its columns: {list(map(str, df.columns))})"
                           f"{_layout_hint(df.columns, columns)}")
        df = df.rename(columns=columns)
    dup = df.columns[df.columns.duplicated()].tolist()
    if dup:
        raise LogError(f"data: column(s) {dup} appear more than once (after renaming)")
    need = [time, *states, *ports, *outputs]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise LogError(f"data: missing column(s) {missing}; the model needs {need}, the data has "
                       f"{list(map(str, df.columns))} (rename with columns={{'in data': 'model name'}}, or "
                       f"--columns in_data=model_name on the command line){_layout_hint(df.columns, None)}")
    extra = [str(c) for c in df.columns if c not in need]
    if extra:
        notes.append(f"columns not used by the model, ignored: {extra}")
    if len(df) < min_samples:
        raise LogError(f"data: expected at least {min_samples} samples, got {len(df)}")
    arrays = {}
    for c in need:
        col = df[c]
        if not (pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col)):
            parsed = pd.to_numeric(col, errors="coerce") if not pd.api.types.is_bool_dtype(col) else None
            bad = (parsed.isna() & col.notna()) if parsed is not None else col.notna()
            if parsed is not None and not bad.any() and (pd.api.types.is_object_dtype(col) or pd.api.types.is_string_dtype(col)):
                col = parsed                # numbers stored as text (a CSV written with quotes): read them
                notes.append(f"column {c!r} held numbers as text; read as numbers")
            else:
                row = int(np.flatnonzero(bad.to_numpy())[0]) if bad.any() else 0
                raise LogError(f"data: column {c!r} is not numeric (dtype {col.dtype}); first bad value "
                               f"{col.iloc[row]!r} at row {row}")
        if pd.api.types.is_complex_dtype(col):
            raise LogError(f"data: column {c!r} holds complex numbers; expected real values")
        arr = col.to_numpy(dtype=float)
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise LogError(f"data: column {c!r} has {int(bad.sum())} non-finite value(s) (NaN or inf), the first at "
                           f"row {row}; drop or fill those rows first")
        arrays[c] = arr
    t = arrays[time]
    N = t.shape[0]
    if N < min_samples:
        raise LogError(f"data: expected at least {min_samples} samples, got {N}")
    dt = np.diff(t)
    if np.any(dt == 0):
        row = int(np.flatnonzero(dt == 0)[0]) + 1
        raise LogError(f"data: column {time!r} has a duplicated time stamp {float(t[row])!r} at row {row}")
    if np.any(dt < 0):
        row = int(np.flatnonzero(dt < 0)[0]) + 1
        raise LogError(f"data: column {time!r} decreases at row {row} ({float(t[row - 1])!r} -> {float(t[row])!r}); "
                       "sort the log")
    med = float(np.median(dt))
    big = dt > max_gap * med
    if big.any():
        row = int(np.flatnonzero(big)[0]) + 1
        msg = (f"data: column {time!r} has {int(big.sum())} gap(s) longer than {max_gap:g} x the median step "
               f"{med:.3g}, the first before row {row} ({float(t[row - 1])!r} -> {float(t[row])!r})")
        if gaps == "error":
            raise LogError(msg + "; pass gaps='keep' to integrate across them (inputs are then interpolated "
                                 "linearly over the gap)")
        notes.append(msg + ": kept")
    if np.max(dt) > 1.5 * np.min(dt):
        notes.append(f"irregular time stamps (step {np.min(dt):.3g} .. {np.max(dt):.3g}), handled exactly")

    def stack(names):
        return np.column_stack([arrays[c] for c in names]) if names else np.zeros((N, 0))

    return LogData(t=t.copy(), x=stack(states), u_p=stack(ports), y_p=stack(outputs), states=tuple(states),
                   ports=tuple(ports), outputs=tuple(outputs), source=source, notes=tuple(notes))


def _layout_hint(have, columns) -> str:
    """What a refused column list probably means: a renaming given the other way round, or a file whose columns
    are not separated by commas (one column holding them all)."""
    have = list(map(str, have))
    if columns and all(str(v) in have for v in columns.values()):
        pairs = ", ".join(f"{v}={k}" for k, v in columns.items())
        return f"; the renaming looks reversed: it goes from the data's column to the model's name ({pairs})"
    sep = _other_separator(have)
    if sep is not None:
        return (f"; the file looks separated by {sep!r}, not commas: read it with pandas (sep={sep!r}) and "
                "pass the DataFrame")
    return ""


def _other_separator(columns) -> str | None:
    """The separator a table of one column holds in its name (``;``, tab, ``|``), else None."""
    return next((c for c in ";\t|" if c in str(columns[0])), None) if len(columns) == 1 else None
