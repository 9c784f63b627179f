"""(Q, S, R) supply rates (remark P2): separation, sizes, and a dissipative but not passive plant.

The plant ``x' = -a x + u``, ``y = c x - delta u`` (``theta = (a, delta)``, ``c`` known) has the transfer
function ``G(s) = -delta + c / (s + a)``: its Nyquist plot ends at ``-delta < 0`` (not passive: no storage
with ``s = y u``, by the KYP lemma ``Re G(jw) >= 0`` would be needed), and for ``c <= 2 a delta`` its L2 gain
is ``delta`` (``|G(jw)|^2 = delta^2 + c (c - 2 a delta) / (a^2 + w^2)``). With ``S = c delta x^2`` the power
balance ``dS/dt = -d + s`` holds with the QSR rate ``s = delta^2 u^2 - y^2`` (``Q = -1``, ``R = delta^2``) and
``d = (2 a c delta - c^2) x^2 >= 0``.
"""

from __future__ import annotations

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.qsr import QSRSupply, qsr_supply

C = 1.5
THETA = np.array([1.0, 1.0])          # (a, delta); c = 1.5 <= 2 a delta


def lti_plant():
    return pb.Plant(lambda x, th: np.array([-th[0] * x[0]]), lambda x, th: np.array([[1.0]]),
                    h=lambda x, th: np.array([C * x[0]]), j=lambda x, th: np.array([[-th[1]]]),
                    n=1, m=1, q=2, theta=THETA)


def lti_balance(supply):
    return pb.PowerBalance(q=2, n=1, n_p=1, supply=supply,
                           phi_S=lambda x: np.array([C * x[0] ** 2]), G_S=lambda th: np.array([th[1]]),
                           phi_d=lambda x: np.array([2.0 * C * x[0] ** 2]), G_d=lambda th: np.array([th[0] * th[1]]),
                           b_d=lambda x: -C ** 2 * x[0] ** 2, theta=THETA)


def G_lti(th):
    """``G = (G_s, G_S, G_d) = (delta^2, delta, a delta)``."""
    return np.array([th[1] ** 2, th[1], th[0] * th[1]])


def test_lti_plant_is_dissipative_for_the_l2_rate_but_not_passive():
    a, delta = THETA
    w = np.logspace(-3, 4, 2000)
    Gjw = -delta + C / (1j * w + a)
    assert Gjw.real.min() < -0.5 * delta                     # the Nyquist plot leaves the right half plane
    assert np.abs(Gjw).max() <= delta * (1 + 1e-12)          # finite L2 gain delta (bounded real)
    assert C <= 2 * a * delta                                # d >= 0, S = c delta x^2 >= 0


def test_qsr_separation_matches_the_quadratic_form():
    """General Q (theta entry off the diagonal), S constant, R a matrix function, y from an output map."""
    rng = np.random.default_rng(3)
    Qc = rng.standard_normal((2, 2))
    Qc = Qc + Qc.T
    Sc = rng.standard_normal((2, 3))

    def R(th):
        M = np.diag([th[0] ** 2, th[1], 3.0])
        M[0, 2] = M[2, 0] = th[0] * th[1]
        return M

    out = lambda x: np.array([x[0] + x[1], x[1] ** 2])
    sup = qsr_supply(Q=[[Qc[0, 0], lambda th: th[0]], [lambda th: th[0], Qc[1, 1]]], S=Sc, R=R, output=out)
    phi, G, b = sup.pieces(q=2, n=2, n_p=3)
    assert sup.names == ["Q[0,1]", "R[0,0]", "R[0,2]", "R[1,1]"]   # R[2,2] = 3 is constant: in b_s
    for _ in range(5):
        x, u, th = rng.standard_normal(2), rng.standard_normal(3), rng.standard_normal(2)
        y = out(x)
        Q = Qc.copy()
        Q[0, 1] = Q[1, 0] = th[0]
        s = y @ Q @ y + 2 * y @ Sc @ u + u @ R(th) @ u
        assert phi(x, u, None) @ G(th) + b(x, u, None) == pytest.approx(s, rel=1e-12, abs=1e-12)


def test_qsr_in_power_balance_uses_port_outputs():
    sup = qsr_supply(Q=-1.0, R=[[lambda th: th[1] ** 2]])
    pbal = lti_balance(sup)
    assert pbal.supply is sup and sup.names == ["R[0,0]"]
    assert pbal.sizes == {"s": 1, "S": 1, "d": 1}
    np.testing.assert_allclose(pbal.G(THETA), G_lti(THETA))
    # the power balance: dS/dt = s - d at a random point
    x, u = np.array([0.7]), np.array([-0.3])
    a, delta = THETA
    y = np.array([C * x[0] - delta * u[0]])
    net = pbal.evaluate(x, u, y, THETA)["net_supply"]
    dS = 2 * C * delta * x[0] * (-a * x[0] + u[0])
    assert net == pytest.approx(dS, rel=1e-12)


