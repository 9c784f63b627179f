"""Machinery shared by the example modules: build the estimators and run a scheme."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .._validation import as_vector
from ..control import CertaintyEquivalentController
from ..diagnostics import StallCriterion
from ..estimators import (DREMEstimator, GDEstimator, GradientEstimator, IVLSDEstimator, LSDEstimator,
                          NormalizedGDEstimator)
from ..simulate import default_engine
from ..simulate import simulate as _simulate

#: Estimator names accepted by :meth:`Example.simulate`; ``"default"`` selects ``Example.default_estimator``
#: (noise-free) or ``NOISE_ESTIMATOR`` (with ``measurement_noise``), see :meth:`Example.resolve`.
ESTIMATORS = ("gd", "gradient", "lsd", "drem", "ngd", "ivlsd", "default")
#: The estimators on the PBEP (mixing + second stage of Lemma 1), by name.
MIXING = {"gd": GDEstimator, "lsd": LSDEstimator, "drem": DREMEstimator, "ngd": NormalizedGDEstimator}
#: The library's recommended estimator (chosen by benchmarks/bench_robustness.py, see BENCHMARKS.md).
RECOMMENDED = "lsd"
#: What ``estimator="default"`` runs when ``measurement_noise`` is given (and the example has IV-LS+D settings):
#: LS+D's first stage is biased under measurement noise (errors in variables), IV-LS+D's is not.
NOISE_ESTIMATOR = "ivlsd"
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
    from ``FALLBACK``.

    ``ivlsd`` holds the settings of :class:`~powerbalance.IVLSDEstimator`
    (keyword arguments of the constructor without ``G``, ``G_jacobian``,
    ``plant``, ``regression``, ``controller``, ``x0`` and ``sources``, which
    the example supplies; the auxiliary model starts at the run's ``x0``), and
    ``ivlsd_lam`` the filter it runs with when ``lam`` is not given (None: ``lam``).
    None means the example has no IV-LS+D configuration: ``"ivlsd"`` is refused
    and ``"default"`` never selects it. IV-LS+D runs only with ``engine="scipy"``
    (there is no compiled IV-LS+D step).

    ``estimator="default"`` runs ``default_estimator`` (LS+D) on noise-free runs
    and ``"ivlsd"`` when ``measurement_noise`` is given (:meth:`resolve`). Why:
    under measurement noise LS+D's least-squares moments collect products of the
    noise (errors in variables), so its estimate is biased whatever its gains
    (circuit, 40 dB: theta2 off by 1e2 %), while IV-LS+D's instrumented moments are
    consistent (within 1 % there); noise-free, LS+D converges ~15x faster on
    the circuit (median time to 1 % over the theta_hat(0) grid 0.3 s against
    4.65 s; §5.1: both ~0.4-0.65 s), BENCHMARKS.md.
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
    ivlsd: dict | None = None
    ivlsd_lam: object = None
    default_estimator: str = RECOMMENDED
    #: the robustness study's grids of starts, ``{"theta" | "x0": dict(what=..., axes=[(label, lo, hi), ...])}``
    #: (an axis ``(label, lo, hi, False)`` leaves out its upper end)
    study_grids: dict = field(default_factory=dict)
    #: ``(grid, a, b) -> dict`` of ``theta0`` / ``x0`` for the grid point ``(a, b)``, or None to leave it out
    study_start: Callable | None = None
    #: runs of the study stop when ``max |x_i|`` exceeds this (scipy engine)
    x_bound: float | None = None
    #: engines the study (and a sweep's ``"auto"``) may use, in order of preference
    study_engines: tuple = ("fast", "scipy")
    #: the gradient scheme's ``Theta_hat(0) = C(theta_hat(0))`` needs ``theta_hat1(0)`` at least this
    gradient_theta1_floor: float | None = None
    #: mathtext symbols of the figures (:mod:`powerbalance.plotting`)
    symbols: dict = field(default_factory=dict)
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
        """Default constructor settings of a PBEP estimator (``"gd"``, ``"lsd"``, ``"drem"``, ``"ngd"``,
        ``"ivlsd"``)."""
        own = getattr(self, estimator)
        if own is not None:
            return dict(own)
        if estimator == "ivlsd":
            raise ValueError(f"estimator: 'ivlsd' is not available for the {self.name} example (it gives no "
                             f"IV-LS+D settings); use 'lsd'")
        gd = self.gd
        cfg = dict(T=gd["T"], P=gd["P"], gamma=gd["gamma"], theta0=gd["theta0"], **FALLBACK[estimator])
        if estimator == "ngd":
            cfg.update(gamma_g=gd["gamma_g"], theta_g0=gd["theta_g0"])
        return cfg

    def resolve(self, estimator: str, *, noisy: bool = False) -> str:
        """The estimator name ``estimator`` stands for.

        ``"default"`` is ``NOISE_ESTIMATOR`` (``"ivlsd"``) when ``noisy`` (the run has
        measurement noise) and the example has IV-LS+D settings, else ``default_estimator``.
        """
        if not isinstance(estimator, str) or estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected one of {ESTIMATORS}, got {estimator!r}")
        if estimator != "default":
            return estimator
        if noisy and getattr(self, NOISE_ESTIMATOR) is not None:
            return NOISE_ESTIMATOR
        return self.default_estimator

    def filter_of(self, estimator: str):
        """The filter ``lam`` an estimator runs with by default (IV-LS+D: ``ivlsd_lam``, if given)."""
        if estimator == "ivlsd" and self.ivlsd_lam is not None:
            return self.ivlsd_lam
        return self.lam

    def build(self, estimator: str, *, theta0=None, theta_g0=None, lam=None, x0=None, noisy: bool = False,
              **gains):
        """Regression, estimator and controller of one scheme with its defaults overridden.

        ``x0`` is the run's initial state (the start of IV-LS+D's auxiliary model;
        default ``self.x0``); ``noisy`` tells :meth:`resolve` whether the run has
        measurement noise.
        """
        name = self.resolve(estimator, noisy=noisy)
        lam = self.filter_of(name) if lam is None else lam
        if name == "ivlsd":
            cfg = dict(self.settings_of(name), **gains)
            th0 = cfg.pop("theta0") if theta0 is None else theta0
            cfg.pop("theta0", None)
            if theta_g0 is not None:
                cfg["theta_g0"] = theta_g0
            x0 = self.x0 if x0 is None else x0
            reg = self._part("pbep", lam, lambda: self.pbep(lam))
            ctrl = self._part("ctrl", 0.0, lambda: CertaintyEquivalentController(self.beta, m=self.plant.m,
                                                                                 x_star=self.x_star))
            est = IVLSDEstimator(G=self.G, G_jacobian=self.G_jacobian, plant=self.plant, regression=reg,
                                 controller=ctrl, x0=np.asarray(x0, dtype=float), sources=self.sources,
                                 theta0=th0, **cfg)
            truth = self.theta
        elif name in MIXING:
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
                 engine: str | None = None, method: str | None = None, rtol: float | None = None,
                 atol: float | None = None, dt: float | None = None, n_points: int = 2001,
                 measurement_noise=None, noisy_control: bool = False,
                 stall: StallCriterion | None = StallCriterion(), x_bound: float | None = None, solver=None,
                 **gains):
        """Closed-loop run of one scheme; see the example module's ``simulate``.

        ``estimator`` is one of ``ESTIMATORS``. ``"default"`` runs ``default_estimator``
        (LS+D) without ``measurement_noise`` and IV-LS+D (``"ivlsd"``, where the
        example has its settings) with it: LS+D is biased under measurement noise
        (errors in variables: its moments hold products of the noise), IV-LS+D is
        consistent, and noise-free LS+D converges ~15x faster. The choice is
        recorded as ``settings["estimator"]`` with ``settings["estimator_requested"] = "default"``.
        ``"ivlsd"`` runs with the example's ``ivlsd_lam`` unless ``lam`` is given,
        and with ``engine="scipy"`` only (``"fast"`` raises ValueError).
        Integrator options left at None take the engine's defaults (scipy:
        LSODA, rtol 1e-9, atol 1e-11; fast: see :func:`powerbalance.fast.simulate_fast`).
        ``dt`` (fixed step) is for ``engine="fast"`` only. ``measurement_noise``,
        ``noisy_control``, ``x_bound`` (scipy only), ``stall`` and ``solver`` (a
        :class:`powerbalance.solvers.Solver` with its options, in place of ``engine``
        and the integrator options) are those of :func:`powerbalance.simulate`.
        """
        noisy = measurement_noise is not None
        if solver is None:
            engine = default_engine() if engine is None else engine
        name = engine if solver is None else solver if isinstance(solver, str) else getattr(solver, "name", None)
        if name == "fast" and self.resolve(estimator, noisy=noisy) == "ivlsd":
            raise ValueError("engine: 'fast' has no compiled IV-LS+D (its auxiliary model runs in Python); "
                             "use engine='scipy' for estimator 'ivlsd'"
                             + (" (what 'default' selects with measurement_noise)" if estimator == "default" else ""))
        x0 = self.x0 if x0 is None else as_vector("x0", x0, self.x0.size)
        try:
            reg, est, ctrl, truth, settings = self.build(estimator, theta0=theta0, theta_g0=theta_g0, lam=lam, x0=x0,
                                                         noisy=noisy, **gains)
        except TypeError as exc:
            if "unexpected keyword argument" not in str(exc):
                raise
            raise TypeError(f"simulate: unexpected keyword argument(s) {sorted(gains)}: the example's simulate "
                            "takes estimator, t_final, x0, theta0, theta_g0, lam, engine, method, rtol, atol, dt, "
                            "n_points, measurement_noise, noisy_control, stall, x_bound, solver, and passes the rest to the "
                            f"estimator, which refused them ({exc})") from None
        t_final = self.t_final if t_final is None else t_final
        settings.update(example=self.name, t_final=float(t_final), x0=np.asarray(x0, float).tolist(),
                        theta_true=self.theta.tolist(), engine=name, **self.notes)
        if self.symbols:
            settings["symbols"] = self.symbols         # labels of the figures (powerbalance.plotting)
        if name == "scipy" and dt is not None:
            raise ValueError("dt: a fixed step is an option of engine='fast'; scipy's integrators choose their own")
        return _simulate(self.plant, reg, est, ctrl, theta=self.theta, x0=x0, t_final=t_final, sources=self.sources,
                         n_points=n_points, theta_true_estimate=truth, settings=settings, method=method, rtol=rtol,
                         atol=atol, measurement_noise=measurement_noise, noisy_control=noisy_control, stall=stall,
                         x_bound=x_bound, engine=engine, solver=solver, **({} if dt is None else {"dt": dt}))


def _setting(value):
    """A JSON-friendly copy of a setting: float, nested list, or the repr of anything else."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return repr(value)
    return float(arr) if arr.ndim == 0 else arr.tolist()
