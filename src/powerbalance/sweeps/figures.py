"""The report of a sweep: convergence region over two axes, error and time-to-tolerance distributions.

matplotlib is imported when :func:`sweep_figures` makes a figure, never at import time
(figures on Agg canvases, no pyplot state): importing :mod:`powerbalance.sweep` does not import it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io import write_atomic

__all__ = ["sweep_figures", "region_axes"]

FORMATS = ("png", "svg")


def region_axes(ds, x=None, y=None) -> list:
    """The (up to) two dimensions the convergence region is drawn over: ``x``, ``y`` or the two largest."""
    dims = [d for d in ds.sizes if ds.sizes[d] > 1]
    for name in (x, y):
        if name is not None and name not in ds.sizes:
            raise ValueError(f"axis {name!r}: not a dimension of the sweep (dimensions: {list(ds.sizes)})")
    if x is not None and y is not None:
        return [x, y]
    ranked = sorted(dims, key=lambda d: -ds.sizes[d])
    chosen = [d for d in (x, y) if d is not None]
    for d in ranked:
        if len(chosen) == 2:
            break
        if d not in chosen:
            chosen.append(d)
    return sorted(chosen, key=list(ds.sizes).index) if x is None and y is None else chosen


def _ticks(coord):
    vals = coord.values
    if vals.dtype.kind in "fiu":
        return vals.astype(float), None
    return np.arange(len(vals), dtype=float), [str(v) for v in vals]


def _edges(v):
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _figure(width=5.2, height=4.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg   # on first use only (the sweep report)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _title(ds, what):
    n, done = ds.attrs.get("n_runs", ds["done"].size), int(ds["done"].sum())
    return f"{what} ({done}/{n} runs)"


def _region(ds, x, y):
    fig = _figure()
    ax = fig.add_subplot()
    done = ds["done"]
    frac = ds["converged"].where(done).astype(float)
    others = [d for d in ds.sizes if d not in (x, y)]
    if others:
        frac = frac.mean(dim=others, skipna=True)
    if y is None:
        xv, labels = _ticks(ds[x])
        ax.plot(xv, frac.transpose(x).values, "o-")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel("fraction converged")
        if labels:
            ax.set_xticks(xv, labels)
    else:
        xv, xl = _ticks(ds[x])
        yv, yl = _ticks(ds[y])
        Z = frac.transpose(y, x).values
        mesh = ax.pcolormesh(_edges(xv), _edges(yv), Z, vmin=0.0, vmax=1.0, cmap="RdYlGn", shading="flat")
        fig.colorbar(mesh, ax=ax, label="fraction converged" if others else "converged")
        if xl:
            ax.set_xticks(xv, xl)
        if yl:
            ax.set_yticks(yv, yl)
        ax.set_ylabel(y)
    ax.set_xlabel(x)
    tol = ds.attrs.get("tol")
    ax.set_title(_title(ds, "convergence region" + (f", tol {tol:g}" if tol else "")), fontsize=10)
    return fig


def _hist(ds, var, what, log):
    fig = _figure(5.2, 3.4)
    ax = fig.add_subplot()
    v = ds[var].where(ds["done"]).values.ravel().astype(float)
    finite = v[np.isfinite(v)]
    n_inf = int(np.sum(np.isinf(v)))
    if log:
        pos = finite[finite > 0]
        zero = finite.size - pos.size
        data = np.log10(pos)
        ax.set_xlabel(f"log10 {what}")
    else:
        data, zero = finite, 0
        ax.set_xlabel(what)
    if data.size:
        ax.hist(data, bins=max(5, min(50, int(math.sqrt(data.size)) + 1)), color="C0")
    if log and var == "error" and ds.attrs.get("tol"):
        ax.axvline(math.log10(ds.attrs["tol"]), color="C3", ls="--", label=f"tol {ds.attrs['tol']:g}")
        ax.legend(fontsize=8)
    ax.set_ylabel("runs")
    notes = [f"{n_inf} infinite" + (" (never within tol)" if var == "t_tol" else "")] if n_inf else []
    if zero:
        notes.append(f"{zero} exactly 0")
    ax.set_title(_title(ds, what) + ("; " + ", ".join(notes) if notes else ""), fontsize=10)
    return fig


def sweep_figures(ds, out=None, *, x=None, y=None, formats=FORMATS):
    """The report of a sweep as figures: ``{stem: Figure}``, or written into ``out/figures`` (PNG and SVG).

    * ``convergence_region``: fraction of runs that converge over two axes (a heat map;
      averaged over the other axes), or along one;
    * ``error_hist``: distribution of the final error (log scale), with the tolerance;
    * ``t_tol_hist``: distribution of the time to tolerance (runs that never get there counted).

    ``x``, ``y``: the dimensions of the region (default: the two largest). With ``out``
    every file is written atomically and ``{stem: [paths]}`` is returned.
    """
    axes = region_axes(ds, x, y)
    figs = {}
    if axes:
        figs["convergence_region"] = _region(ds, axes[0], axes[1] if len(axes) > 1 else None)
    figs["error_hist"] = _hist(ds, "error", "final error |theta_hat - theta|_max", log=True)
    figs["t_tol_hist"] = _hist(ds, "t_tol", "time to tolerance [s]", log=False)
    if out is None:
        return figs
    folder = Path(out) / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    written = {}
    for stem, fig in figs.items():
        written[stem] = []
        for fmt in formats:
            path = folder / f"{stem}.{fmt}"
            write_atomic(path, lambda fh, fig=fig, fmt=fmt: fig.savefig(fh, format=fmt, dpi=110))
            written[stem].append(path)
    return written
