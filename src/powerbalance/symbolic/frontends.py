"""Front-ends: port-Hamiltonian (remark P7) and Euler-Lagrange (claim C3) models.

Both build a :class:`~powerbalance.symbolic.model.DissipativeModel` from the
structure the physics is usually written in:

* :func:`port_hamiltonian` -- ``x' = [J(x) - R] grad H + g(x) u_p``,
  ``y_p = g^T grad H``: ``S = H``, ``d = grad H^T R grad H``, ``s = u_p^T y_p``
  (remark P7). For a quadratic energy ``H = x^T Q x / 2`` the dissipation is
  ``x^T (Q R Q) x`` and, as P7 suggests, the distinct entries of ``Q R Q``
  are used as the parameter functions ``G_d``.
* :func:`euler_lagrange` -- ``M(q, theta) q'' + C(q, q') q' + grad V + D q' = B tau``
  with ``S = q'^T M q' / 2 + V``, ``d = q'^T D q'``, ``s = q'^T B tau``; the
  dynamics (Christoffel symbols) are derived, in mass-matrix form.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .declarations import _constants, _symbols
from .model import DissipativeModel, ModelDefinitionError
from .separation import _finite_rows, _independent_set, evaluate, separate
from .values import rationalise, to_expr, to_matrix

__all__ = ["PortHamiltonianModel", "EulerLagrangeModel", "InverseDynamicsRegressor", "port_hamiltonian",
           "euler_lagrange", "coriolis_matrix", "inverse_dynamics_regressor"]


def _mat(name, v, shape=None):
    try:
        M = to_matrix(name, v)
    except ValueError as exc:
        raise ModelDefinitionError(str(exc)) from None
    if shape is not None and M.shape != shape:
        raise ModelDefinitionError(f"{name}: expected shape {shape}, got {M.shape}")
    return M


def _subs_const(M, constants):
    return rationalise(M.xreplace(_constants(constants)))


def _nonzero(e) -> bool:
    return sp.expand(e) != 0


class PortHamiltonianModel(DissipativeModel):
    """A :class:`DissipativeModel` built by :func:`port_hamiltonian`; keeps ``J``, ``R``, ``H``, ``g_in``."""


class EulerLagrangeModel(DissipativeModel):
    """A :class:`DissipativeModel` built by :func:`euler_lagrange`.

    Attributes
    ----------
    coordinates, velocities, torques : lists of Symbols (``q``, ``q'``, ``tau``)
    M, D, B : sympy matrices; V : expression
    coriolis : sympy Matrix, ``C(q, q')`` from the Christoffel symbols (``M' - 2C`` skew)
    gravity : sympy Matrix, ``grad V``
    """

    def inverse_dynamics_regressor(self) -> "InverseDynamicsRegressor":
        """See :func:`inverse_dynamics_regressor` (module level)."""
        return inverse_dynamics_regressor(self.M, self.gravity, self.D, self.B, self.coordinates, self.velocities,
                                          self.torques, params=self.params, sampler=self._sampler(505),
                                          coriolis=self.coriolis)

    def computed_torque(self, q_d, t: sp.Symbol, Kp, Kd):
        """Computed-torque tracking law (assumption A5) and its reference, compiled.

        ``tau = B^-1 [M(q, theta)(q_d'' - Kd e' - Kp e) + C(q, q', theta) q' + grad V + D q']``
        with ``e = q - q_d(t)``; the error dynamics ``e'' + Kd e' + Kp e = 0``
        are exponentially stable for positive definite ``Kp``, ``Kd``.

        Returns
        -------
        beta : callable ``(x, theta, t) -> (m,)``
        x_star : callable ``t -> (2 n_q,)``, the reference ``(q_d, q_d')``
        """
        n = len(self.coordinates)
        qd_t = rationalise(to_matrix("q_d", list(q_d) if isinstance(q_d, (list, tuple)) else q_d))
        if qd_t.rows != n:
            raise ModelDefinitionError(f"q_d: expected {n} expressions of t, got {qd_t.rows}")
        Kp, Kd = _mat("Kp", Kp), _mat("Kd", Kd)
        if Kp.shape != (n, n) or Kd.shape != (n, n):
            raise ModelDefinitionError(f"Kp, Kd: expected ({n}, {n}) matrices, got {Kp.shape} and {Kd.shape}")
        if self.B.shape != (n, n):
            raise ModelDefinitionError("computed_torque: needs a square, invertible input matrix B")
        q, qdot = sp.Matrix(self.coordinates), sp.Matrix(self.velocities)
        dqd, ddqd = qd_t.diff(t), qd_t.diff(t, 2)
        e, de = q - qd_t, qdot - dqd
        v = ddqd - Kd * de - Kp * e
        tau = self.B.inv() * (self.M * v + self.coriolis * qdot + self.gravity + self.D * qdot)
        beta = self.compile_controller(list(tau), t=t)
        from .codegen import compile_function

        ref, _ = compile_function("reference", list(qd_t) + list(dqd), [("t", t)], shape=(2 * n,),
                                  numba=self._numba)
        return beta, ref


def coriolis_matrix(M, q, qdot) -> sp.Matrix:
    """``C(q, q')`` from the Christoffel symbols of the first kind: ``C_kj = sum_i Gamma_ijk q'_i``,
    ``Gamma_ijk = (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) / 2`` (so that ``M' - 2C`` is skew-symmetric)."""
    n = len(q)
    C = sp.zeros(n, n)
    dM = [M.diff(qi) for qi in q]
    for k in range(n):
        for j in range(n):
            C[k, j] = sum((sp.Rational(1, 2) * (dM[i][k, j] + dM[j][k, i] - dM[k][i, j]) * qdot[i] for i in range(n)),
                          sp.S.Zero)
    return C


def inverse_dynamics_regressor(M, gravity, D, B, q, qdot, tau, *, params, sampler, coriolis=None):
    """The standard filtered inverse-dynamics LRE of robotics (the 'standard' regressor of claim C4).

    With ``d(M q')/dt = M q'' + M' q'`` and ``M' = C + C^T``,
    ``B tau = d(M q')/dt + grad V + D q' - C^T q'``. Both ``M q'`` and
    ``grad V + D q' - C^T q'`` are linear in base-parameter functions
    ``Theta = C(theta)``, so ``Y = F[B tau - b_low] - pF[b_high]`` and
    ``Omega^T = pF[W_high] + F[W_low]`` (n-vector ``Y``, n x n_w ``Omega^T``)
    satisfy ``Y = Omega^T Theta``. Proposition 2's state-space form (A6)
    does not exist when ``M`` depends on ``theta`` (``M^-1`` mixes them).
    """
    qd = sp.Matrix(qdot)
    Cm = coriolis_matrix(M, q, qdot) if coriolis is None else coriolis
    high = list(M * qd)
    low = list(gravity + D * qd - Cm.T * qd)
    n = len(q)
    names = [f"(M q')[{i}]" for i in range(n)] + [f"(grad V + D q' - C^T q')[{i}]" for i in range(n)]
    cols, b, _ = separate(high + low, params=params, signals=list(q) + list(qdot), names=names, sampler=sampler,
                          what="linear parameterisation of the inverse dynamics")
    nw = len(cols)
    W_high = sp.Matrix(n, nw, lambda i, k: cols[k].phi[i])
    W_low = sp.Matrix(n, nw, lambda i, k: cols[k].phi[n + i])
    return InverseDynamicsRegressor(W_high=W_high, W_low=W_low, b_high=sp.Matrix(b[:n]), b_low=sp.Matrix(b[n:]),
                                    C=sp.Matrix([c.g for c in cols]), input_torque=B * sp.Matrix(tau))


@dataclass(frozen=True)
class InverseDynamicsRegressor:
    """``B tau = d/dt(W_high Theta + b_high) + W_low Theta + b_low``, ``Theta = C(theta)``."""

    W_high: sp.Matrix
    W_low: sp.Matrix
    b_high: sp.Matrix
    b_low: sp.Matrix
    C: sp.Matrix
    input_torque: sp.Matrix

    @property
    def n_w(self) -> int:
        return self.C.rows


def port_hamiltonian(*, states, J, R, H, g, controls, params, sources=(), reparameterise: bool = True,
                     constants=None, **kwargs) -> PortHamiltonianModel:
    """Port-Hamiltonian model of remark P7: ``x' = [J - R] grad H + g u_p``, ``y_p = g^T grad H``.

    Parameters
    ----------
    states, controls, params, sources : sequences of Symbol
    J : (n, n) skew-symmetric sympy matrix, may depend on x (and theta)
    R : (n, n) symmetric positive semidefinite, may depend on theta
    H : sympy expression ``H(x, theta) >= 0``
    g : (n, n_p) input matrix, ``n_p = len(controls) + len(sources)``
    reparameterise : bool
        For quadratic ``H`` use the distinct entries of ``Q R Q`` (``Q`` the
        Hessian of ``H``) as the parameter functions of ``d`` (remark P7).
    constants, **kwargs
        Passed to :class:`DissipativeModel` (``G``, ``domain``, ``name``, ``numba``, ``seed``, ...).

    Returns
    -------
    PortHamiltonianModel
        with ``S = H``, ``d = grad H^T R grad H``, ``s = u_p^T y_p``.
    """
    x = _symbols("states", states, False)
    controls, sources = _symbols("controls", controls, False), _symbols("sources", sources, True)
    _symbols("params", params, False)
    n = len(x)
    n_p = len(controls) + len(sources)
    Jm = _subs_const(_mat("J", J, (n, n)), constants)
    Rm = _subs_const(_mat("R", R, (n, n)), constants)
    gm = _subs_const(_mat("g", g, (n, n_p)), constants)
    Hx = rationalise(to_expr("H", H).xreplace(_constants(constants)))
    skew = (Jm + Jm.T).applyfunc(sp.expand)
    if any(e != 0 for e in skew):
        raise ModelDefinitionError(f"J: expected a skew-symmetric matrix (J = -J^T), got J + J^T = {skew.tolist()}")
    asym = (Rm - Rm.T).applyfunc(sp.expand)
    if any(e != 0 for e in asym):
        raise ModelDefinitionError(f"R: expected a symmetric matrix, got R - R^T = {asym.tolist()}")
    grad = sp.Matrix([sp.diff(Hx, xi) for xi in x])
    ports = list(controls) + list(sources)
    u = sp.Matrix(ports)
    y = gm.T * grad
    dyn = (Jm - Rm) * grad + gm * u
    d = sp.expand((grad.T * Rm * grad)[0, 0])
    s = (u.T * y)[0, 0]
    G = kwargs.pop("G", None)
    if reparameterise and G is None:
        Q = sp.hessian(Hx, x)
        quadratic = all(not (set(e.free_symbols) & set(x)) for e in Q)
        if quadratic and d != 0:
            D = (Q * Rm * Q).applyfunc(sp.expand)
            entries = [D[i, j] for i in range(n) for j in range(i, n) if _nonzero(D[i, j])]
            entries = [e for e in entries if set(e.free_symbols) & set(params)]
            basis = _basis(entries, list(params))
            if basis:
                G = {"d": basis}
    model = PortHamiltonianModel(states=x, controls=controls, sources=sources, params=params, storage=Hx,
                                 dissipation=d, supply=s, dynamics=list(dyn), outputs=list(y), G=G,
                                 constants=constants, **kwargs)
    model.J, model.R, model.H, model.g_in = Jm, Rm, Hx, gm
    return model


def _basis(entries, params):
    """Distinct, linearly independent entries (first occurrence kept)."""
    uniq = []
    for e in entries:
        if not any(sp.expand(e - f) == 0 for f in uniq):
            uniq.append(e)
    if not uniq:
        return []
    from .separation import Sampler

    pts = Sampler({p: (0.5, 2.0) for p in params}, 7).points(params, 4 * len(uniq) + 8)
    A = _finite_rows(evaluate([sp.S.One] + uniq, params, pts))
    keep = _independent_set(A)
    return [uniq[k - 1] for k in keep if k > 0]


def euler_lagrange(*, q, M, V, params, qdot=None, D=None, tau=None, B=None, constants=None,
                   **kwargs) -> EulerLagrangeModel:
    """Euler-Lagrange model (claim C3): ``M(q, theta) q'' + C q' + grad V + D q' = B tau``.

    Parameters
    ----------
    q : sequence of Symbol            generalised coordinates (n_q)
    M : (n_q, n_q) symmetric inertia matrix ``M(q, theta) > 0``
    V : expression                    potential ``V(q, theta)``
    params : sequence of Symbol
    qdot : sequence of Symbol, optional   velocities (default ``<q>_dot``)
    D : (n_q, n_q), optional          viscous friction (Rayleigh) matrix, default 0
    tau : sequence of Symbol, optional    controls (default ``tau1..``)
    B : (n_q, m), optional            input matrix, default identity
    constants, **kwargs               passed to :class:`DissipativeModel`

    Returns
    -------
    EulerLagrangeModel
        States ``x = (q, q')``; ``S = q'^T M q'/2 + V``, ``d = q'^T D q'``,
        ``s = q'^T B tau``, outputs ``y_p = B^T q'``; dynamics in mass-matrix
        form ``diag(I, M) x' = (q', B tau - C q' - grad V - D q')``.
    """
    q = _symbols("q", q, False)
    _symbols("params", params, False)
    n = len(q)
    qd = _symbols("qdot", qdot, False) if qdot is not None else [sp.Symbol(f"{s.name}_dot") for s in q]
    if len(qd) != n:
        raise ModelDefinitionError(f"qdot: expected {n} symbols, got {len(qd)}")
    tau = _symbols("tau", tau, False) if tau is not None else [sp.Symbol(f"tau{k + 1}") for k in range(n)]
    Mm = _subs_const(_mat("M", M, (n, n)), constants)
    Bm = _subs_const(_mat("B", B, (n, len(tau))), constants) if B is not None else sp.eye(n)
    if Bm.shape != (n, len(tau)):
        raise ModelDefinitionError(f"B: expected shape ({n}, {len(tau)}), got {Bm.shape}")
    Dm = _subs_const(_mat("D", D, (n, n)), constants) if D is not None else sp.zeros(n, n)
    Vx = rationalise(to_expr("V", V).xreplace(_constants(constants)))
    for name, Mx in (("M", Mm), ("D", Dm)):
        asym = (Mx - Mx.T).applyfunc(sp.expand)
        if any(e != 0 for e in asym):
            raise ModelDefinitionError(f"{name}: expected a symmetric matrix, got {name} - {name}^T = {asym.tolist()}")
    qdv = sp.Matrix(qd)
    C = coriolis_matrix(Mm, q, qd)
    grav = sp.Matrix([sp.diff(Vx, qi) for qi in q])
    S = (qdv.T * Mm * qdv)[0, 0] / 2 + Vx
    d = (qdv.T * Dm * qdv)[0, 0]
    u = sp.Matrix(tau)
    s = (qdv.T * Bm * u)[0, 0]
    mass = sp.diag(sp.eye(n), Mm)
    rhs = list(qdv) + list(Bm * u - C * qdv - grav - Dm * qdv)
    costate = [sp.diff(S, qi) for qi in q] + qd
    model = EulerLagrangeModel(states=q + qd, controls=tau, params=params, storage=S, dissipation=d, supply=s,
                               dynamics=rhs, mass_matrix=mass, outputs=list(Bm.T * qdv), costate=costate,
                               constants=constants, **kwargs)
    model.coordinates, model.velocities, model.torques = q, qd, tau
    model.M, model.V, model.D, model.B = Mm, Vx, Dm, Bm
    model.coriolis, model.gravity = C, grav
    return model
