"""LTI port-Hamiltonian system of §5.1, eq. (phsys).

::

    x' = [[0, -a], [a, 0]] x + [theta, theta^2]^T u,     y_p = [theta, theta^2] x

with ``a`` known and ``theta`` unknown. Storage ``S = |x|^2 / 2`` (no
parameter, ``b_S = S``), no dissipation, supply ``s = u y_p = (u x)^T G_s``
with ``G_s(theta) = (theta, theta^2)``. Hence the PBEP ``Y = -pF[|x|^2/2]``,
``Omega = -F[u x]``; ``T = [1, 0]``, ``P = 1`` make ``T G = theta`` monotone
with ``rho = 1``. Controller ``beta(x, theta) = -x1 / theta - x2``.

Standard LRE: ``Y = pF[x] - F[(-a x2, a x1)]``, ``Omega = F[u] I_2``,
``Theta = (theta, theta^2)``; the gradient converges iff ``F[u]`` is not
square integrable, which regulation prevents.

Defaults and why
----------------
The paper gives no values and shows no simulation. Chosen here:
``a = 5``, ``theta = 2``, ``x(0) = (0, 1)``, ``theta_hat(0) = 4`` (gradient:
``Theta_hat(0) = G(4) = (4, 16)``), ``theta_g0 = 0``, ``lam = 10``,
``gamma_g = 1000`` and the same ``gamma = 10`` for both schemes,
``t_final = 20`` s. Measured with LSODA at tolerance 1e-10: G+D reaches
``|theta_hat - theta| < 1e-6`` by t = 2.1 s (``Delta -> 0.91``); the
gradient freezes at ``theta_hat = 3.0014`` once ``u -> 0``
(``int F[u]^2 dt = 0.069``, so the error limit is
``e0 exp(-gamma * 0.069)``). The contrast is visible only for moderate
gradient gains (gamma <~ 25): at gamma = 100 the leftover error is ~1e-3.
From ``x(0) = (1, 0)`` G+D is less robust (``Delta`` settles at 0.48 and
it stalls for some starts). ``theta_hat`` stays between 2 and 4 in both
schemes, away from the singularity of ``beta`` at 0.

Example settings of the other estimators (``simulate("lsd" | "drem" | "ngd" | "ivlsd" | "default")``)
---------------------------------------------------------------------------------------------------
Same ``T``, ``P``, ``theta_hat(0) = 4`` and ``gamma = 10`` as G+D, and a projection
onto ``theta_hat >= 0.1`` (:class:`~powerbalance.estimators.Box`) that keeps
``beta = -x1 / theta_hat - x2`` defined whatever the noise does; chosen on a
5 x 5 grid, measured in BENCHMARKS.md ("Robustness (issue 4)"):

* ``"lsd"`` (the recommended ``"default"`` without measurement noise): ``f0 = 1e6``. The excitation
  scales as ``|x(0)|^4`` (``Omega = -F[u x]``); ``1 / f0 = 1e-6`` lets starts
  with smaller ``|x(0)|`` converge (with ``f0 = 1e4`` it stalls from ``|x(0)| = 0.1``);
* ``"drem"``: ``a = 0``, ``mu = 1``, ``scale = 1000`` (``Delta = det(1000 Omega_e)``:
  the transient's ``int Omega Omega^T`` is ~1e-3..1);
* ``"ngd"``: ``gamma_g = 1000`` (G+D's), ``mu = 1``.
* ``"ivlsd"`` (:class:`~powerbalance.IVLSDEstimator`; what ``"default"`` runs when
  ``measurement_noise`` is given): LS+D's settings (with its projection) plus
  :data:`IVLSD_EXTRA`: ``T`` moves along ``T_span`` (``theta + c theta^2``,
  ``0 <= c <= 10``, chosen from the data), the auxiliary model follows
  ``theta_hat`` low-passed with ``tau_m = 1`` s and clipped to ``theta_m >= 0.1``,
  ``f0 = 1e7``; filter ``F1`` (the default ``lam = 10``). With LS+D's ``f0 = 1e6``
  it missed 2 of 120 x0 starts (``x(0) = (+-0.2, 0)``: the instrumented moment is
  weaker there, ``Delta`` ~0.085 at 20 s); with ``f0 = 1e7`` it converges from
  121/121 (theta grid) and 120/120 (x0 grid) starts, median time to 1 % 0.35 s and
  0.4 s (LS+D 0.6 s, 0.65 s). Under noise (4 seeds) it ends within 0.35 % at 40 dB
  and 3.5 % at 20 dB; LS+D is as accurate on §5.1 (0.28 %, 2.8 %: the noise biases
  it little here), and IV-LS+D is what ``"default"`` runs under noise for
  uniformity with the circuit. ``engine="scipy"`` only.

A wrong ``theta_hat`` can make the certainty-equivalent loop unstable
(``theta_hat(0) = 0.25`` from ``x(0) = (cos phi, sin phi)``, ``phi = 3 pi / 5``: ``|x|`` grows like
``e^{3 t}`` while G+D's ``Delta`` stays at 0.015); pass ``x_bound`` to stop such runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..model import Plant, PowerBalance
from ..estimators import Box
from ..regression import PBEP, StandardLRE
from ._common import Example

A_ROT = 5.0
THETA_TRUE = 2.0
THETA = np.array([THETA_TRUE])
THETA_MIN = 0.1  # lower bound of the projection of lsd/drem/ngd: beta = -x1/theta_hat - x2 stays defined


@njit(cache=True)
def f(x, theta):
    return np.array([-A_ROT * x[1], A_ROT * x[0]])


@njit(cache=True)
def g(x, theta):
    out = np.empty((2, 1))
    out[0, 0] = theta[0]
    out[1, 0] = theta[0] ** 2
    return out


@njit(cache=True)
def h(x, theta):
    return np.array([theta[0] * x[0] + theta[0] ** 2 * x[1]])


@njit(cache=True)
def G(theta):
    """``G(theta) = G_s(theta) = (theta, theta^2)``."""
    return np.array([theta[0], theta[0] ** 2])


@njit(cache=True)
def G_jacobian(theta):
    J = np.empty((2, 1))
    J[0, 0] = 1.0
    J[1, 0] = 2.0 * theta[0]
    return J


@njit(cache=True)
def beta(x, theta, t):
    """``beta(x, theta) = -x1 / theta - x2`` (k = (1, theta))."""
    return np.array([-x[0] / theta[0] - x[1]])


@njit(cache=True)
def recover(Theta):
    """``theta_hat = Theta1_hat``."""
    return np.array([Theta[0]])


@njit(cache=True)
def phi_s(x, u_p, y_p):
    """``s = u y_p = (u x)^T G_s``: ``phi_s = u x``."""
    return np.array([u_p[0] * x[0], u_p[0] * x[1]])


@njit(cache=True)
def b_S(x):
    return 0.5 * (x[0] ** 2 + x[1] ** 2)


@njit(cache=True)
def w_f(x):
    return np.zeros((2, 2))


@njit(cache=True)
def b_f(x):
    return np.array([-A_ROT * x[1], A_ROT * x[0]])


@njit(cache=True)
def phi_g(x):
    out = np.zeros((2, 1, 2))
    out[0, 0, 0] = 1.0
    out[1, 0, 1] = 1.0
    return out


plant = Plant(f, g, h=h, n=2, m=1, n_p=1, q=1, theta=THETA)
power_balance = PowerBalance(q=1, n=2, n_p=1, phi_s=phi_s, G_s=G, b_S=b_S, theta=THETA)


def pbep(lam=10.0) -> PBEP:
    """PBEP of Proposition 1: ``Y = -pF[|x|^2/2]``, ``Omega = -F[u x]``."""
    return PBEP(power_balance, lam)


def standard_lre(lam=10.0) -> StandardLRE:
    """Standard LRE of Proposition 2: ``Y = pF[x] - F[b_f]``, ``Omega = F[u] I``."""
    return StandardLRE(w_f=w_f, b_f=b_f, phi_g=phi_g, C=G, n=2, n_p=1, n_w=2, q=1, filter=lam, theta=THETA)


#: The example's LS+D settings (``simulate("lsd")``, and ``"default"`` without measurement noise).
LSD = dict(T=np.array([[1.0, 0.0]]), P=np.eye(1), f0=1e6, gamma=10.0, theta0=np.array([4.0]),
           projection=Box([THETA_MIN], [np.inf]))
#: IV-LS+D's settings beyond LS+D's (``simulate("ivlsd")``, and ``"default"`` with measurement noise).
IVLSD_EXTRA = dict(T_span=[[0.0, 1.0]], c_max=[10.0], tau_m=1.0, model_lower=[0.1], f0=1e7)
#: IV-LS+D's filter: the example's ``F1 = 10/(p+10)``.
IVLSD_FILTER = 10.0

def _study_start(grid, a, b):
    """Start of the study's point ``(a, b)``: theta_hat(0) = a from x(0) = (cos b, sin b), or x(0) = (a, b) (not 0)."""
    if grid == "theta":
        return dict(theta0=np.array([a]), x0=np.array([np.cos(b), np.sin(b)]))
    if abs(a) > 1e-12 or abs(b) > 1e-12:
        return dict(x0=np.array([a, b]))
    return None


