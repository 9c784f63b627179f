"""IV-LS+D (powerbalance.estimators.ivlsd): the noise-aware online estimator (issue 9, item 7).

The configuration is that of ``benchmarks/bench_online_noise.py`` (``IVLSD``), which measures it
on both examples at 40 and 20 dB with the Cramér-Rao bounds of the runs.
"""

import warnings

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.diagnostics import StalledEstimatorWarning
from powerbalance.estimators.ivlsd import IVLSDEstimator, iv_mixing
from powerbalance.examples import circuit, ph_lti
from powerbalance.noise import BandLimitedNoise

EXTRA = {  # beyond the example's LS+D settings (T, P, gamma, theta0, f0; ph: its projection)
    "circuit": dict(T_span=[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], c_max=[10.0, 0.0], tau_m=1.0, psi0=1e4, tau_psi=0.3,
                    model_lower=[0.05, 0.05], model_upper=[10.0, 10.0],
                    projection=pb.Box([0.0, 0.0], [np.inf, np.inf])),
    "ph": dict(T_span=[[0.0, 1.0]], c_max=[10.0], tau_m=1.0, model_lower=[0.1]),
}
FILTER = {"circuit": ([25.0], [1.0, 10.0, 25.0]), "ph": 10.0}
MODULES = {"circuit": circuit, "ph": ph_lti}
RMS = {"circuit": np.array([20.23, 13.50]), "ph": np.array([0.0948, 0.0822])}  # of the noise-free G+D runs


def build(name, theta0=None, x0=None, lam=None):
    ex = MODULES[name].EXAMPLE
    cfg = dict(ex.settings_of("lsd"), **EXTRA[name])
    if theta0 is not None:
        cfg["theta0"] = theta0
    x0 = ex.x0 if x0 is None else np.asarray(x0, dtype=float)
    reg = ex.pbep(FILTER[name] if lam is None else lam)
    ctrl = pb.CertaintyEquivalentController(ex.beta, m=ex.plant.m, x_star=ex.x_star)
    est = IVLSDEstimator(G=ex.G, G_jacobian=ex.G_jacobian, plant=ex.plant, regression=reg, controller=ctrl,
                         x0=x0, sources=ex.sources, **cfg)
    return ex, reg, est, ctrl, x0


