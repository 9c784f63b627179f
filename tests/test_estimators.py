"""Estimators against closed forms, and the properties of the exact sampled step."""

import numpy as np
import pytest
from numba import njit
from scipy.integrate import solve_ivp

import powerbalance as pb

THETA = np.array([1.0, 1.5])
T_CIRCUIT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def G_circuit(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def make_gd(G=G_circuit, **kw):
    args = dict(G=G, T=T_CIRCUIT, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3),
                theta0=np.array([0.5, 0.5]))
    args.update(kw)
    return pb.GDEstimator(**args)


# ---------------------------------------------------------------- gradient
@pytest.mark.parametrize("dt", [1e-4, 0.01, 0.5, 10.0])
def test_gradient_scalar_closed_form_exact_at_any_dt(dt):
    gamma, w, th_star, th0 = 3.0, 1.7, 2.0, -1.0
    est = pb.GradientEstimator(gamma=gamma, theta0=[th0])
    t = 0.0
    for _ in range(20):
        est.update(w * th_star, [w], dt)
        t += dt
        ref = th_star + (th0 - th_star) * np.exp(-gamma * w * w * t)
        assert est.theta_hat[0] == pytest.approx(ref, rel=1e-13, abs=1e-13)


def test_gradient_excited_only_on_unit_interval_freezes():
    gamma, th_star, th0 = 2.0, 1.0, 0.0
    est = pb.GradientEstimator(gamma=gamma, theta0=[th0])
    dt = 0.01
    for k in range(300):
        w = 1.0 if k * dt < 1.0 - 1e-12 else 0.0
        est.update(w * th_star, [w], dt)
    assert est.theta_hat[0] == pytest.approx(th_star + (th0 - th_star) * np.exp(-gamma), rel=1e-12)


def test_gradient_vector_y_matches_matrix_exponential(rng):
    import scipy.linalg
    Om = rng.normal(size=(3, 2))
    Theta = np.array([1.0, -2.0, 0.5])
    Y = Om.T @ Theta
    est = pb.GradientEstimator(gamma=4.0, theta0=np.zeros(3))
    est.update(Y, Om, 0.3)
    M = scipy.linalg.expm(-4.0 * 0.3 * Om @ Om.T)
    np.testing.assert_allclose(est.theta_hat, Theta + M @ (np.zeros(3) - Theta), rtol=1e-12, atol=1e-13)


# ---------------------------------------------------------------- G+D scalar closed form
def _scalar_gd(**kw):
    args = dict(G=lambda th: np.array([th[0]]), T=[[1.0]], P=[[1.0]], gamma_g=5.0, gamma=2.0,
                theta_g0=[0.0], theta0=[0.0])
    args.update(kw)
    return pb.GDEstimator(**args)


def _scalar_gd_reference(t, a, gamma, th_star, th0):
    I = t - 2 * (1 - np.exp(-a * t)) / a + (1 - np.exp(-2 * a * t)) / (2 * a)
    return th_star + (th0 - th_star) * np.exp(-gamma * I)


def test_gd_scalar_continuous_matches_closed_form():
    w, th_star = 0.8, 3.0
    est = _scalar_gd()
    y, om = np.array([w * th_star]), np.array([[w]])
    sol = solve_ivp(lambda t, s: est.rhs(s, y, om), (0, 4), est.state, method="Radau", rtol=1e-12, atol=1e-13,
                    dense_output=True)
    for t in (0.5, 1.0, 2.0, 4.0):
        s = sol.sol(t)
        assert s[-1] == pytest.approx(_scalar_gd_reference(t, 5.0 * w * w, 2.0, th_star, 0.0), rel=1e-7)
        assert s[1] == pytest.approx(np.exp(-5.0 * w * w * t), rel=1e-7)  # Phi


def test_gd_scalar_sampled_converges_first_order_to_closed_form():
    w, th_star, t_end = 0.8, 3.0, 2.0
    ref = _scalar_gd_reference(t_end, 5.0 * w * w, 2.0, th_star, 0.0)
    errs = []
    for n in (100, 200, 400):
        est = _scalar_gd()
        for _ in range(n):
            est.update(w * th_star, [w], t_end / n)
        assert est.Phi[0, 0] == pytest.approx(np.exp(-5.0 * w * w * t_end), rel=1e-13)  # first stage exact
        errs.append(abs(est.theta_hat[0] - ref))
    assert errs[-1] < 2e-3
    assert 1.7 < errs[0] / errs[1] < 2.3 and 1.7 < errs[1] / errs[2] < 2.3