EXAMPLE = Example(
    name="ph", plant=plant, theta=THETA, beta=beta, G=G, G_jacobian=G_jacobian, C=G,
    pbep=pbep, standard_lre=standard_lre, recover=recover,
    x0=np.array([0.0, 1.0]), t_final=20.0, lam=10.0,
    gd=dict(T=np.array([[1.0, 0.0]]), P=np.eye(1), gamma_g=1000.0, gamma=10.0,
            theta0=np.array([4.0]), theta_g0=np.zeros(2)),
    gradient=dict(gamma=10.0, theta0=np.array([4.0, 16.0])),
    lsd=LSD, ivlsd=dict(LSD, **IVLSD_EXTRA), ivlsd_lam=IVLSD_FILTER,
    drem=dict(T=np.array([[1.0, 0.0]]), P=np.eye(1), a=0.0, mu=1.0, scale=1000.0, gamma=10.0, theta0=np.array([4.0]),
              projection=Box([THETA_MIN], [np.inf])),
    ngd=dict(T=np.array([[1.0, 0.0]]), P=np.eye(1), gamma_g=1000.0, mu=1.0, gamma=10.0, theta0=np.array([4.0]),
             theta_g0=np.zeros(2), projection=Box([THETA_MIN], [np.inf])),
    x_star=np.zeros(2),
    notes=dict(a=A_ROT, recovery="theta_hat = Theta1_hat"),
    study_grids={
        "theta": dict(what="theta_hat(0) in n values over [0.25, 5.25] x n directions x(0) = (cos phi, sin phi), "
                           "phi in [0, pi)",
                      axes=[("theta_hat(0)", 0.25, 5.25), ("phi", 0.0, np.pi, False)]),
        "x0": dict(what="x(0) on an n x n grid over [-1, 1]^2 without the origin, theta_hat(0) = 4",
                   axes=[("x1(0)", -1.0, 1.0), ("x2(0)", -1.0, 1.0)]),
    },
    study_start=_study_start,
    # the compiled engine has no bound on |x| and spends its steps on a run that explodes
    # (theta_hat(0) = 0.25: 540 s), so the study uses LSODA only
    x_bound=1e3, study_engines=("scipy",),
    symbols=dict(
        gd=[(r"$\hat\theta$", r"$\theta$")],
        gd_axis=r"$\hat\theta$",
        gradient=[(r"$\hat\Theta_1$", r"$\Theta_1 = \theta$"), (r"$\hat\Theta_2$", r"$\Theta_2 = \theta^2$")],
        gradient_axis=r"$\hat\Theta$",
        x=[(r"$x_1$", r"$x_1^*$", "$x_1$"), (r"$x_2$", r"$x_2^*$", "$x_2$")],
        u=r"$u$",
    ),
)


