"""Machinery shared by the example modules: build the estimators and run a scheme."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..control import CertaintyEquivalentController
from ..estimators import GDEstimator, GradientEstimator
from ..simulate import simulate as _simulate

ESTIMATORS = ("gd", "gradient")


@dataclass
class Example:
    """Everything an example module needs to run either scheme of the paper.

    ``gd`` and ``gradient`` hold the default settings of each scheme:
    initial estimates and gains. The standard scheme (``C``, ``standard_lre``,
    ``recover``, ``gradient``) is optional: where assumption A6 fails it is left
    out and ``no_standard_reason`` says why.
    """

    name: str
    plant: object
    theta: np.ndarray
    beta: Callable
    G: Callable
    G_jacobian: Callable | None
    pbep: Callable
    x0: np.ndarray
    t_final: float
    lam: float
    gd: dict
    C: Callable | None = None
    standard_lre: Callable | None = None
    recover: Callable | None = None
    gradient: dict | None = None
    no_standard_reason: str = "no standard LRE (Proposition 2) is defined for this example"
    sources: object = None
    x_star: object = None
    notes: dict = field(default_factory=dict)

    def build(self, estimator: str, *, theta0=None, theta_g0=None, lam=None, **gains):
        """Regression, estimator and controller of one scheme with its defaults overridden."""
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected one of {ESTIMATORS}, got {estimator!r}")
        lam = self.lam if lam is None else lam
        if estimator == "gd":
            cfg = dict(self.gd, **gains)
            th0 = cfg.pop("theta0") if theta0 is None else theta0
            tg0 = cfg.pop("theta_g0") if theta_g0 is None else theta_g0
            cfg.pop("theta0", None)
            cfg.pop("theta_g0", None)
            reg = self.pbep(lam)
            est = GDEstimator(G=self.G, G_jacobian=self.G_jacobian, theta_g0=tg0, theta0=th0, **cfg)
            ctrl = CertaintyEquivalentController(self.beta, m=self.plant.m, x_star=self.x_star)
            truth = self.theta
        else:
            if self.standard_lre is None:
                raise ValueError(f"estimator: 'gradient' is not available for the {self.name} example: "
                                 f"{self.no_standard_reason}; use 'gd'")
            if theta_g0 is not None:
                raise ValueError("theta_g0: only the G+D estimator has a first stage; got a value for 'gradient'")
            cfg = dict(self.gradient, **gains)
            th0 = cfg.pop("theta0") if theta0 is None else theta0
            cfg.pop("theta0", None)
            reg = self.standard_lre(lam)
            est = GradientEstimator(theta0=th0, **cfg)
            ctrl = CertaintyEquivalentController(self.beta, m=self.plant.m, x_star=self.x_star, recover=self.recover)
            truth = np.asarray(self.C(self.theta), dtype=float)
        settings = dict(estimator=estimator, lam=float(lam), theta0=np.asarray(th0, float).tolist(),
                        **{k: (np.asarray(v, float).tolist() if not np.isscalar(v) else float(v)) for k, v in cfg.items()})
        if estimator == "gd":
            settings["theta_g0"] = np.asarray(tg0, float).tolist()
        return reg, est, ctrl, truth, settings

    def simulate(self, estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
                 engine: str = "scipy", method: str = "LSODA", rtol: float = 1e-9, atol: float = 1e-11,
                 n_points: int = 2001, **gains):
        """Closed-loop run of one scheme; see the example module's ``simulate``."""
        reg, est, ctrl, truth, settings = self.build(estimator, theta0=theta0, theta_g0=theta_g0, lam=lam, **gains)
        t_final = self.t_final if t_final is None else t_final
        x0 = self.x0 if x0 is None else np.asarray(x0, dtype=float)
        settings.update(example=self.name, t_final=float(t_final), x0=np.asarray(x0, float).tolist(),
                        theta_true=self.theta.tolist(), engine=engine, **self.notes)
        if engine == "scipy":
            return _simulate(self.plant, reg, est, ctrl, theta=self.theta, x0=x0, t_final=t_final,
                             sources=self.sources, method=method, rtol=rtol, atol=atol, n_points=n_points,
                             theta_true_estimate=truth, settings=settings)
        if engine == "fast":
            from ..fast import simulate_fast

            return simulate_fast(self.plant, reg, est, ctrl, theta=self.theta, x0=x0, t_final=t_final,
                                 sources=self.sources, n_points=n_points, theta_true_estimate=truth,
                                 settings=settings)
        raise ValueError(f"engine: expected 'scipy' or 'fast', got {engine!r}")
