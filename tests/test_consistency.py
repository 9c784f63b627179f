"""check_power_balance: dS/dt = -d + s of a power balance along its plant; simulate warns on a mismatch."""

import warnings

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.consistency import PowerBalanceMismatchWarning, check_power_balance
from powerbalance.examples import circuit, ph_lti


def _drag(with_supply=True, storage_factor=0.5):
    """m v' = u - b v - v^3 / 2 (theta = (m, b)): S = m v^2 / 2, d = b v^2 + v^4 / 2, s = u v."""
    plant = pb.Plant(lambda x, th: np.array([-(th[1] * x[0] + 0.5 * x[0] ** 3) / th[0]]),
                     lambda x, th: np.array([[1.0 / th[0]]]), h=lambda x, th: np.array([x[0]]),
                     n=1, m=1, n_p=1, q=2, theta=[2.0, 0.7])
    extra = dict(b_s=lambda x, u, y: u[0] * y[0]) if with_supply else {}
    bal = pb.PowerBalance(q=2, n=1, n_p=1, phi_S=lambda x: np.array([storage_factor * x[0] ** 2]),
                          G_S=lambda th: np.array([th[0]]), phi_d=lambda x: np.array([x[0] ** 2]),
                          G_d=lambda th: np.array([th[1]]), b_d=lambda x: 0.5 * x[0] ** 4, theta=[2.0, 0.7], **extra)
    return plant, bal


def test_the_papers_examples_balance():
    for ex in (circuit.EXAMPLE, ph_lti.EXAMPLE):
        bal = ex.build("gd")[0].power_balance
        x = ex.x0 + np.random.default_rng(3).normal(size=(12, ex.x0.size))
        r = check_power_balance(ex.plant, bal, ex.theta, x=x)
        assert r.ok and r.relative < 1e-9 and r.n_points == 12


@pytest.mark.parametrize("kwargs, bad", [({}, False), ({"with_supply": False}, True), ({"storage_factor": 1.0}, True)])
def test_a_missing_or_wrong_term_is_found(kwargs, bad):
    plant, bal = _drag(**kwargs)
    r = check_power_balance(plant, bal, [2.0, 0.7])
    assert r.ok is (not bad)
    if bad:
        assert r.relative > 1e-2 and "does not describe the plant" in r.message
    else:
        assert r.relative < 1e-9


def test_simulate_warns_once_per_plant_and_power_balance():
    plant, bal = _drag(with_supply=False)
    reg = pb.PBEP(bal, filter=10.0)
    est = pb.GDEstimator(G=lambda th: np.asarray(th, dtype=float), T=np.eye(2), P=np.eye(2), gamma_g=100.0,
                         gamma=50.0, theta_g0=np.zeros(2), theta0=[1.0, 1.0])
    ctrl = pb.CertaintyEquivalentController(lambda x, th, t: np.array([np.sin(t)]), m=1)
    kw = dict(theta=[2.0, 0.7], x0=[0.0], t_final=0.2, engine="scipy", stall=None)
    with pytest.warns(PowerBalanceMismatchWarning, match="supply s = u_p"):
        pb.simulate(plant, reg, est, ctrl, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PowerBalanceMismatchWarning)
        pb.simulate(plant, reg, est, ctrl, **kw)                    # checked already: silent


def test_bad_points_are_named():
    plant, bal = _drag()
    with pytest.raises(ValueError, match=r"x: expected shape \(k, 1\)"):
        check_power_balance(plant, bal, [2.0, 0.7], x=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"u_p: expected shape \(3, 1\)"):
        check_power_balance(plant, bal, [2.0, 0.7], x=np.zeros((3, 1)), u_p=np.zeros((2, 1)))
    with pytest.raises(ValueError, match="no sample point gave finite values"):
        check_power_balance(plant, bal, [2.0, 0.7], x=np.full((2, 1), np.nan))
