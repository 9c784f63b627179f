"""Electrical circuit of §5.2, eq. (circuit): the standard scheme fails, G+D succeeds.

States ``x = (x1, x2)`` (inductor current, capacitor voltage), unknown
``theta = (theta1, theta2)`` (inductance, with capacitance ``theta1^alpha``,
and load resistance), known source ``E`` and exponent ``alpha``::

    theta1 x1'        = -x2 u + E
    theta1^alpha x2'  = -theta2 x2 + x1 u,        ports u_p = (u, E), y_p = (0, x1)

Power balance (A3): ``S = (theta1 x1^2 + theta1^alpha x2^2) / 2``,
``d = theta2 x2^2``, ``s = E x1``; so ``phi_S = (x1^2, x2^2) / 2``,
``G_S = (theta1, theta1^alpha)``, ``phi_d = x2^2``, ``G_d = theta2``,
``b_s = E x1`` and ``G(theta) = (theta1, theta1^alpha, theta2)`` (p = 3, q = 2).
(The paper labels ``col(theta1, theta1^alpha)`` as ``G_s``; from the storage
function it is ``G_S``.)

Controller (eq. (beta2)): ``u = -kp (theta2 kappa^2 / E x2 - kappa x1) + E / kappa``
regulates ``x2`` to ``kappa``, with ``x1* = theta2 kappa^2 / E``.

Standard LRE (Proposition 2): ``Y = pF[x]``,
``Omega^T = F[[-x2 u + E, 0, 0], [0, x1 u, -x2]]``,
``Theta = (1/theta1, 1/theta1^alpha, theta2/theta1^alpha)``.

Defaults and why
----------------
The paper gives the parameters and gains (``theta = (1, 1.5)``, ``E = 15``,
``alpha = 2``, ``kp = 10``, ``kappa = 15``; G+D ``gamma_g = 100``,
``gamma = 50``, ``lam = 10``, ``P = I``, ``T = [[1,0,0],[0,0,1]]``; gradient
``gamma = 30``) but no initial conditions, and not how the controller gets
``theta2`` from ``Theta``. The defaults here are the natural setting under
which the run reproduces the reported ``Theta_hat -> (1.00, 0.17, 0.25)``:

* ``x(0) = 0`` for both schemes; filters started exactly (see
  :mod:`powerbalance.filters`);
* gradient: ``Theta_hat(0) = 0`` and ``theta2_hat = Theta3_hat / Theta1_hat^alpha``
  (i.e. ``theta1_hat = 1 / Theta1_hat`` and ``theta2_hat = Theta3_hat theta1_hat^alpha``),
  with ``Theta1_hat`` floored at ``1e-3`` so the map is defined at the start;
* G+D: ``theta_g0 = 0``, ``theta0 = (0.5, 0.5)``; ``t_final = 20`` s.

The recovery ``Theta3 / Theta2`` would *not* reproduce the paper: the
(Theta2, Theta3) regressor becomes parallel to (1.5, -1) at any equilibrium,
so the unexcited error direction is (1, 1.5) and the ratio of the estimates
goes to 1.5 whatever happens, and the loop then regulates. G+D from
``x(0) = 0`` converges for ``theta2_hat(0) <= 1`` and stalls (Delta ~ 1e-3)
from larger starts; this is the paper's estimator, not a numerical artefact.

Example settings of the other estimators (``simulate("lsd" | "drem" | "ngd" | "ivlsd" | "default")``)
---------------------------------------------------------------------------------------------------
Same ``T``, ``P``, ``theta_hat(0)`` and second-stage gain ``gamma = 50`` as G+D;
chosen on six corner starts, then measured on the grids of BENCHMARKS.md
("Robustness (issue 4)"):

* ``"lsd"`` (the recommended ``"default"`` without measurement noise): ``f0 = 1e4``, no forgetting. Then
  ``1 / f0 = 1e-4`` is far below the transient's excitation (``Omega_3 ~ 225``)
  and far above the rounding floor of ``M = int Omega Omega^T``
  (``eps |M| ~ 1e-10``, so ``f0`` up to ~1e7 is safe); converges from every
  start of both grids.
* ``"drem"``: ``a = 0`` (pure integral: with forgetting ``a > 0`` the
  transient's excitation is forgotten and it stalls from every start),
  ``mu = 1``, ``scale = 30``; ``Delta`` then grows without bound
  (~1e5 at 20 s), which a stiff integrator and the exact sampled step absorb.
* ``"ngd"``: ``gamma_g = 1e4``, ``mu = 1`` (first-stage rates at most 1e4 1/s
  instead of G+D's 5e6); it stalls where G+D stalls: a faster gradient first
  stage makes ``Phi`` follow the turning regressor instead of decaying.
* ``"ivlsd"`` (:class:`~powerbalance.IVLSDEstimator`; what ``"default"`` runs when
  ``measurement_noise`` is given): LS+D's settings plus :data:`IVLSD_EXTRA`, on the
  filter :data:`IVLSD_FILTER` ``F2' = 25/(p+5)^2`` (not the default ``lam = 10``) unless
  ``lam`` is given; chosen in ``benchmarks/bench_online_noise.py``. ``T`` may move
  along ``T_span`` (``T G = (theta1 + c theta1^2, theta2)``, ``0 <= c <= 10``, chosen
  from the data), the auxiliary model follows ``theta_hat`` low-passed with
  ``tau_m = 1`` s and clipped to ``[0.05, 10]^2`` (``f`` divides by ``theta1^alpha``),
  ``psi`` starts at ``1e4`` and decays with ``tau_psi = 0.3`` s (the first ~0.5 s
  from ``x(0) = 0`` hold mostly noise), and ``theta_hat`` is projected onto
  ``theta_hat >= 0`` where that ``T`` family is monotone. Under noise it is
  consistent where LS+D is biased (4 seeds: worst 0.7 % / 0.16 % at 40 dB, 7.5 % /
  1.6 % at 20 dB; LS+D with ``F1``: 50 % / 1.4e4 %); noise-free it converges from
  120/121 (theta grid) and 121/121 (x0 grid) starts, ~15x slower than LS+D (median time
  to 1 % 4.65 s and 1.4 s against 0.3 s and 0.15 s): the instruments come from a model
  that is wrong while ``theta_hat`` is. It misses ``theta_hat(0) = (0, 1.5)``: with the
  exact ``theta_hat2`` the loop regulates at once, ``Delta`` stays ~0.03 and
  ``theta_hat1`` is 0.72 at 20 s (0.96 at 40 s). ``engine="scipy"`` only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..estimators import Box
from ..model import Plant, PowerBalance
from ..regression import PBEP, StandardLRE
from ._common import Example

THETA1, THETA2 = 1.0, 1.5
E_SOURCE = 15.0
ALPHA = 2.0
KP = 10.0
KAPPA = 15.0
RECOVERY_FLOOR = 1e-3

THETA = np.array([THETA1, THETA2])
X_STAR = np.array([THETA2 * KAPPA ** 2 / E_SOURCE, KAPPA])


@njit(cache=True)
def f(x, theta):
    """Drift of eq. (circuit) solved for ``x'``."""
    return np.array([0.0, -theta[1] * x[1] / theta[0] ** ALPHA])


