"""Integral action with a dynamic certainty-equivalent controller (remark P1): a first-order plant under a load.

Plant (e.g. a thermal mass, or an RC node fed by a current ``u``), states
``x`` (scalar), unknown ``theta = (theta1, theta2)`` (capacity, conductance),
and a constant load ``E`` on a second port::

    theta1 x' = -theta2 x + u + E,        ports u_p = (u, E), y_p = (x, x)

Power balance (A3): ``S = theta1 x^2 / 2``, ``d = theta2 x^2``, ``s = (u + E) x``
(known: ``b_s = u_p^T y_p``, the power the estimator's sensor measures on both
ports); so ``phi_S = x^2 / 2``, ``phi_d = x^2``, ``G(theta) = (theta1, theta2)``
(p = q = 2, ``T = I``: ``W = theta`` is monotone).

The known-parameter law of A5 is designed for the nominal, unloaded plant
(``E = 0``); the load is not known to the controller:

* static (Proposition 3): ``u = beta(x, theta_hat) = theta2_hat x* - k (x - x*)``. Under the load
  it settles at ``x - x* = E / (theta2 + k)`` even with ``theta_hat = theta``;
* dynamic (remark P1, :class:`~powerbalance.control.DynamicController`): PI,
  ``xc' = x - x*``, ``u = theta2_hat x* - k (x - x*) - ki xc``; at the equilibrium
  ``x = x*`` and ``xc = E / ki`` whatever the estimate. With ``theta_hat = theta``
  the error obeys ``theta1 e'' + (theta2 + k) e' + ki e = 0`` (poles -2, -4 here).

Defaults: ``theta = (0.5, 1)``, ``E = 1.5``, ``x* = 2``, ``k = 2``, ``ki = 4``;
G+D with ``gamma_g = 100``, ``gamma = 50``, ``lam = 10``, ``theta_hat(0) = (1, 2)``,
``theta_g(0) = 0``; ``x(0) = 0``; ``t_final = 20``.
"""

from __future__ import annotations

import numpy as np

from ..control import CertaintyEquivalentController, DynamicController
from ..estimators import GDEstimator
from ..model import Plant, PowerBalance
from ..regression import PBEP
from ..simulate import simulate as _simulate

THETA = np.array([0.5, 1.0])
E_LOAD = 1.5
X_STAR = 2.0
K_P = 2.0
K_I = 4.0
GD = dict(T=np.eye(2), P=np.eye(2), gamma_g=100.0, gamma=50.0, theta0=np.array([1.0, 2.0]), theta_g0=np.zeros(2))


def f(x, theta):
    """Drift of ``theta1 x' = -theta2 x + u + E``."""
    return np.array([-theta[1] * x[0] / theta[0]])


def g(x, theta):
    """Input matrix for ``u_p = (u, E)``."""
    return np.array([[1.0 / theta[0], 1.0 / theta[0]]])


def h(x, theta):
    """Port outputs conjugate to ``(u, E)``: both ports see ``x``."""
    return np.array([x[0], x[0]])


def G(theta):
    """``G(theta) = (theta1, theta2)``, eq. (calg)."""
    return np.array([theta[0], theta[1]])


def G_jacobian(theta):
    return np.eye(2)


def b_s(x, u_p, y_p):
    """Supply ``s = u_p^T y_p = (u + E) x`` (known)."""
    return u_p[0] * y_p[0] + u_p[1] * y_p[1]


def phi_S(x):
    return np.array([0.5 * x[0] ** 2])


def G_S(theta):
    return np.array([theta[0]])


def phi_d(x):
    return np.array([x[0] ** 2])


def G_d(theta):
    return np.array([theta[1]])


plant = Plant(f, g, h=h, n=1, m=1, n_p=2, q=2, theta=THETA, state_names=["x"], param_names=["theta1", "theta2"],
              port_names=["u", "E"])
power_balance = PowerBalance(q=2, n=1, n_p=2, b_s=b_s, phi_S=phi_S, G_S=G_S, phi_d=phi_d, G_d=G_d, theta=THETA)


def pbep(lam=10.0) -> PBEP:
    """The PBEP of Proposition 1: ``Y = F[(u + E) x]``, ``Omega = (pF[x^2 / 2], F[x^2])``."""
    return PBEP(power_balance, lam)


def beta(x, theta, t):
    """Static law for the unloaded plant: ``u = theta2 x* - k (x - x*)``."""
    return np.array([theta[1] * X_STAR - K_P * (x[0] - X_STAR)])


def f_c(t, x, xc, theta):
    """Integrator of the PI law: ``xc' = x - x*``."""
    return np.array([x[0] - X_STAR])


def h_c(t, x, xc, theta):
    """PI law: ``u = theta2 x* - k (x - x*) - ki xc``."""
    return np.array([theta[1] * X_STAR - K_P * (x[0] - X_STAR) - K_I * xc[0]])


def controller(kind: str = "pi"):
    """The static (``"static"``) or the PI (``"pi"``) certainty-equivalent controller."""
    if kind == "static":
        return CertaintyEquivalentController(beta, m=1, x_star=[X_STAR])
    if kind == "pi":
        return DynamicController(f_c, h_c, n_c=1, x_star=[X_STAR], names=["integral of x - x*"])
    raise ValueError(f"kind: expected 'static' or 'pi', got {kind!r}")


def simulate(kind: str = "pi", *, t_final: float = 20.0, x0=(0.0,), load: float = E_LOAD, theta0=None, lam=10.0,
             **kwargs):
    """Closed loop with the G+D estimator and the static or the PI controller (either engine, default auto).

    Parameters
    ----------
    kind : {"static", "pi"}
    t_final : float
    x0 : array_like (1,)
    load : float
        The constant load ``E``.
    theta0 : array_like (2,), optional
        ``theta_hat(0)``, default (1, 2).
    lam : float
        Filter ``F = lam / (p + lam)``.
    **kwargs
        Options of :func:`powerbalance.simulate` (``rtol``, ``n_points``, ``stall``, ...).

    Returns
    -------
    SimulationResult
        ``result.xc`` holds the integrator state for ``kind="pi"``.
    """
    gains = dict(GD)
    if theta0 is not None:
        gains["theta0"] = theta0
    est = GDEstimator(G=G, G_jacobian=G_jacobian, **gains)
    settings = dict(example="integral", controller=kind, load=float(load), kp=K_P, ki=K_I, x_star=X_STAR)
    return _simulate(plant, pbep(lam), est, controller(kind), theta=THETA, x0=x0, t_final=t_final,
                     sources=[float(load)], theta_true_estimate=THETA, settings=settings, **kwargs)