def simulate(estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
             engine: str | None = None, **kwargs):
    """Closed-loop run of §5.1 with the G+D (``"gd"``) or gradient (``"gradient"``) scheme.

    Parameters
    ----------
    estimator : {"gd", "gradient", "lsd", "drem", "ngd", "ivlsd", "default"}
        ``"default"`` is the recommended estimator: ``"lsd"`` without
        ``measurement_noise``, ``"ivlsd"`` with it (see
        :func:`powerbalance.examples.circuit.simulate`).
    t_final : float, default 20
    x0 : array_like (2,), default (0, 1)
    theta0 : array_like
        ``theta_hat(0)`` (1,) for G+D, default 4; ``Theta_hat(0)`` (2,) for the
        gradient, default (4, 16).
    theta_g0 : array_like (2,), default 0 (G+D only)
    lam : float or filter, default 10
    engine : {"auto", "scipy", "fast"}, optional
        As for :func:`powerbalance.examples.circuit.simulate` (default ``"auto"``,
        :class:`powerbalance.solvers.AutoSolver`); ``solver=`` may replace it.
    **kwargs
        Gains and integrator options, as for :func:`powerbalance.examples.circuit.simulate`.

    Returns
    -------
    SimulationResult
    """
    return EXAMPLE.simulate(estimator, t_final=t_final, x0=x0, theta0=theta0, theta_g0=theta_g0, lam=lam,
                            engine=engine, **kwargs)


def symbolic_model(*, numba: bool = True):
    """§5.1 built with the port-Hamiltonian front-end (remark P7): ``J = [[0, -a], [a, 0]]``, ``R = 0``,
    ``H = |x|^2 / 2``, ``g = (theta, theta^2)``.

    Derives ``s = u y_p = (u x)^T (theta, theta^2)``, so ``G = G_s = (theta, theta^2)``
    and the PBEP ``Y = -pF[|x|^2/2]``, ``Omega = -F[u x]`` of this module.

    Returns
    -------
    PortHamiltonianModel
    """
    import sympy as sp

    from ..symbolic import port_hamiltonian

    x1, x2, u = sp.symbols("x1 x2 u")
    th = sp.Symbol("theta", positive=True)
    a = sp.Symbol("a")
    return port_hamiltonian(states=[x1, x2], J=[[0, -a], [a, 0]], R=sp.zeros(2, 2), H=(x1 ** 2 + x2 ** 2) / 2,
                            g=[[th], [th ** 2]], controls=[u], params=[th], constants={a: A_ROT},
                            domain={th: (1.0, 4.0)}, numba=numba, name="ph_lti")