@njit(cache=True)
def g(x, theta):
    """Input matrix for ``u_p = (u, E)``."""
    out = np.empty((2, 2))
    out[0, 0] = -x[1] / theta[0]
    out[0, 1] = 1.0 / theta[0]
    out[1, 0] = x[0] / theta[0] ** ALPHA
    out[1, 1] = 0.0
    return out


@njit(cache=True)
def h(x, theta):
    """Port outputs conjugate to ``(u, E)``: the ideal transformer absorbs no power."""
    return np.array([0.0, x[0]])


@njit(cache=True)
def G(theta):
    """``G(theta) = (theta1, theta1^alpha, theta2)``, eq. (calg)."""
    return np.array([theta[0], theta[0] ** ALPHA, theta[1]])


@njit(cache=True)
def G_jacobian(theta):
    J = np.zeros((3, 2))
    J[0, 0] = 1.0
    J[1, 0] = ALPHA * theta[0] ** (ALPHA - 1.0)
    J[2, 1] = 1.0
    return J


@njit(cache=True)
def C(theta):
    """Overparameterisation ``Theta = (1/theta1, 1/theta1^alpha, theta2/theta1^alpha)``."""
    return np.array([1.0 / theta[0], 1.0 / theta[0] ** ALPHA, theta[1] / theta[0] ** ALPHA])


@njit(cache=True)
def beta(x, theta, t):
    """Eq. (beta2): ``u = -kp (theta2 kappa^2 / E x2 - kappa x1) + E / kappa``."""
    return np.array([-KP * (theta[1] * KAPPA ** 2 / E_SOURCE * x[1] - KAPPA * x[0]) + E_SOURCE / KAPPA])


@njit(cache=True)
def recover(Theta):
    """``theta`` from ``Theta_hat``: ``theta1 = 1/Theta1``, ``theta2 = Theta3 theta1^alpha``."""
    c = max(Theta[0], RECOVERY_FLOOR)
    return np.array([1.0 / c, Theta[2] / c ** ALPHA])


# power balance pieces
@njit(cache=True)
def b_s(x, u_p, y_p):
    """Supply rate ``s = E x1`` (known part)."""
    return u_p[1] * y_p[1]


@njit(cache=True)
def phi_S(x):
    return np.array([0.5 * x[0] ** 2, 0.5 * x[1] ** 2])


