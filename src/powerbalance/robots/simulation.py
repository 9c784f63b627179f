"""Simulated robot experiments: reference trajectories, computed torque, fixed-step RK4 with Pinocchio ABA.

The closed loop ``x' = F(t, x) = (v, ABA(q, v, tau(t, x) - f_v v))`` (eq. (sys)
with the control law evaluated at every stage) is integrated by the classical
Runge-Kutta method at a fixed step; :func:`closed_loop_stiffness` measures
the spectral radius ``rho`` of ``dF/dx`` along a run (central differences), so
the step can be checked (RK4 is stable for ``rho h < 2.78`` on the negative
real axis and accurate to ``~ (rho h)^4 / 120`` per unit ``rho t``).
"""

from __future__ import annotations

import numpy as np

from .._validation import as_vector, finite_array, positive_scalar

__all__ = ["closed_loop_stiffness", "computed_torque", "simulate", "sinusoid_reference"]


def sinusoid_reference(q0, amplitude, frequency, phase=None):
    """``q_d(t) = q0 + sum_k a_ik sin(w_ik t + p_ik)`` per joint; returns ``ref(t) -> (q_d, qdot_d, qddot_d)``.

    ``amplitude``, ``frequency`` [rad/s] and ``phase``: arrays ``(nv,)`` or ``(nv, K)`` (K harmonics).
    """
    q0 = as_vector("q0", q0)
    a = _per_joint("amplitude", amplitude, q0.size)
    w = _per_joint("frequency", frequency, q0.size)
    ph = np.zeros_like(a) if phase is None else _per_joint("phase", phase, q0.size)
    if not (a.shape == w.shape == ph.shape):
        raise ValueError(f"amplitude, frequency, phase: expected equal shapes, got {a.shape}, {w.shape}, {ph.shape}")

    def ref(t):
        s, c = np.sin(w * t + ph), np.cos(w * t + ph)
        return q0 + (a * s).sum(axis=1), (a * w * c).sum(axis=1), -(a * w * w * s).sum(axis=1)

    return ref


def _per_joint(name, value, nv) -> np.ndarray:
    """``value`` as ``(nv, K)``: a scalar for every joint, ``(nv,)`` one harmonic each, or ``(nv, K)``."""
    arr = finite_array(name, value)
    if arr.ndim == 0:
        return np.full((nv, 1), float(arr))
    if arr.shape[0] != nv or arr.ndim > 2:
        raise ValueError(f"{name}: expected a number, shape ({nv},) or ({nv}, K) (one row a joint), got shape "
                         f"{arr.shape}")
    return arr.reshape(nv, -1)


def computed_torque(robot, reference, theta_hat, kp, kd):
    """``tau = RNEA_hat(q, v, qddot_d + Kd (v_d - v) + Kp (q_d - q)) + f_hat v`` (A5 for exact ``theta_hat``).

    Returns ``controller(t, x) -> tau``; ``theta_hat`` is the model used by the law.
    """
    kp = np.broadcast_to(np.asarray(kp, dtype=float), (robot.nv,)).copy()
    kd = np.broadcast_to(np.asarray(kd, dtype=float), (robot.nv,)).copy()
    th = as_vector("theta_hat", theta_hat, robot.q)
    nv = robot.nv

    def controller(t, x):
        qd, vd, ad = reference(t)
        acc = ad + kd * (vd - x[nv:]) + kp * (qd - x[:nv])
        return robot.inverse_dynamics(x, acc, th)

    return controller


def simulate(robot, controller, x0, t_final, *, dt=1e-3, theta=None):
    """Fixed-step RK4 of the closed loop with Pinocchio's ABA at ``theta`` (default nominal).

    Returns
    -------
    t : (N,), x : (N, n), tau : (N, nv)  -- samples every ``dt`` (the log a rig would record)
    """
    dt = positive_scalar("dt", dt)
    t_final = positive_scalar("t_final", t_final)
    th = robot.theta_nominal if theta is None else as_vector("theta", theta, robot.q)
    x = as_vector("x0", x0, robot.n).copy()
    N = round(t_final / dt) + 1
    T = np.arange(N) * dt
    X = np.empty((N, robot.n))
    U = np.empty((N, robot.nv))

    def F(t, x):
        return robot.forward_dynamics(x, controller(t, x), th)

    for k in range(N):
        t = T[k]
        X[k] = x
        U[k] = controller(t, x)
        if k == N - 1:
            break
        k1 = robot.forward_dynamics(x, U[k], th)
        k2 = F(t + dt / 2, x + dt / 2 * k1)
        k3 = F(t + dt / 2, x + dt / 2 * k2)
        k4 = F(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"simulate: the state went non-finite at t = {T[k + 1]:.4g} s (step {dt} s "
                                     "too large for the loop's stiffness? see closed_loop_stiffness)")
    return T, X, U


def closed_loop_stiffness(robot, controller, t, x, *, theta=None, n_points=10):
    """Spectral radius of ``dF/dx`` of the closed loop at ``n_points`` samples of a run (central differences).

    Returns dict ``rho`` (max over the points, 1/s), ``rho_per_point``, and ``rho_dt`` for the run's step.
    """
    th = robot.theta_nominal if theta is None else as_vector("theta", theta, robot.q)
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    rhos = []
    for k in np.unique(np.linspace(0, t.size - 1, n_points).astype(int)):
        J = np.empty((robot.n, robot.n))
        for i in range(robot.n):
            h = 1e-6 * max(1.0, abs(x[k, i]))
            e = np.zeros(robot.n)
            e[i] = h
            fp = robot.forward_dynamics(x[k] + e, controller(t[k], x[k] + e), th)
            fm = robot.forward_dynamics(x[k] - e, controller(t[k], x[k] - e), th)
            J[:, i] = (fp - fm) / (2 * h)
        rhos.append(float(np.max(np.abs(np.linalg.eigvals(J)))))
    dt = float(np.median(np.diff(t))) if t.size > 1 else float("nan")
    return {"rho": max(rhos), "rho_per_point": rhos, "rho_dt": max(rhos) * dt}
