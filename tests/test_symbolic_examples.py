"""Examples built with the symbolic front-end: two-link arm (Euler-Lagrange) and DC motor + pendulum."""

import numpy as np
import pytest
import sympy as sp

from powerbalance.examples import dc_motor, manipulator


@pytest.fixture(scope="module")
def arm_run():
    return manipulator.simulate(t_final=4.0, n_points=401)


def test_arm_separation_and_A6(arm_run):
    model = manipulator.symbolic_model()
    mp, r = model.params
    assert list(model.separation.G) == [mp, mp * r, mp * r ** 2]      # nonlinear in (m_p, r): p = 3, q = 2
    assert model.verification["power_balance"].startswith("symbolic")
    with pytest.raises(ValueError, match="assumption A6"):
        model.standard_lre(10.0)
    reg = model.inverse_dynamics_regressor()
    assert reg.n_w == 3 and [sp.simplify(a - b) for a, b in zip(reg.C, model.separation.G)] == [0, 0, 0]


def test_arm_gd_converges_and_tracks(arm_run):
    r = arm_run
    assert r.success
    np.testing.assert_allclose(r.theta_hat[-1], manipulator.THETA, atol=1e-6)
    assert np.abs(r.theta_hat[r.t >= 2.0] - manipulator.THETA).max() < 1e-5
    assert np.abs(r.x[-1] - r.x_star[-1]).max() < 1e-4                 # error dynamics poles at -5 once theta is known
    assert r.delta[-1] > 0.1


def test_arm_regression_identity_holds(arm_run):
    """Y = Omega^T G(theta) along the closed loop (exact start-up of the filters)."""
    r = arm_run
    G = manipulator.example().G
    resid = r.y[:, 0] - np.einsum("kp,p->k", r.omega[:, :, 0], G(manipulator.THETA))
    assert np.abs(resid).max() < 1e-6 * max(1.0, np.abs(r.y).max())


def test_dc_motor_gd_converges():
    model = dc_motor.symbolic_model()
    m, l, R = model.params
    assert list(model.separation.G) == [l * m, l ** 2 * m, R]
    ex = dc_motor.example()
    assert ex.notes["A4"].startswith("A4 holds") and "proved" in ex.notes["A4"]
    r = dc_motor.simulate(t_final=3.0, n_points=301)
    assert r.success
    np.testing.assert_allclose(r.theta_hat[-1], dc_motor.THETA, atol=1e-5)
    err = np.abs(r.x[:, 1] - r.x_star[:, 1])
    assert err[-1] < 0.02 and err[-1] < 0.2 * err[r.t <= 1.0].max()      # error poles near -1.9 1/s


def test_dc_motor_standard_lre_and_recovery():
    ex = dc_motor.example()
    Theta = np.asarray(ex.C(dc_motor.THETA))
    np.testing.assert_allclose(dc_motor.recover(Theta), dc_motor.THETA, rtol=1e-12)
    lre = ex.standard_lre(10.0)
    x, up = np.array([0.5, 0.3, -0.7]), np.array([2.0])
    z = lre.initial_state(x, up, x[:1])
    Y, Om = lre.signals(z, x, up, x[:1])
    assert Om.shape == (3, 3) and np.allclose(Y, Om.T @ Theta)        # the identity of Prop. 2 at t = 0


@pytest.mark.slow
def test_arm_long_run_fast_engine():
    r = manipulator.simulate(t_final=15.0, engine="fast", n_points=301)
    assert r.success
    np.testing.assert_allclose(r.theta_hat[-1], manipulator.THETA, atol=1e-5)


def test_manipulator_has_no_standard_scheme_and_says_why():
    from powerbalance.examples import manipulator

    with pytest.raises(ValueError, match=r"'gradient' is not available for the manipulator example: assumption A6"):
        manipulator.simulate("gradient")