def test_gd_two_directions_excited_one_after_the_other():
    """Delta = 0 until both directions are excited: theta_hat does not move (exact zero), then converges."""
    G = lambda th: np.array([th[0], th[0] + th[1]])
    est = pb.GDEstimator(G=G, T=np.eye(2), P=np.eye(2), gamma_g=20.0, gamma=5.0, theta_g0=np.zeros(2),
                         theta0=np.array([0.3, -0.2]))
    th_star = np.array([1.0, 2.0])
    Gs = G(th_star)
    dt = 0.01
    for k in range(100):  # direction e1 only
        est.update(Gs[0], [1.0, 0.0], dt)
        assert est.delta == 0.0
        assert est.theta_hat.tolist() == [0.3, -0.2]
    for k in range(100):  # then e2
        est.update(Gs[1], [0.0, 1.0], dt)
    assert est.delta == pytest.approx((1 - np.exp(-20.0)) ** 2, rel=1e-12)
    for k in range(2000):  # no more excitation: mixing keeps converging
        est.update(0.0, [0.0, 0.0], dt)
    np.testing.assert_allclose(est.theta_hat, th_star, atol=1e-8)


# ---------------------------------------------------------------- properties of the exact step
@pytest.mark.parametrize("dt", [1e-5, 1e-2, 1.0, 10.0])
def test_first_stage_identity_and_phi_norm_non_increasing(rng, dt):
    est = make_gd(theta_g0=np.array([0.3, -1.0, 2.0]))
    Gt = G_circuit(THETA)
    norm_prev = np.linalg.norm(est.Phi, 2)
    for _ in range(200):
        om = rng.normal(size=3) * rng.choice([0.0, 1e-3, 1.0, 30.0])
        est.update(float(om @ Gt), om, dt)
        resid = est.theta_g - est.Phi @ est.theta_g0 - (np.eye(3) - est.Phi) @ Gt
        assert np.abs(resid).max() < 1e-11
        norm = np.linalg.norm(est.Phi, 2)
        assert norm <= norm_prev * (1 + 1e-12)
        norm_prev = norm
        assert np.all(np.isfinite(est.theta_hat))


def test_zero_delta_gives_exact_zero_update():
    est = make_gd()
    th0 = est.theta_hat.copy()
    for _ in range(10):  # only direction 3 excited: I - Phi singular
        est.update(THETA[1] * 5.0, [0.0, 0.0, 5.0], 0.01)
    assert est.delta == 0.0
    assert np.array_equal(est.theta_hat, th0)
    assert np.all(np.isfinite(est.calY))


# step == batch and numba == python for G+D: tests/test_estimators_ext.py (parametrised over every estimator)


# sampled -> continuous as dt -> 0: tests/test_estimators_ext.py (every estimator, G+D with these gains)


def test_gd_state_is_never_corrupted_by_bad_signal():
    est = make_gd()
    est.update(1.0, [1.0, 0.5, 0.2], 0.01)
    before = est.state
    with pytest.raises(ValueError, match="omega"):
        est.update(1.0, [np.nan, 0.0, 0.0], 0.01)
    with pytest.raises(ValueError, match="y"):
        est.update(np.inf, [1.0, 0.0, 0.0], 0.01)
    assert np.array_equal(est.state, before)


def test_gd_non_finite_G_raises_and_keeps_state():
    def G_bad(th):
        return np.array([th[0], np.nan if th[0] > 0.6 else th[0] ** 2, th[1]])

    est = make_gd(G=G_bad, theta0=np.array([0.5, 0.5]))
    Gt = G_circuit(THETA)
    with pytest.raises((FloatingPointError, ValueError)):
        for _ in range(1000):
            for om in np.eye(3):
                est.update(float(om @ Gt), om, 0.01)
    assert np.all(np.isfinite(est.state))
