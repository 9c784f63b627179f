"""Tracking with plain-Python model functions: a mass-spring-damper, theta = (mass, stiffness, damping).

Power balance: S = (m v^2 + k q^2) / 2, d = c v^2, s = u v; so G = theta (T = I, P = I,
monotone with rho = 1). The certainty-equivalent computed-torque law tracks q*(t) = sin t,
whose excitation makes Omega persistently exciting.
"""

import numpy as np
import pytest

import powerbalance as pb

THETA = np.array([2.0, 3.0, 0.5])
KP, KD = 25.0, 10.0


def f(x, th):
    q, v = x
    return np.array([v, (-th[1] * q - th[2] * v) / th[0]])


def g(x, th):
    return np.array([[0.0], [1.0 / th[0]]])


def h(x, th):
    return np.array([x[1]])  # velocity: power-conjugate to the force


def x_star(t):
    return np.array([np.sin(t), np.cos(t)])


def beta(x, th, t):
    q, v = x
    qs, vs = np.sin(t), np.cos(t)
    acc = -np.sin(t) - KD * (v - vs) - KP * (q - qs)
    return np.array([th[0] * acc + th[1] * q + th[2] * v])


@pytest.fixture(scope="module")
def run():
    plant = pb.Plant(f, g, h=h, n=2, m=1, q=3, theta=THETA)
    balance = pb.PowerBalance(
        q=3, n=2, n_p=1,
        phi_S=lambda x: 0.5 * np.array([x[1] ** 2, x[0] ** 2]), G_S=lambda th: th[:2],
        phi_d=lambda x: np.array([x[1] ** 2]), G_d=lambda th: th[2:],
        b_s=lambda x, up, yp: up[0] * yp[0],
    )
    reg = pb.PBEP(balance, 5.0)
    est = pb.GDEstimator(G=lambda th: np.asarray(th, dtype=float), T=np.eye(3), P=np.eye(3), gamma_g=50.0,
                         gamma=20.0, theta_g0=np.zeros(3), theta0=np.array([1.0, 1.0, 1.0]))
    ctrl = pb.CertaintyEquivalentController(beta, m=1, x_star=x_star)
    return pb.simulate(plant, reg, est, ctrl, theta=THETA, x0=np.array([0.5, 0.0]), t_final=15.0, n_points=301)


def test_tracking_estimates_converge(run):
    assert run.success
    np.testing.assert_allclose(run.theta_hat[-1], THETA, atol=1e-5)
    assert run.delta[-1] > 0.5


def test_tracking_error_vanishes(run):
    err = np.abs(run.x - run.x_star).max(axis=1)
    assert err[0] > 0.4
    assert err[-1] < 1e-4


def test_power_balance_holds_along_tracking_run(run):
    resid = run.regression_residual(THETA)
    assert np.abs(resid).max() < 1e-6 * max(1.0, np.abs(run.y).max())
