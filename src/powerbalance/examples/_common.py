"""Machinery shared by the example modules: build the estimators and run a scheme."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..control import CertaintyEquivalentController
from ..diagnostics import StallCriterion
from ..estimators import (DREMEstimator, GDEstimator, GradientEstimator, LSDEstimator, MixingEstimator,
                          NormalizedGDEstimator)
from ..simulate import attach_stall_report
from ..simulate import simulate as _simulate

#: Estimator names accepted by :meth:`Example.simulate`; ``"default"`` selects ``Example.default_estimator``.
ESTIMATORS = ("gd", "gradient", "lsd", "drem", "ngd", "default")
#: The estimators on the PBEP (mixing + second stage of Lemma 1), by name.
MIXING = {"gd": GDEstimator, "lsd": LSDEstimator, "drem": DREMEstimator, "ngd": NormalizedGDEstimator}
#: The library's recommended estimator (chosen by benchmarks/bench_robustness.py, see BENCHMARKS.md).
RECOMMENDED = "lsd"
# Gains used for an estimator an example gives no settings for (taken with T, P, gamma, theta0 of its G+D).
FALLBACK = {"lsd": dict(f0=1e4), "drem": dict(a=0.0, mu=1.0), "ngd": dict(mu=1e-2)}


@dataclass
class Example:
    """Everything an example module needs to run either scheme of the paper, and the other estimators.

    ``gd`` and ``gradient`` hold the default settings of each scheme:
    initial estimates and gains. The standard scheme (``C``, ``standard_lre``,
    ``recover``, ``gradient``) is optional: where assumption A6 fails it is left
    out and ``no_standard_reason`` says why.

    ``lsd``, ``drem`` and ``ngd`` hold the settings of the other estimators on
    the PBEP (:class:`~powerbalance.LSDEstimator`, :class:`~powerbalance.DREMEstimator`,
    :class:`~powerbalance.NormalizedGDEstimator`: keyword arguments of the
    constructor, without ``G``); when one is None, ``T``, ``P``, ``gamma``,
    ``theta0`` (and ``theta_g0``, ``gamma_g``) come from ``gd`` and the gains
    from ``FALLBACK``. ``default_estimator`` is what ``estimator="default"`` runs.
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
    lsd: dict | None = None
    drem: dict | None = None
    ngd: dict | None = None
    default_estimator: str = RECOMMENDED
    _parts: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def _part(self, kind: str, lam, make: Callable):
        """The regression or controller ``make()`` of ``kind``, built once per filter ``lam`` (they are immutable)."""
        if isinstance(lam, bool) or not isinstance(lam, (int, float, np.floating, np.integer)):
            return make()                 # a transfer function or filter object: not cached
        key = (kind, float(lam))
        if key not in self._parts:
            self._parts[key] = make()
        return self._parts[key]

    def settings_of(self, estimator: str) -> dict:
        """Default constructor settings of a PBEP estimator (``"gd"``, ``"lsd"``, ``"drem"``, ``"ngd"``)."""
        own = getattr(self, estimator)
        if own is not None:
            return dict(own)
        gd = self.gd
        cfg = dict(T=gd["T"], P=gd["P"], gamma=gd["gamma"], theta0=gd["theta0"], **FALLBACK[estimator])
        if estimator == "ngd":
            cfg.update(gamma_g=gd["gamma_g"], theta_g0=gd["theta_g0"])
        return cfg

    def resolve(self, estimator: str) -> str:
        """The estimator name ``estimator`` stands for (``"default"`` -> ``default_estimator``)."""
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected one of {ESTIMATORS}, got {estimator!r}")
        return self.default_estimator if estimator == "default" else estimator

    def build(self, estimator: str, *, theta0=None, theta_g0=None, lam=None, **gains):
        """Regression, estimator and controller of one scheme with its defaults overridden."""
        name = self.resolve(estimator)
        lam = self.lam if lam is None else lam
        if name in MIXING:
            cfg = dict(self.settings_of(name), **gains)
            th0 = cfg.pop("theta0") if theta0 is None else theta0
            cfg.pop("theta0", None)
            if theta_g0 is not None:
                if name == "drem":
                    raise ValueError("theta_g0: the DREM estimator has no theta_g0 (its extension starts at 0); "
                                     "got a value for 'drem'")
                cfg["theta_g0"] = theta_g0
            reg = self._part("pbep", lam, lambda: self.pbep(lam))
            est = MIXING[name](G=self.G, G_jacobian=self.G_jacobian, theta0=th0, **cfg)
            ctrl = self._part("ctrl", 0.0, lambda: CertaintyEquivalentController(self.beta, m=self.plant.m,
                                                                                 x_star=self.x_star))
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
            reg = self._part("lre", lam, lambda: self.standard_lre(lam))
            est = GradientEstimator(theta0=th0, **cfg)
            ctrl = self._part("ctrl_recover", 0.0, lambda: CertaintyEquivalentController(
                self.beta, m=self.plant.m, x_star=self.x_star, recover=self.recover))
            truth = np.asarray(self.C(self.theta), dtype=float)
        settings = dict(estimator=name, lam=_setting(lam), theta0=np.asarray(th0, float).tolist(),
                        **{k: _setting(v) for k, v in cfg.items()})
        if estimator != name:
            settings["estimator_requested"] = estimator
        return reg, est, ctrl, truth, settings

    def simulate(self, estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
                 engine: str = "scipy", method: str | None = None, rtol: float | None = None,
                 atol: float | None = None, dt: float | None = None, n_points: int = 2001,
                 measurement_noise=None, noisy_control: bool = False,
                 stall: StallCriterion | None = StallCriterion(), x_bound: float | None = None, **gains):
        """Closed-loop run of one scheme; see the example module's ``simulate``.

        ``estimator`` is one of ``ESTIMATORS`` (``"default"``: ``default_estimator``).
        Integrator options left at None take the engine's defaults (scipy:
        LSODA, rtol 1e-9, atol 1e-11; fast: see :func:`powerbalance.fast.simulate_fast`).
        ``dt`` (fixed step) is for ``engine="fast"`` only. ``measurement_noise``,
        ``noisy_control``, ``x_bound`` (scipy only) and ``stall`` are those of :func:`powerbalance.simulate`.
        """
        reg, est, ctrl, truth, settings = self.build(estimator, theta0=theta0, theta_g0=theta_g0, lam=lam, **gains)
        t_final = self.t_final if t_final is None else t_final
        x0 = self.x0 if x0 is None else np.asarray(x0, dtype=float)
        settings.update(example=self.name, t_final=float(t_final), x0=np.asarray(x0, float).tolist(),
                        theta_true=self.theta.tolist(), engine=engine, **self.notes)
        if engine == "scipy":
            if dt is not None:
                raise ValueError("dt: a fixed step is an option of engine='fast'; scipy's integrators choose their own")
            return _simulate(self.plant, reg, est, ctrl, theta=self.theta, x0=x0, t_final=t_final,
                             sources=self.sources, method="LSODA" if method is None else method,
                             rtol=1e-9 if rtol is None else rtol, atol=1e-11 if atol is None else atol,
                             n_points=n_points, theta_true_estimate=truth, settings=settings,
                             measurement_noise=measurement_noise, noisy_control=noisy_control, stall=stall,
                             x_bound=x_bound)
        if engine == "fast":
            from ..fast import simulate_fast

            if isinstance(est, MixingEstimator) and est.projection is not None:
                raise ValueError("engine: 'fast' does not implement the parameter projection; "
                                 "use engine='scipy' or projection=None")
            if measurement_noise is not None or x_bound is not None:
                raise ValueError("measurement_noise, x_bound: not available with engine='fast'; use engine='scipy'")
            options = {k: v for k, v in (("method", method), ("rtol", rtol), ("atol", atol), ("dt", dt))
                       if v is not None}
            result = simulate_fast(self.plant, reg, est, ctrl, theta=self.theta, x0=x0, t_final=t_final,
                                   sources=self.sources, n_points=n_points, theta_true_estimate=truth,
                                   settings=settings, **options)
            return attach_stall_report(result, est, stall, stacklevel=3)
        raise ValueError(f"engine: expected 'scipy' or 'fast', got {engine!r}")


def _setting(value):
    """A JSON-friendly copy of a setting: float, nested list, or the repr of anything else."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return repr(value)
    return float(arr) if arr.ndim == 0 else arr.tolist()
