"""The run function of a model file's sweep: one point -> the closed (or open) loop of the model -> outcomes.

The layers are built from the model file once per process (:class:`ModelRun` is
picklable: it carries the file's path and digest, a worker loads the model again):
the plant of eq. (sys) and the PBEP of Proposition 1 from the model, the estimator
of the point (G+D, LS+D, DREM or normalised G+D on the model's ``G(theta)``), and the
certainty-equivalent controller compiled from the configuration's ``controller``
expressions (or the open-loop ``input``). See :mod:`powerbalance.sweeps.modelspec`
for what the configuration gives and the defaults.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..noise import BandLimitedNoise
from .modelspec import DEFAULT_FILTER, DEFAULT_GAINS, load_cached, parse_controller, parse_input, vector
from .runs import FAST_ESTIMATORS, outcomes_of, run_engines, spec_defaults
from .spec import NOISE_AXES, SweepSpec, point_seed

__all__ = ["ModelRun", "model_noise_rms"]


class _TimeInput:
    """``u(t)`` from a compiled ``beta(x, theta, t)`` that depends on ``t`` only (an open-loop input)."""

    def __init__(self, fn, n: int, q: int):
        self.fn, self.x, self.theta = fn, np.zeros(n), np.zeros(q)

    def __call__(self, t):
        return self.fn(self.x, self.theta, float(t))


class ModelRun:
    """One point of a model file's sweep: build the layers, simulate, return the outcomes (names from the model).

    Engine ``"auto"``: the compiled engine for a closed loop with G+D, LS+D, DREM or
    normalised G+D without measurement noise or ``x_bound``, LSODA otherwise and when the
    compiled run fails; ``"fast"`` / ``"scipy"``: that engine only.
    """

    def __init__(self, spec: SweepSpec, rms=None):
        self.setup = spec.model_setup
        spec_defaults(self, spec, rms)
        self._built = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_built"] = None            # compiled functions are rebuilt (from the disk cache) in the worker
        return state

    # ------------------------------------------------------------------ layers

    def _parts(self) -> dict:
        if self._built is None:
            from ..control import CertaintyEquivalentController
            from ..inputs import OpenLoop
            from ..model import Plant

            st = self.setup
            model = load_cached(st.path, st.sha256)
            p = model.plant()
            plant = Plant(p.f, p.g, h=p.h, j=p.j, n=p.n, m=p.m, q=p.q, n_p=p.n_p, theta=st.theta_probe,
                          state_names=st.states, param_names=st.params, port_names=st.inputs + st.sources)
            G, GJ = model.G_function(jacobian=True)
            if st.controller is not None:
                exprs, t = parse_controller(model, st.controller)
                ctrl = CertaintyEquivalentController(model.compile_controller(exprs, t=t), m=model.m,
                                                     x_star=st.x_star)
            else:
                exprs, t = parse_input(model, st.input)
                ctrl = OpenLoop(_TimeInput(model.compile_controller(exprs, t=t), model.n, model.q), m=model.m)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)     # "no known b term": the model's own business
                balance = model.power_balance()
            self._built = dict(model=model, plant=plant, G=G, GJ=GJ, ctrl=ctrl, balance=balance, pbep={},
                               p=int(model.separation.G.rows))
        return self._built

    def _regression(self, parts, lam):
        from ..regression import PBEP

        if isinstance(lam, (int, float)) and not isinstance(lam, bool):
            key = float(lam)
            if key not in parts["pbep"]:
                parts["pbep"][key] = PBEP(parts["balance"], filter=key)
            return parts["pbep"][key]
        if isinstance(lam, np.ndarray) and lam.ndim == 0:
            return self._regression(parts, float(lam))
        return PBEP(parts["balance"], filter=lam)

    def _estimator(self, parts, name, theta0, theta_g0, gains):
        from ..examples._common import MIXING

        st = self.setup
        cfg = dict(T=np.asarray(st.T, dtype=float) if st.T is not None else None, P=np.eye(len(st.params)),
                   **DEFAULT_GAINS[name])
        cfg.update(gains)
        if cfg["T"] is None:
            raise ValueError("T: the model has no default T; give T (q x p)")
        if name in ("gd", "ngd"):
            cfg["theta_g0"] = np.zeros(parts["p"]) if theta_g0 is None else theta_g0
        elif theta_g0 is not None:
            if name == "drem":
                raise ValueError("theta_g0: the DREM estimator has no theta_g0 (its extension starts at 0)")
            cfg["theta_g0"] = theta_g0
        return MIXING[name](G=parts["G"], G_jacobian=parts["GJ"], theta0=theta0, **cfg)

    # ------------------------------------------------------------------ one run

    def __call__(self, index: int, point: dict, *, noise_free: bool = False, engine: str | None = None) -> dict:
        from ..simulate import simulate

        st = self.setup
        parts = self._parts()
        kw = dict(point)
        s = {k: kw.pop(k, v) for k, v in self.defaults.items()}
        if s["t_final"] is None:
            raise ValueError("t_final: a model run needs t_final")
        t_final = float(s["t_final"])
        theta = vector(st, "theta", kw, None)
        if not np.all(np.isfinite(theta)):
            raise ValueError(f"theta: no true value for {[n for n, v in zip(st.params, theta) if np.isnan(v)]}")
        theta0 = vector(st, "theta0", kw, st.theta_probe)
        x0 = vector(st, "x0", kw, np.zeros(len(st.states)))
        lam = kw.pop("lam", DEFAULT_FILTER)
        theta_g0 = kw.pop("theta_g0", None)
        x_bound = kw.pop("x_bound", None)
        method = kw.pop("method", None)
        dt = kw.pop("dt", None)
        name = "lsd" if s["estimator"] == "default" else s["estimator"]
        if name not in DEFAULT_GAINS:
            raise ValueError(f"estimator: a model run takes one of {sorted(DEFAULT_GAINS)} or 'default', got {name!r}")
        noise = None
        if not noise_free and s["snr_db"] is not None and math.isfinite(float(s["snr_db"])):
            if self.rms is None:
                raise ValueError("snr_db: the noise scale (RMS of the noise-free run) was not computed")
            seed = point_seed(self.seed, index) if s["noise_seed"] is None else int(s["noise_seed"])
            noise = BandLimitedNoise(self.rms / 10 ** (float(s["snr_db"]) / 20), t_final=t_final,
                                     rate=float(s["noise_rate"]), seed=seed)
        closed = st.controller is not None
        choice = engine or s["engine"]
        if choice == "auto":
            fast_ok = closed and name in FAST_ESTIMATORS and noise is None and x_bound is None and dt is None
            engines = ("fast", "scipy") if fast_ok else ("scipy",)
        else:
            engines = (choice,)
        reg = self._regression(parts, lam)
        sources = None if st.source_values is None else np.asarray(st.source_values, dtype=float)

        def attempt(eng):
            est = self._estimator(parts, name, theta0, theta_g0, kw)
            opts = {}
            if eng == "scipy":
                opts = dict(rtol=s["rtol"], atol=s["atol"], x_bound=x_bound, measurement_noise=noise)
            elif dt is not None:
                opts["dt"] = dt
            return simulate(parts["plant"], reg, est, parts["ctrl"], theta=theta, x0=x0, t_final=t_final,
                            sources=sources, n_points=int(s["n_points"]), theta_true_estimate=theta,
                            settings=dict(model=st.name, estimator=name), method=method, engine=eng, **opts)

        r = run_engines(engines, attempt)
        return r if noise_free else outcomes_of(r, tol=self.tol, truth=theta, t_final=t_final, names=st.params)


def model_noise_rms(spec: SweepSpec) -> list:
    """RMS of each state along the noise-free run of the spec's first point (LSODA): the scale of ``sigma``."""
    point = {k: v for k, v in spec.point(0).items() if k not in NOISE_AXES}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = ModelRun(spec)(0, point, noise_free=True, engine="scipy")
    if ref.status < 0:
        raise ValueError(f"snr_db: the noise-free reference run of model {spec.model_setup.name!r} failed: "
                         f"{ref.message}")
    return np.sqrt(np.mean(ref.x ** 2, axis=0)).tolist()
