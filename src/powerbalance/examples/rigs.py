"""Test rigs for identification from logs: three dissipative systems and a synthetic-log maker.

Each rig is a model file shipped in ``examples/models/<name>.toml`` (read by
:func:`powerbalance.load_model`), excited open loop by a
Schroeder multisine (:func:`powerbalance.multisine`) and logged at 1 kHz;
:func:`make_log` simulates it tightly (DOP853, rtol 1e-11) and adds white
Gaussian noise to every measured state at a chosen SNR
(``sigma_i = std(x_i) 10^(-SNR/20)``).

* ``"duffing"`` -- hardening spring and viscous damper:
  ``S = m v^2/2 + k q^2/2 + k3 q^4/4``, ``d = c v^2``, ``s = u v``; ``G = (m, k, k3, c)``.
* ``"pendulum"`` -- parameters entering as products in the storage:
  ``S = m l^2 w^2/2 + m g l (1 - cos phi)``, ``d = b w^2``, ``s = u w``;
  ``G = (m l^2, m l, b)``, ``theta = (m, l, b)`` by the second stage.
* ``"friction"`` -- a rotor on a torsion spring with viscous and smoothed
  Coulomb friction, a dissipation that is not quadratic:
  ``S = J w^2/2 + k q^2/2``, ``d = c w^2 + f_c w tanh(w / eps)`` (``eps = 0.05`` known), ``s = u w``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["Rig", "RIGS", "rig", "make_log"]

GRAVITY = 9.81
EPS_COULOMB = 0.05


@dataclass(frozen=True)
class Rig:
    """A test system: the model builder, its true parameters, initial state and excitation."""

    name: str
    theta: dict
    x0: tuple
    band: tuple
    amplitude: float
    description: str

    def model(self, numba: bool = True):
        """The rig as a :class:`~powerbalance.DissipativeModel` (cached)."""
        return _model(self.name, numba)


RIGS = {
    "duffing": Rig("duffing", {"m": 1.5, "k": 4.0, "k3": 2.0, "c": 0.4}, (0.2, 0.0), (0.05, 2.0), 6.0,
                   "Duffing oscillator, linear G"),
    "pendulum": Rig("pendulum", {"m": 0.8, "l": 0.6, "b": 0.15}, (0.1, 0.0), (0.05, 1.5), 3.0,
                    "pendulum, G = (m l^2, m l, b): products of parameters in the storage"),
    "friction": Rig("friction", {"J": 0.5, "k": 2.0, "c": 0.2, "fc": 0.3}, (0.0, 0.0), (0.05, 2.0), 3.0,
                    "rotor with viscous + smoothed Coulomb friction: non-quadratic dissipation"),
}


def rig(name: str) -> Rig:
    """The rig called ``name`` (one of :data:`RIGS`)."""
    if name not in RIGS:
        raise ValueError(f"rig: expected one of {sorted(RIGS)}, got {name!r}")
    return RIGS[name]


@lru_cache(maxsize=None)
def _model(name: str, numba: bool):
    from importlib.resources import files

    from ..modelfile import load_model

    return load_model(files("powerbalance") / "examples" / "models" / f"{name}.toml", numba=numba)


def _true_rhs(name: str, theta: dict):
    if name == "duffing":
        m, k, k3, c = (theta[s] for s in ("m", "k", "k3", "c"))
        return lambda x, u: np.array([x[1], (u - c * x[1] - k * x[0] - k3 * x[0] ** 3) / m])
    if name == "pendulum":
        m, l, b = (theta[s] for s in ("m", "l", "b"))
        return lambda x, u: np.array([x[1], (u - b * x[1] - m * GRAVITY * l * np.sin(x[0])) / (m * l * l)])
    J, k, c, fc = (theta[s] for s in ("J", "k", "c", "fc"))
    return lambda x, u: np.array([x[1], (u - c * x[1] - fc * np.tanh(x[1] / EPS_COULOMB) - k * x[0]) / J])


def make_log(name: str, *, snr_db: float | None = None, seed: int = 0, t_final: float = 60.0,
             rate: float = 1000.0, theta: dict | None = None, jitter: float = 0.0):
    """A synthetic log of rig ``name``: columns ``t``, the states, the control.

    Parameters
    ----------
    name : str               one of :data:`RIGS`
    snr_db : float or None   white Gaussian noise on every state at this SNR (None: noise-free)
    seed : int               noise (and jitter) seed
    t_final, rate : float    length (s) and sampling rate (Hz)
    theta : dict, optional   true parameters (default the rig's)
    jitter : float           relative jitter of the time stamps (0: uniform)

    Returns
    -------
    pandas.DataFrame
    """
    import pandas as pd

    r = rig(name)
    th = tuple(sorted((r.theta if theta is None else theta).items()))
    t, x, u = _clean(name, float(t_final), float(rate), th, float(jitter), int(seed) if jitter else 0)
    rng = np.random.default_rng(seed)
    if snr_db is not None:
        sigma = x.std(axis=0) * 10.0 ** (-float(snr_db) / 20.0)
        x = x + rng.standard_normal(x.shape) * sigma
    model = r.model()
    cols = {"t": t.copy()}
    for k, s in enumerate(model.states):
        cols[str(s)] = x[:, k]
    cols[str(model.controls[0])] = u.copy()
    return pd.DataFrame(cols)


@lru_cache(maxsize=32)
def _clean(name, t_final, rate, theta_items, jitter, jitter_seed):
    from scipy.integrate import solve_ivp

    from ..inputs import multisine

    r = rig(name)
    excitation = multisine(t_final, band=r.band, amplitude=r.amplitude)
    N = int(round(t_final * rate)) + 1
    t = np.linspace(0.0, t_final, N)
    if jitter:
        rng = np.random.default_rng(10_000 + jitter_seed)
        t[1:-1] += jitter / rate * rng.uniform(-1.0, 1.0, N - 2)
    rhs = _true_rhs(name, dict(theta_items))
    sol = solve_ivp(lambda tt, x: rhs(x, float(excitation.signal(tt)[0])), (0.0, t_final), np.array(r.x0, float),
                    method="DOP853", t_eval=t, rtol=1e-11, atol=1e-12)
    if not sol.success:
        raise RuntimeError(f"make_log: simulation of {name} failed: {sol.message}")
    return t, sol.y.T.copy(), excitation.sample(t)[:, 0].copy()
