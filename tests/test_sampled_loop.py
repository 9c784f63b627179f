"""A digital loop as an engineer would write it: exact ZOH plant, online regression, estimator.update."""

import numpy as np
import pytest
import scipy.linalg

import powerbalance as pb
from powerbalance.examples import ph_lti as ex


def run_digital_loop(dt, t_final=20.0):
    th = ex.THETA
    A = np.array([[0.0, -ex.A_ROT], [ex.A_ROT, 0.0]])
    b = np.array([th[0], th[0] ** 2])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = A * dt, b * dt
    E = scipy.linalg.expm(M)
    Ad, Bd = E[:2, :2], E[:2, 2]
    online = ex.pbep(10.0).sampled()
    est = pb.GDEstimator(G=ex.G, T=[[1.0, 0.0]], P=[[1.0]], gamma_g=1000.0, gamma=10.0, theta_g0=np.zeros(2),
                         theta0=[4.0])
    x = np.array([0.0, 1.0])
    u = ex.beta(x, est.theta_hat, 0.0)
    online.start(x, u, ex.h(x, th))
    for k in range(int(round(t_final / dt))):
        u = ex.beta(x, est.theta_hat, k * dt)   # held over the sample
        x = Ad @ x + Bd * u[0]
        Y, Om = online.step(dt, x, u, ex.h(x, th))
        est.update(Y, Om, dt)
    return est, x


def test_digital_loop_converges_with_error_of_order_dt():
    errs = []
    for dt in (1e-2, 1e-3):
        est, x = run_digital_loop(dt)
        assert np.linalg.norm(x) < 1e-10
        assert np.all(np.isfinite(est.state))
        errs.append(abs(est.theta_hat[0] - ex.THETA_TRUE))
    assert errs[1] < 2e-3
    assert errs[0] / errs[1] > 5  # first order in the sampling period


def test_sampled_regression_requires_start():
    with pytest.raises(RuntimeError, match="start"):
        ex.pbep(10.0).sampled().step(0.01, np.zeros(2), np.zeros(1), np.zeros(1))
