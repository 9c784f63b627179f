"""DC motor driving a pendulum load: an electromechanical example with nonlinearly entering parameters.

States ``x = (i, phi, omega)`` (armature current, load angle, speed), control
the armature voltage ``V``; unknown ``theta = (m, ell, R)`` (pendulum mass and
length, armature resistance); known inductance ``L``, torque constant ``K``,
rotor inertia ``J_m``, friction ``b``::

    L i'                   = -R i - K omega + V
    phi'                   = omega
    (J_m + m ell^2) omega' = K i - b omega - m g ell sin(phi)

Power balance (A2, A3): ``S = L i^2/2 + (J_m + m ell^2) omega^2/2 + m g ell (1 - cos phi)``,
``d = R i^2 + b omega^2``, ``s = V i``: the separation derived by
:class:`powerbalance.DissipativeModel` is ``G_S = (m ell, m ell^2)``,
``G_d = R`` -- ``ell`` enters nonlinearly and multiplied by ``m``. The
gyrator constant ``K`` cancels in the power balance (it is known here). The
dynamics do satisfy A6, but only through the rational functions
``Theta = C(theta) = (R, 1/(J_m + m ell^2), m ell/(J_m + m ell^2))`` derived by
:meth:`~powerbalance.DissipativeModel.standard_lre`; the gradient scheme
recovers ``theta`` from them (:func:`recover`).

A4: no row selection works on the box ``m in [0.5, 1.5]``, ``ell in [0.4, 0.6]``,
``R in [0.5, 5]``; :func:`powerbalance.check_monotone` finds the combination
``T = pinv(dG(c))`` and certifies ``rho ~ 0.13``.

Control (A5, derived symbolically): backstepping. Desired torque
``K i_d = m g ell sin(phi) + b omega + J_t phi_d'' - kp (phi - phi_d) - kd (omega - phi_d')``
and ``V = R i + K omega + L di_d/dt - L kc (i - i_d)`` with ``di_d/dt`` taken
along the model, so that ``e_i' = -kc e_i`` and
``J_t e'' + kd e' + kp e = K e_i``.

Defaults (ours): ``L = 0.05`` H, ``K = 2`` N m/A, ``J_m = 0.01`` kg m^2,
``b = 0.02`` N m s, ``g = 9.81``; ``theta = (1, 0.5, 2)``; ``phi_d = 0.8 + 0.8 sin(2 t)``;
``kp = 4``, ``kd = 1``, ``kc = 50``; ``x(0) = 0``, ``theta_hat(0) = (0.7, 0.45, 1)``,
``theta_g0 = 0``, ``lam = 10``, ``gamma_g = 100``, ``gamma = 20``, 15 s.
The reference must excite the kinetic-energy direction: with a slow, small
``phi_d`` (0.4 sin 1.5 t) and ``K = 0.5`` the regressor entry ``F[i^2]`` is ~300
times the others, ``Phi`` keeps a slowly rotating 2x2 block of modulus 0.99 and
``Delta`` stays at 0.02 whatever ``gamma_g`` -- the estimate then creeps.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ._common import Example

THETA = np.array([1.0, 0.5, 2.0])
L_IND, K_T, J_M, B_FR, GRAVITY = 0.05, 2.0, 0.01, 0.02, 9.81
KP, KD, KC = 4.0, 1.0, 50.0
BOX = {"m": (0.5, 1.5), "ell": (0.4, 0.6), "R": (0.5, 5.0)}


@lru_cache(maxsize=None)
def symbolic_model(numba: bool = True):
    """The motor-pendulum as a :class:`~powerbalance.DissipativeModel` (cached)."""
    import sympy as sp

    from ..symbolic import DissipativeModel

    i, ph, w, V = sp.symbols("i phi omega V")
    m, l, R = sp.symbols("m ell R", positive=True)
    L, K, Jm, b, g = sp.symbols("L K J_m b g")
    Jt = Jm + m * l ** 2
    return DissipativeModel(
        states=[i, ph, w], controls=[V], params=[m, l, R],
        constants={L: L_IND, K: K_T, Jm: J_M, b: B_FR, g: GRAVITY},
        storage=L * i ** 2 / 2 + Jt * w ** 2 / 2 + m * g * l * (1 - sp.cos(ph)),
        dissipation=R * i ** 2 + b * w ** 2, supply=V * i, outputs=[i],
        dynamics=[(-R * i - K * w + V) / L, w, (K * i - b * w - m * g * l * sp.sin(ph)) / Jt],
        domain={m: BOX["m"], l: BOX["ell"], R: BOX["R"], ph: (-3.2, 3.2), i: (-5.0, 5.0), w: (-5.0, 5.0)},
        numba=numba, name="dc motor + pendulum")


def control_law():
    """Backstepping law ``V = beta(x, theta, t)`` (sympy) and the time symbol."""
    import sympy as sp

    model = symbolic_model()
    i, ph, w = model.states
    m, l, R = model.params
    t = sp.Symbol("t")
    c = model.constants
    L, K, Jm, b, g = (c[sp.Symbol(s)] for s in ("L", "K", "J_m", "b", "g"))
    Jt = Jm + m * l ** 2
    phd = sp.Rational(4, 5) + sp.Rational(4, 5) * sp.sin(2 * t)
    kp, kd, kc = (sp.Rational(str(v)) for v in (KP, KD, KC))
    i_d = (m * g * l * sp.sin(ph) + b * w + Jt * phd.diff(t, 2) - kp * (ph - phd) - kd * (w - phd.diff(t))) / K
    w_dot = (K * i - b * w - m * g * l * sp.sin(ph)) / Jt
    di_d = sp.diff(i_d, ph) * w + sp.diff(i_d, w) * w_dot + sp.diff(i_d, t)
    V = R * i + K * w + L * di_d - L * kc * (i - i_d)
    return [V], t, phd


def C_expressions():
    """``Theta = C(theta) = (R, 1/(J_m + m ell^2), m ell/(J_m + m ell^2))`` (sympy)."""
    m, l, R = symbolic_model().params
    Jt = J_M + m * l ** 2
    return [R, 1 / Jt, m * l / Jt]


def recover(Theta):
    """``theta`` from ``Theta``: ``J_t = 1/Theta2``, ``m ell = Theta3 J_t``, ``ell = (J_t - J_m)/(m ell)``."""
    Jt = 1.0 / max(Theta[1], 1e-3)
    ml = max(Theta[2] * Jt, 1e-3)
    ell = max(Jt - J_M, 1e-4) / ml
    return np.array([ml / ell, ell, Theta[0]])


@lru_cache(maxsize=None)
def example() -> Example:
    """The :class:`~powerbalance.examples._common.Example` of this module (built on first use)."""
    from ..symbolic.codegen import compile_function

    model = symbolic_model()
    V, t, phd = control_law()
    beta = model.compile_controller(V, t=t)
    ref, _ = compile_function("phi_ref", [0 * t, phd, phd.diff(t)], [("t", t)], shape=(3,))
    G, G_jac = model.G_function(jacobian=True)
    mono = model.check_monotone()
    lre = model.standard_lre(10.0, C=C_expressions())
    return Example(
        name="dc_motor", plant=model.plant(), theta=THETA.copy(), beta=beta, G=G, G_jacobian=G_jac,
        C=lre.C, pbep=lambda lam: model.pbep(lam), standard_lre=lambda lam: model.standard_lre(lam, C=C_expressions()),
        recover=recover, x0=np.zeros(3), t_final=15.0,
        lam=10.0, gd=dict(T=mono.T, P=mono.P, gamma_g=100.0, gamma=20.0, theta0=np.array([0.7, 0.45, 1.0]),
                          theta_g0=np.zeros(3)),
        gradient=dict(gamma=10.0, theta0=np.asarray(lre.C(np.array([0.7, 0.45, 1.0])))), x_star=ref,
        notes=dict(A4=mono.message))


def simulate(estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
             engine: str | None = None, **kwargs):
    """Closed-loop run of the motor-pendulum with the G+D (``"gd"``) or the gradient (``"gradient"``) scheme.

    Parameters
    ----------
    estimator : {"gd", "gradient"}
    t_final : float, default 15
    x0 : array_like (3,), default 0
    theta0 : array_like (3,), default (0.7, 0.45, 1)
    theta_g0 : array_like (3,), default 0
    lam : float or filter, default 10
    engine : {"auto", "scipy", "fast"}, optional (default "auto", see :func:`powerbalance.simulate`)
    **kwargs : gains and integrator options

    Returns
    -------
    SimulationResult
        ``x_star`` holds ``(0, phi_d, phi_d')``; only the angle entries are a reference.
    """
    return example().simulate(estimator, t_final=t_final, x0=x0, theta0=theta0, theta_g0=theta_g0, lam=lam,
                              engine=engine, **kwargs)