def test_pbep_holds_along_a_run_and_gd_converges():
    reg = pb.PBEP(lti_balance(qsr_supply(Q=-1.0, R=[[lambda th: th[1] ** 2]])), 10.0)
    # W = T G = (a delta, delta): Jacobian [[delta, a], [0, 1]], P-monotone (P = I) where delta > a^2 / 4
    est = pb.GDEstimator(G=G_lti, T=[[0, 0, 1], [0, 1, 0]], P=np.eye(2), gamma_g=100.0, gamma=20.0,
                         theta_g0=np.zeros(3), theta0=[0.5, 0.5])
    u = pb.multisine(20.0, band=(0.1, 3.0), amplitude=1.0, n_freq=6)
    r = pb.simulate(lti_plant(), reg, est, u, theta=THETA, x0=[0.0], t_final=20.0, n_points=2001, stall=None)
    assert r.success
    res = r.regression_residual(G_lti(THETA))
    assert np.max(np.abs(res)) < 1e-9 * max(1.0, np.max(np.abs(r.y)))
    np.testing.assert_allclose(r.theta_hat[-1], THETA, atol=1e-4)
    # not passive: from x(0) = 0 a passive system (storage S >= 0, S(0) = 0 for the available storage of an
    # LTI system) has int_0^t y u >= S(x(t)) >= 0 for every t; here the supplied energy goes negative
    yv = C * r.x[:, 0] - THETA[1] * r.u[:, 0]
    energy = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(r.t) * (yv[1:] * r.u[1:, 0] + yv[:-1] * r.u[:-1, 0]))])
    assert energy.min() < -0.1
    # while the L2 supply int (delta^2 u^2 - y^2) >= S(x(t)) - S(0) >= 0 holds
    l2 = THETA[1] ** 2 * r.u[:, 0] ** 2 - yv ** 2
    supplied = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(r.t) * (l2[1:] + l2[:-1]))])
    assert np.all(supplied >= C * THETA[1] * r.x[:, 0] ** 2 - 1e-6)


def test_matrix_function_entries_constant_at_the_probes_go_to_b():
    sup = qsr_supply(Q=lambda th: np.array([[th[0], 2.0], [2.0, 1.0]]))
    phi, G, b = sup.pieces(q=1, n=1, n_p=2)
    assert sup.names == ["Q[0,0]"]
    y = np.array([0.3, -1.2])
    assert phi(None, np.zeros(2), y) @ G(np.array([4.0])) + b(None, np.zeros(2), y) == \
        pytest.approx(y @ np.array([[4.0, 2.0], [2.0, 1.0]]) @ y)


def test_all_constant_rate_is_only_b():
    phi, G, b = qsr_supply(S=0.5).pieces(q=1, n=1, n_p=1)      # passivity: s = y u
    assert phi is None and G is None
    assert b(None, np.array([2.0]), np.array([3.0])) == pytest.approx(6.0)


@pytest.mark.parametrize("kwargs, n_p, match", [
    (dict(Q=np.eye(2)), 1, r"Q: expected a \(1, 1\) matrix"),
    (dict(S=np.zeros((1, 2))), 1, r"S: expected a \(1, 1\) matrix \(n_y = 1 outputs by n_p = 1 ports\)"),
    (dict(R=np.eye(3)), 2, r"R: expected a \(2, 2\) matrix"),
    (dict(R=lambda th: np.eye(3)), 2, r"R: expected a \(2, 2\) matrix"),
    (dict(Q=[[1.0, 2.0], [0.0, 1.0]]), 2, r"Q: expected a symmetric matrix"),
    (dict(R=[[1.0, lambda th: th[0]], [0.0, 1.0]]), 2, r"R: expected a symmetric matrix"),
    (dict(Q=np.zeros((2, 2, 2))), 2, r"Q: expected a matrix \(2-D"),
])
def test_wrong_sizes_are_clear_errors(kwargs, n_p, match):
    with pytest.raises(ValueError, match=match):
        qsr_supply(**kwargs).pieces(q=1, n=1, n_p=n_p)


def test_output_map_sets_n_y():
    sup = qsr_supply(Q=-np.eye(2), S=np.zeros((2, 1)), output=lambda x: np.array([x[0], 2 * x[0]]))
    with pytest.raises(ValueError, match=r"Q: expected a \(1, 1\)"):
        qsr_supply(Q=-np.eye(2)).pieces(q=1, n=1, n_p=1)
    assert sup.pieces(q=1, n=1, n_p=1)[2](np.array([1.0]), np.zeros(1), None) == pytest.approx(-5.0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least one of Q, S, R"):
        qsr_supply()
    with pytest.raises(TypeError, match="Q: expected a matrix"):
        qsr_supply(Q="eye")
    with pytest.raises(TypeError, match="output: expected a callable"):
        qsr_supply(Q=1.0, output=3.0)
    with pytest.raises(TypeError, match="supply: expected a QSRSupply"):
        pb.PowerBalance(q=1, n=1, n_p=1, supply=(1, 2, 3))
    with pytest.raises(ValueError, match="supply: the QSR rate is the whole supply term; expected no phi_s"):
        pb.PowerBalance(q=1, n=1, n_p=1, supply=qsr_supply(R=[[lambda th: th[0]]]), phi_s=lambda x, u, y: u,
                        G_s=lambda th: th)
    assert isinstance(qsr_supply(Q=1.0), QSRSupply)