@njit(cache=True)
def G_S(theta):
    return np.array([theta[0], theta[0] ** ALPHA])


@njit(cache=True)
def phi_d(x):
    return np.array([x[1] ** 2])


@njit(cache=True)
def G_d(theta):
    return np.array([theta[1]])


# standard LRE pieces (A6)
@njit(cache=True)
def w_f(x):
    out = np.zeros((2, 3))
    out[1, 2] = -x[1]
    return out


@njit(cache=True)
def phi_g(x):
    out = np.zeros((2, 2, 3))
    out[0, 0, 0] = -x[1]
    out[0, 1, 0] = 1.0
    out[1, 0, 1] = x[0]
    return out


plant = Plant(f, g, h=h, n=2, m=1, n_p=2, q=2, theta=THETA)
power_balance = PowerBalance(q=2, n=2, n_p=2, b_s=b_s, phi_S=phi_S, G_S=G_S, phi_d=phi_d, G_d=G_d, theta=THETA)


def pbep(lam=10.0) -> PBEP:
    """The PBEP of Proposition 1 for the circuit: ``Y = E F[x1]``, ``Omega = (pF[phi_S], F[x2^2])``."""
    return PBEP(power_balance, lam)


def standard_lre(lam=10.0) -> StandardLRE:
    """The standard LRE of Proposition 2 for the circuit."""
    return StandardLRE(w_f=w_f, phi_g=phi_g, C=C, n=2, n_p=2, n_w=3, q=2, filter=lam, theta=THETA)


#: The example's LS+D settings (``simulate("lsd")``, and ``"default"`` without measurement noise).
LSD = dict(T=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), P=np.eye(2), f0=1e4, gamma=50.0,
           theta0=np.array([0.5, 0.5]))
#: IV-LS+D's settings beyond LS+D's (``simulate("ivlsd")``, and ``"default"`` with measurement noise).
IVLSD_EXTRA = dict(T_span=[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], c_max=[10.0, 0.0], tau_m=1.0, psi0=1e4, tau_psi=0.3,
                   model_lower=[0.05, 0.05], model_upper=[10.0, 10.0], projection=Box([0.0, 0.0], [np.inf, np.inf]))
#: IV-LS+D's filter, ``F2' = 25/(p+5)^2`` (numerator, denominator).
IVLSD_FILTER = ([25.0], [1.0, 10.0, 25.0])

EXAMPLE = Example(
    name="circuit", plant=plant, theta=THETA, beta=beta, G=G, G_jacobian=G_jacobian, C=C,
    pbep=pbep, standard_lre=standard_lre, recover=recover,
    x0=np.zeros(2), t_final=20.0, lam=10.0,
    gd=dict(T=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), P=np.eye(2), gamma_g=100.0, gamma=50.0,
            theta0=np.array([0.5, 0.5]), theta_g0=np.zeros(3)),
    gradient=dict(gamma=30.0, theta0=np.zeros(3)),
    lsd=LSD, ivlsd=dict(LSD, **IVLSD_EXTRA), ivlsd_lam=IVLSD_FILTER,
    drem=dict(T=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), P=np.eye(2), a=0.0, mu=1.0, scale=30.0, gamma=50.0,
              theta0=np.array([0.5, 0.5])),
    ngd=dict(T=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), P=np.eye(2), gamma_g=1e4, mu=1.0, gamma=50.0,
             theta0=np.array([0.5, 0.5]), theta_g0=np.zeros(3)),
    sources=np.array([E_SOURCE]), x_star=X_STAR,
    notes=dict(E=E_SOURCE, alpha=ALPHA, kp=KP, kappa=KAPPA,
               recovery="theta2_hat = Theta3_hat / max(Theta1_hat, 1e-3)**alpha"),
    study_grids={
        "theta": dict(what="theta_hat(0) on an n x n grid over [0, 3]^2, x(0) = 0, theta_g0 = 0",
                      axes=[("theta_hat1(0)", 0.0, 3.0), ("theta_hat2(0)", 0.0, 3.0)]),
        "x0": dict(what="x(0) on an n x n grid over [0, 45] x [0, 30] (set point (22.5, 15)), theta_hat(0) = (0.5, 0.5)",
                   axes=[("x1(0)", 0.0, 45.0), ("x2(0)", 0.0, 30.0)]),
    },
    study_start=lambda grid, a, b: dict(theta0=np.array([a, b])) if grid == "theta" else dict(x0=np.array([a, b])),
    x_bound=1e4, study_engines=("fast", "scipy"), gradient_theta1_floor=0.3,
    symbols=dict(
        gd=[(r"$\hat\theta_1$", r"$\theta_1$"), (r"$\hat\theta_2$", r"$\theta_2$")],
        gd_axis=r"$\hat\theta_1$ [H],  $\hat\theta_2$ [$\Omega$]",
        gradient=[(r"$\hat\Theta_1$", r"$\Theta_1 = 1/\theta_1$"),
                  (r"$\hat\Theta_2$", r"$\Theta_2 = 1/\theta_1^{\alpha}$"),
                  (r"$\hat\Theta_3$", r"$\Theta_3 = \theta_2/\theta_1^{\alpha}$")],
        gradient_axis=r"$\hat\Theta$",
        x=[(r"$x_1$", r"$x_1^* = \theta_2\kappa^2/E$", "inductor current $x_1$ [A]"),
           (r"$x_2$", r"$\kappa$", "capacitor voltage $x_2$ [V]")],
        u=r"transformer ratio $u$",
    ),
)