def run(name, *, noise=None, theta0=None, x0=None, rtol=1e-7, atol=1e-10):
    ex, reg, est, ctrl, x0 = build(name, theta0, x0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        return pb.simulate(ex.plant, reg, est, ctrl, theta=ex.theta, x0=x0, t_final=ex.t_final, sources=ex.sources,
                           rtol=rtol, atol=atol, n_points=401, measurement_noise=noise, x_bound=1e4), ex


def test_iv_mixing_is_exact_for_a_nonsymmetric_cross_moment():
    rng = np.random.default_rng(3)
    for _ in range(20):
        M = rng.standard_normal((3, 3)) * 10.0 ** rng.uniform(-2, 4, 3)
        G = rng.standard_normal(3)
        calY = np.empty(3)
        delta = iv_mixing(M, M @ G, 1e-2, calY)
        assert 0.0 <= delta < 1.0
        np.testing.assert_allclose(calY, delta * G, rtol=1e-8, atol=1e-12 * max(1.0, delta))
    calY = np.empty(3)
    assert iv_mixing(np.zeros((3, 3)), np.zeros(3), 1e-4, calY) == 0.0 and np.all(calY == 0.0)


def test_T_stays_in_the_declared_family():
    ex, reg, est, ctrl, x0 = build("circuit")
    s = est.state
    p = est.p
    rng = np.random.default_rng(0)
    for _ in range(10):
        M = rng.standard_normal((p, p))
        s[:p * p] = M.ravel()
        s[est._o_R:est._o_f] = (M @ M.T).ravel()
        T = est.T_of(s)
        c = T[0, 1]
        assert 0.0 <= c <= 10.0
        np.testing.assert_array_equal(T - np.array([[0.0, c, 0.0], [0.0, 0.0, 0.0]]), est.T)


@pytest.mark.parametrize("name, theta0", [("circuit", None), ("circuit", [3.0, 0.0]), ("ph", None), ("ph", [1.0])])
def test_noise_free_convergence(name, theta0):
    r, ex = run(name, theta0=theta0)
    assert r.status == 0
    assert np.abs(r.theta_hat[-1] - ex.theta).sum() < 1e-4
    assert r.delta[-1] > 0.99


def test_warm_up_of_psi():
    ex, reg, est, ctrl, x0 = build("circuit")
    assert est.psi_at(0.0) == pytest.approx(1e4)
    assert est.psi_at(20.0) == pytest.approx(1e-4, rel=1e-6)
    h = 1e-6
    assert est._dpsi_at(0.5) == pytest.approx((est.psi_at(0.5 + h) - est.psi_at(0.5 - h)) / (2 * h), rel=1e-5)


def test_ph_reaches_the_40_dB_target():
    sigma = RMS["ph"] / 10 ** (40 / 20)
    noise = BandLimitedNoise(sigma, t_final=20.0, rate=50.0, seed=1)
    r, ex = run("ph", noise=noise, rtol=1e-5, atol=1e-7)
    assert r.status == 0
    rel = np.abs(r.theta_hat[-1] - ex.theta) / ex.theta
    assert np.all(rel < 0.02), rel


@pytest.mark.slow
def test_circuit_reaches_the_40_dB_target():
    sigma = RMS["circuit"] / 10 ** (40 / 20)
    noise = BandLimitedNoise(sigma, t_final=20.0, rate=50.0, seed=1)
    r, ex = run("circuit", noise=noise, rtol=1e-5, atol=1e-7)
    assert r.status == 0
    rel = np.abs(r.theta_hat[-1] - ex.theta) / ex.theta
    assert np.all(rel < 0.02), rel


def test_sampled_face_follows_a_digital_loop():
    """ph in a ZOH digital loop fed by the online regression: as accurate as LS+D in the same loop."""
    import scipy.linalg

    dt, th = 1e-2, ph_lti.THETA
    A = np.array([[0.0, -ph_lti.A_ROT], [ph_lti.A_ROT, 0.0]])
    H = np.zeros((3, 3))
    H[:2, :2], H[:2, 2] = A * dt, np.array([th[0], th[0] ** 2]) * dt
    E = scipy.linalg.expm(H)
    finals = []
    for est in (build("ph")[2], ph_lti.EXAMPLE.build("lsd")[1]):   # both on F1 = 10/(p+10)
        online = ph_lti.pbep(10.0).sampled()
        x = np.array([0.0, 1.0])
        online.start(x, ph_lti.beta(x, est.theta_hat, 0.0), ph_lti.h(x, th))
        for k in range(500):
            u = ph_lti.beta(x, est.theta_hat, k * dt)
            x = E[:2, :2] @ x + E[:2, 2] * u[0]
            est.update(*online.step(dt, x, u, ph_lti.h(x, th)), dt)
        finals.append(est.theta_hat[0])
    assert abs(finals[0] - th[0]) < 0.1
    assert abs(finals[0] - finals[1]) < 0.02


def test_bad_arguments():
    ex, reg, est, ctrl, x0 = build("circuit")
    cfg = dict(ex.settings_of("lsd"), **EXTRA["circuit"])
    kw = dict(G=ex.G, plant=ex.plant, regression=reg, controller=ctrl, x0=x0, sources=ex.sources, **cfg)
    with pytest.raises(TypeError, match="plant"):
        IVLSDEstimator(**dict(kw, plant="circuit"))
    with pytest.raises(TypeError, match="controller"):
        IVLSDEstimator(**dict(kw, controller=ex.beta))
    with pytest.raises(ValueError, match="regression"):
        IVLSDEstimator(**dict(kw, regression=ph_lti.pbep(10.0)))
    with pytest.raises(ValueError, match="sources"):
        IVLSDEstimator(**dict(kw, sources=None))
    with pytest.raises(ValueError, match="model_lower"):
        IVLSDEstimator(**dict(kw, model_lower=[1.0, 1.0], model_upper=[0.5, 0.5]))
    with pytest.raises(ValueError, match="tau_m"):
        IVLSDEstimator(**dict(kw, tau_m=-1.0))
    with pytest.raises(TypeError, match="compiled_step"):
        est.compiled_step()
