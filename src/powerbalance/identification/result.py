"""Result of an identification: estimates with names, covariance, intervals, diagnostics, export."""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field

import numpy as np

from ..io import json_safe

__all__ = ["Identification"]


@dataclass
class Identification:
    """Parameters identified from a log by :func:`powerbalance.identify`.

    Attributes
    ----------
    theta : pandas.Series            estimate, indexed by the parameter names
    cov : pandas.DataFrame           covariance of ``theta`` (names x names)
    G_hat : pandas.Series            ``G(theta)`` of eq. (calg) as estimated (indexed by its entries)
    G_cov : pandas.DataFrame         its covariance
    x0 : pandas.Series or None       initial state fitted by the output-error step
    noise : pandas.Series            measurement-noise level per state (second differences, or OE residuals)
    method : dict                    what was used and why (``name``, ``steps``, ``why``, ``filter``, ...)
    excitation : dict                A7 report: singular values of the information matrix and the
                                     parameter combinations it identifies worst
    residuals : pandas.DataFrame     per sample: regression residual ``Y - Omega^T G_hat`` and, after
                                     output error, ``x - x_sim`` per state
    fit : pandas.DataFrame           the regression ``Y`` and ``Omega^T G_hat``, and simulated states
    notes : list of str              what the data handling or the methods noticed
    """

    theta: object
    cov: object
    G_hat: object
    G_cov: object
    x0: object
    noise: object
    method: dict
    excitation: dict
    residuals: object
    fit: object
    notes: list = field(default_factory=list)
    model: str = ""
    verification: str = ""
    n_samples: int = 0

    @property
    def params(self) -> list:
        return list(self.theta.index)

    @property
    def std(self):
        """Standard deviations of the estimates (pandas Series)."""
        import pandas as pd

        return pd.Series(np.sqrt(np.clip(np.diag(self.cov.to_numpy()), 0.0, None)), index=self.theta.index,
                         name="std")

    def ci(self, level: float = 0.95):
        """Normal-theory confidence intervals ``theta +- z sigma`` (DataFrame with ``lower``, ``upper``)."""
        import pandas as pd
        from scipy.stats import norm

        if not (isinstance(level, (int, float)) and 0.0 < float(level) < 1.0):
            raise ValueError(f"level: expected a probability in (0, 1), got {level!r}")
        z = float(norm.ppf(0.5 + 0.5 * float(level)))
        s = self.std
        return pd.DataFrame({"lower": self.theta - z * s, "upper": self.theta + z * s})

    def summary(self, level: float = 0.95):
        """A table: estimate, standard deviation, relative standard deviation and the interval."""
        import pandas as pd

        ci = self.ci(level)
        s = self.std
        rel = s / np.maximum(np.abs(self.theta), 1e-300)
        pct = int(round(100 * level))
        return pd.DataFrame({"estimate": self.theta, "std": s, "rel_std": rel,
                             f"lower{pct}": ci["lower"], f"upper{pct}": ci["upper"]})

    def __str__(self) -> str:
        lines = [f"identification of {self.model!r} from {self.n_samples} samples: {self.method.get('name')}",
                 self.summary().to_string(float_format=lambda v: f"{v:.6g}")]
        return "\n".join(lines)

    def to_dict(self, level: float = 0.95) -> dict:
        """Plain JSON-ready dict: ``theta``, ``ci95`` (per name ``[lower, upper]``), ``std``, ``cov``, ``G_hat``, ..."""
        ci = self.ci(level)
        pct = int(round(100 * level))

        def fl(v):
            return float(v)

        return {
            "model": self.model,
            "n_samples": int(self.n_samples),
            "theta": {k: fl(v) for k, v in self.theta.items()},
            f"ci{pct}": {k: [fl(ci.loc[k, "lower"]), fl(ci.loc[k, "upper"])] for k in self.theta.index},
            "std": {k: fl(v) for k, v in self.std.items()},
            "cov": {"names": list(self.cov.index), "matrix": self.cov.to_numpy().tolist()},
            "G_hat": {k: fl(v) for k, v in self.G_hat.items()},
            "G_cov": {"names": list(self.G_cov.index), "matrix": self.G_cov.to_numpy().tolist()},
            "x0": None if self.x0 is None else {k: fl(v) for k, v in self.x0.items()},
            "noise": {k: fl(v) for k, v in self.noise.items()},
            "method": json_safe(self.method),
            "excitation": json_safe(self.excitation),
            "power_balance": self.verification,
            "notes": list(self.notes),
        }

    def to_json(self, level: float = 0.95) -> str:
        """:meth:`to_dict` as JSON text."""
        return json.dumps(self.to_dict(level), indent=2)

    def plot(self, level: float = 0.95):
        """Estimates with intervals, the regression fit and the residuals (a matplotlib Figure)."""
        from ..plotting import plot_identification

        return plot_identification(self, level)

    def save(self, out_dir, level: float = 0.95) -> dict:
        """Write ``identification.png`` / ``.svg`` and then ``identification.json`` into ``out_dir``, each
        atomically. An earlier run's JSON there is removed first and the new one written last, so a JSON marks
        a complete set of one run (a run stopped on the way leaves no JSON)."""
        from ..io import write_atomic

        if os.path.splitext(os.fspath(out_dir))[1].lower() in (".json", ".png", ".svg") and not os.path.isdir(out_dir):
            raise ValueError(f"out_dir: expected a directory (save writes identification.json, .png and .svg into "
                             f"it), got the file name {os.fspath(out_dir)!r}; use res.to_json() for the JSON text")
        os.makedirs(out_dir, exist_ok=True)
        paths = {}
        with contextlib.suppress(FileNotFoundError):
            os.unlink(os.path.join(out_dir, "identification.json"))
        fig = self.plot(level)
        text = self.to_json(level) + "\n"
        for ext in ("png", "svg"):
            paths[ext] = os.path.join(out_dir, f"identification.{ext}")
            write_atomic(paths[ext], lambda fh, ext=ext: fig.savefig(fh, format=ext, dpi=110))
        paths["json"] = os.path.join(out_dir, "identification.json")
        write_atomic(paths["json"], text.encode())
        return paths