def simulate(estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
             engine: str | None = None, **kwargs):
    """Closed-loop run of the circuit with the G+D (``"gd"``) or the gradient (``"gradient"``) scheme.

    Defaults reproduce the paper's Figs. 2-5 (see the module docstring).

    Parameters
    ----------
    estimator : {"gd", "gradient", "lsd", "drem", "ngd", "ivlsd", "default"}
        ``"default"`` is the recommended estimator: ``"lsd"`` without
        ``measurement_noise``, ``"ivlsd"`` with it (LS+D is biased under
        measurement noise, errors in variables; IV-LS+D is consistent, and
        noise-free LS+D converges ~15x faster). ``settings["estimator"]`` records
        the choice, ``settings["estimator_requested"]`` the request.
    t_final : float, default 20
    x0 : array_like (2,), default (0, 0)
    theta0 : array_like
        ``theta_hat(0)`` (2,) for G+D, default (0.5, 0.5); ``Theta_hat(0)`` (3,)
        for the gradient, default 0.
    theta_g0 : array_like (3,), default 0 (G+D, normalised G+D, LS+D)
    lam : float or filter, default 10 (``"ivlsd"``: ``F2' = 25/(p+5)^2``, :data:`IVLSD_FILTER`)
    engine : {"auto", "scipy", "fast"}, optional
        Default ``"auto"`` (:class:`powerbalance.solvers.AutoSolver`, see
        :func:`powerbalance.simulate`): the compiled engine when its driver and
        this loop's model are compiled on this machine (or once its scipy runs in
        this process have taken as long as compiling it), else scipy; ``"fast"`` does not run ``"ivlsd"``
        (ValueError), ``"auto"`` runs it with scipy. ``solver=`` (a
        :class:`powerbalance.solvers.Solver` with its options) may replace
        ``engine`` and the integrator options.
    **kwargs
        Gains (``gamma``, ``gamma_g``, ``T``, ``P``, ``f0``, ``beta``, ``a``, ``mu``,
        ``scale``, ``projection``, and IV-LS+D's ``T_span``, ``c_max``, ``tau_m``, ... as the
        estimator takes them), integrator options
        (``method``, ``rtol``, ``atol``, ``n_points``) and ``measurement_noise``,
        ``noisy_control``, ``stall``, ``x_bound`` (see :func:`powerbalance.simulate`).

    Returns
    -------
    SimulationResult
    """
    return EXAMPLE.simulate(estimator, t_final=t_final, x0=x0, theta0=theta0, theta_g0=theta_g0, lam=lam,
                            engine=engine, **kwargs)


def symbolic_model(*, numba: bool = True):
    """The circuit of eq. (circuit) built with the symbolic front-end (:class:`powerbalance.DissipativeModel`).

    Storage, dissipation, supply and dynamics are written as in §5.2; the
    separation ``G = (theta1, theta1^alpha, theta2)``, the PBEP and the
    standard LRE with ``Theta = (1/theta1, 1/theta1^alpha, theta2/theta1^alpha)``
    are derived from them (a test checks that they equal the hand-written
    functions of this module along a simulation).

    Returns
    -------
    DissipativeModel
    """
    import sympy as sp

    from ..symbolic import DissipativeModel

    x1, x2, u, E = sp.symbols("x1 x2 u E")
    t1, t2 = sp.symbols("theta1 theta2", positive=True)
    a = sp.Symbol("alpha")
    return DissipativeModel(
        states=[x1, x2], controls=[u], sources=[E], params=[t1, t2], constants={a: ALPHA},
        storage=(t1 * x1 ** 2 + t1 ** a * x2 ** 2) / 2, dissipation=t2 * x2 ** 2, supply=E * x1,
        dynamics=[(-x2 * u + E) / t1, (-t2 * x2 + x1 * u) / t1 ** a], outputs=[0, x1],
        domain={x1: (0.0, 30.0), x2: (0.0, 20.0), E: (10.0, 20.0)}, numba=numba, name="circuit")
