"""Two-link planar manipulator with an unknown payload (Euler-Lagrange, claim C3), built symbolically.

A vertical two-link arm (uniform rods of known masses ``m1, m2`` and lengths
``l1, l2``, known viscous joint friction ``D = diag(b1, b2)``) carries a point
payload of unknown mass ``m_p`` at an unknown distance ``r`` from joint 2:
``theta = (m_p, r)``. The payload enters the energy through ``m_p``,
``m_p r`` and ``m_p r^2``, so the power balance is *nonlinearly* parameterised:
``G = G_S = (m_p, m_p r, m_p r^2)`` (p = 3, q = 2), derived automatically
by :func:`powerbalance.euler_lagrange`. A6 fails (``M^-1`` mixes ``q`` and
``theta``), so only the PBEP scheme exists.

Control: computed torque tracking of ``q_d(t)`` (A5, exponential error
dynamics for known ``theta``) with the G+D estimate (Proposition 3).
A4: ``T`` selects ``(m_p, m_p r)``; ``P`` comes from :func:`powerbalance.check_monotone`
(certified on the box ``m_p in [0.2, 2]``, ``r in [0.05, 0.5]``).

Defaults (ours; no paper values): ``m1 = m2 = 1`` kg, ``l1 = l2 = 0.5`` m,
``b1 = b2 = 0.5`` N m s, ``g = 9.81``; ``theta = (0.8, 0.35)``;
``q_d = (pi/4 + 0.5 sin t, pi/6 + 0.6 sin 1.7 t)``, ``Kp = 25 I``, ``Kd = 10 I``;
``x(0) = (q_d(0), q_d'(0))``, ``theta_hat(0) = (0.3, 0.1)``, ``theta_g0 = 0``,
``lam = 10``, ``gamma_g = 200``, ``gamma = 50``, 15 s.

:func:`planar_arm_energy` builds the n-link arm used by the claim-C4 benchmark.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ._common import Example

THETA = np.array([0.8, 0.35])
M_LINK, L_LINK, B_FRICTION, GRAVITY = 1.0, 0.5, 0.5, 9.81
KP, KD = 25.0, 10.0
BOX = {"m_p": (0.2, 2.0), "r": (0.05, 0.5)}


def planar_arm_energy(n_links: int, *, masses, coms, inertias, lengths, gravity=GRAVITY, payload=None):
    """Inertia matrix and potential of an n-link planar revolute arm in a vertical plane.

    Link ``i`` (absolute angle ``phi_i = q_1 + ... + q_i``) has mass ``masses[i]``,
    centre of mass at ``coms[i]`` from its joint, inertia ``inertias[i]`` about
    the centre of mass, length ``lengths[i]``; each may be a number or a sympy
    expression. ``payload = (link, mass, distance)`` adds a point mass on a link.
    ``M`` is the Hessian in ``q'`` of the kinetic energy, assembled from
    ``|v|^2 = sum_ab r_a r_b phi_a' phi_b' cos(phi_a - phi_b)``; the potential is
    measured from below the lowest reachable point of each mass, so ``V >= 0``.

    Returns
    -------
    q, qdot : tuples of Symbols;  M : sympy Matrix;  V : sympy expression
    """
    import sympy as sp

    q = sp.symbols(f"q1:{n_links + 1}")
    qd = sp.symbols(f"q1:{n_links + 1}_dot")
    phi = [sum(q[: k + 1]) for k in range(n_links)]
    phid = [sum(qd[: k + 1]) for k in range(n_links)]

    def point(link, dist):
        rr = [lengths[k] for k in range(link)] + [dist]
        v2 = sum(rr[a] * rr[b] * phid[a] * phid[b] * sp.cos(sum(q[min(a, b) + 1: max(a, b) + 1]))
                 for a in range(link + 1) for b in range(link + 1))
        y = sum(rr[k] * sp.sin(phi[k]) for k in range(link + 1))
        return v2 / 2, y

    T = sp.S.Zero
    V = sp.S.Zero
    for i in range(n_links):
        k2, y = point(i, coms[i])
        T += masses[i] * k2 + inertias[i] * phid[i] ** 2 / 2
        V += masses[i] * gravity * (y + sum(lengths[:i]) + coms[i])
    if payload is not None:
        link, mass, dist = payload
        k2, y = point(link, dist)
        T += mass * k2
        V += mass * gravity * (y + sum(lengths[:link]) + dist)
    return q, qd, sp.hessian(sp.expand(T), qd), V


def planar_arm_model(n_links: int, *, masses, coms, inertias, lengths, friction, gravity=GRAVITY, payload=None,
                     params, constants=None, **kwargs):
    """The arm of :func:`planar_arm_energy` with joint friction ``friction[i]`` as an
    :class:`~powerbalance.symbolic.EulerLagrangeModel` (torques ``tau_i`` at every joint)."""
    import sympy as sp

    from ..symbolic import euler_lagrange

    q, qd, M, V = planar_arm_energy(n_links, masses=masses, coms=coms, inertias=inertias, lengths=lengths,
                                    gravity=gravity, payload=payload)
    tau = sp.symbols(f"tau1:{n_links + 1}")
    return euler_lagrange(q=q, qdot=qd, M=M, V=V, D=sp.diag(*friction), tau=tau, params=params,
                          constants=constants, **kwargs)


@lru_cache(maxsize=None)
def symbolic_model(numba: bool = True):
    """The two-link arm with unknown payload ``theta = (m_p, r)`` (cached)."""
    import sympy as sp

    mp, r = sp.symbols("m_p r", positive=True)
    m, l, b = (sp.Rational(str(v)) for v in (M_LINK, L_LINK, B_FRICTION))
    return planar_arm_model(2, masses=[m, m], coms=[l / 2, l / 2], inertias=[m * l ** 2 / 12] * 2, lengths=[l, l],
                            friction=[b, b], gravity=sp.Rational(str(GRAVITY)), payload=(1, mp, r), params=[mp, r],
                            domain={mp: BOX["m_p"], r: BOX["r"]}, numba=numba, name="two-link arm")


def reference():
    """``q_d(t)`` as sympy expressions and the time symbol."""
    import sympy as sp

    t = sp.Symbol("t")
    return [sp.pi / 4 + sp.Rational(1, 2) * sp.sin(t), sp.pi / 6 + sp.Rational(3, 5) * sp.sin(sp.Rational(17, 10) * t)], t


@lru_cache(maxsize=None)
def example() -> Example:
    """The :class:`~powerbalance.examples._common.Example` of this module (built and compiled on first use)."""
    model = symbolic_model()
    qd, t = reference()
    beta, x_star = model.computed_torque(qd, t, KP * np.eye(2), KD * np.eye(2))
    G, G_jac = model.G_function(jacobian=True)
    mono = model.check_monotone(T=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    x0 = np.asarray(x_star(0.0), dtype=float)
    return Example(
        name="manipulator", plant=model.plant(), theta=THETA.copy(), beta=beta, G=G, G_jacobian=G_jac,
        pbep=lambda lam: model.pbep(lam), x0=x0, t_final=15.0, lam=10.0,
        gd=dict(T=mono.T, P=mono.P, gamma_g=200.0, gamma=50.0, theta0=np.array([0.3, 0.1]), theta_g0=np.zeros(3)),
        no_standard_reason="assumption A6 fails (M(q, theta)^-1 mixes states and parameters), so the standard LRE "
                           "of Proposition 2 and the gradient scheme do not exist for this model",
        x_star=x_star,
        notes=dict(A4=mono.message, payload="theta = (m_p, r)"))


def simulate(estimator: str = "gd", *, t_final=None, x0=None, theta0=None, theta_g0=None, lam=None,
             engine: str | None = None, **kwargs):
    """Closed-loop run of the two-link arm with the G+D scheme (``"gd"``; the standard scheme does not exist).

    Parameters
    ----------
    estimator : {"gd"}
    t_final : float, default 15
    x0 : array_like (4,), default on the reference
    theta0 : array_like (2,), default (0.3, 0.1)
    theta_g0 : array_like (3,), default 0
    lam : float or filter, default 10
    engine : {"auto", "scipy", "fast"}, optional (default "auto", see :func:`powerbalance.simulate`)
    **kwargs : gains and integrator options (see :func:`powerbalance.examples.circuit.simulate`)

    Returns
    -------
    SimulationResult
    """
    return example().simulate(estimator, t_final=t_final, x0=x0, theta0=theta0, theta_g0=theta_g0, lam=lam,
                              engine=engine, **kwargs)
