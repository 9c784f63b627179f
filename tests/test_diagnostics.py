"""Excitation diagnostics (A7) against closed forms, and the stall detector on the paper's circuit."""

import warnings

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.diagnostics import (StallCriterion, StalledEstimatorWarning, cumulative_gram, detect_stall,
                                      effective_rate, excitation, excitation_time, lambda_min_window, windowed_gram)
from powerbalance.examples import circuit


def rotating(t):
    return np.stack([np.cos(t), np.sin(t)], axis=1)


def test_windowed_gram_of_a_rotating_regressor_matches_closed_form():
    """int_{t-w}^t (cos, sin)(cos, sin)^T ds = w/2 I + [[sin 2s, -cos 2s], [-cos 2s, -sin 2s]]/4 evaluated."""
    t = np.linspace(0.0, 10.0, 20001)
    w = 1.5
    Gm = windowed_gram(t, rotating(t), w)
    k = 15000
    a, b = t[k] - w, t[k]
    ref = np.array([[(b - a) / 2 + (np.sin(2 * b) - np.sin(2 * a)) / 4, (np.sin(b) ** 2 - np.sin(a) ** 2) / 2],
                    [(np.sin(b) ** 2 - np.sin(a) ** 2) / 2, (b - a) / 2 - (np.sin(2 * b) - np.sin(2 * a)) / 4]])
    np.testing.assert_allclose(Gm[k], ref, atol=1e-7)
    lam = lambda_min_window(t, rotating(t), w)
    assert lam[k] == pytest.approx(np.linalg.eigvalsh(ref)[0], abs=1e-7)
    assert lam[0] == 0.0


def test_excitation_time_of_directions_excited_one_after_the_other():
    """e1 on [0, 1), e2 on [1, 2): lambda_min(int_0^t) = t - 1 on [1, 2], so t_c(level) = 1 + level."""
    t = np.linspace(0.0, 3.0, 30001)
    Om = np.zeros((t.size, 2))
    Om[t < 1.0, 0] = 1.0
    Om[(t >= 1.0) & (t < 2.0), 1] = 1.0
    assert excitation_time(t, Om, 0.25) == pytest.approx(1.25, abs=2e-4)
    assert excitation_time(t, Om, 1.5) is None
    C = cumulative_gram(t, Om)
    np.testing.assert_allclose(C[-1], np.eye(2), atol=2e-4)


def test_effective_rate_and_excitation_of_a_record():
    t = np.linspace(0, 2, 201)
    d = np.linspace(0, 1, 201)
    np.testing.assert_allclose(effective_rate(d, 3.0), 3.0 * d ** 2)
    diag = excitation(t=t, omega=rotating(t), delta=d, gamma=3.0, window=0.5, level=0.1)
    np.testing.assert_allclose(diag.rate, 3.0 * d ** 2)
    assert diag.t_c is not None and 0.5 < diag.t_c < 2.0
    with pytest.raises(ValueError, match=r"Omega: expected shape"):
        excitation(t=t, omega=np.ones((5, 2)))
    with pytest.raises(ValueError, match=r"t: expected a strictly increasing"):
        excitation(t=t[::-1], omega=rotating(t))
    with pytest.raises(ValueError, match=r"window: expected a positive scalar"):
        lambda_min_window(t, rotating(t), -1.0)


@pytest.mark.parametrize("rate, stalled, since", [
    (np.full(101, 1e-4), True, 0.0),                                       # never excited
    (np.where(np.linspace(0, 10, 101) < 2, 100.0, 0.0), False, 2.0),       # converged, then excitation ended
    (np.where(np.linspace(0, 10, 101) < 7, 1.0, 0.0), False, 7.0),         # below threshold for 3 s only (< 5 s)
    (np.full(101, 0.5), False, None),                                      # slow but excited
    (np.where(np.linspace(0, 10, 101) < 1, 0.5, 1e-6), True, 1.0),         # a little, then nothing
])
def test_detect_stall_cases(rate, stalled, since):
    t = np.linspace(0, 10, 101)
    r = detect_stall(t, rate, StallCriterion())
    assert r.stalled is stalled
    if since is None:
        assert r.since is None
    else:
        assert r.since == pytest.approx(since, abs=1e-9)
    assert set(r.to_dict()) >= {"stalled", "since", "rate_final", "budget", "criterion", "message"}


def test_stall_criterion_rejects_bad_values():
    with pytest.raises(ValueError, match=r"duration: expected a positive scalar"):
        StallCriterion(duration=0.0)


@pytest.fixture(scope="module")
def stalled_gd():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = circuit.simulate("gd", theta0=np.array([3.0, 3.0]), n_points=401)
    return r, caught


def test_paper_gd_stall_is_detected_and_warned(stalled_gd):
    """NOTES: from theta_hat(0) = (3, 3) G+D stalls with Delta ~ 1e-3; the detector says so."""
    r, caught = stalled_gd
    assert abs(r.delta[-1] - 1e-3) < 5e-4
    assert np.abs(r.theta_hat[-1] - circuit.THETA).sum() > 1.0
    assert r.stalled and r.stall.since == 0.0 and r.stall.budget < 1e-2
    assert any(issubclass(w.category, StalledEstimatorWarning) for w in caught)
    msg = [str(w.message) for w in caught if issubclass(w.category, StalledEstimatorWarning)][0]
    assert "stalled" in msg and "A7" in msg
    diag = r.excitation(window=1.0, level=1.0)
    assert diag.rate.max() < 1e-2
    assert diag.lambda_min_cumulative[-1] > 0  # Omega is interval exciting: the stall is the first stage's


def test_lsd_from_the_same_start_converges_without_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", StalledEstimatorWarning)
        r = circuit.simulate("lsd", theta0=np.array([3.0, 3.0]), n_points=401)
    assert not r.stalled and r.stall.budget > 100
    np.testing.assert_allclose(r.theta_hat[-1], circuit.THETA, atol=1e-6)


def test_stall_check_can_be_disabled_and_is_in_the_result():
    r = circuit.simulate("lsd", t_final=1.0, n_points=51, stall=None)
    assert r.stall is None and not r.stalled
    r = circuit.simulate("lsd", t_final=1.0, n_points=51)
    assert isinstance(r.stall, pb.StallReport)


def test_measurement_noise_is_seeded_and_only_in_the_regression():
    noise = pb.BandLimitedNoise([0.5, 0.5], t_final=2.0, seed=3)
    np.testing.assert_array_equal(noise(0.731), pb.BandLimitedNoise([0.5, 0.5], t_final=2.0, seed=3)(0.731))
    clean = circuit.simulate("lsd", t_final=2.0, n_points=201)
    noisy = circuit.simulate("lsd", t_final=2.0, n_points=201, measurement_noise=noise, rtol=1e-6, atol=1e-8)
    assert noisy.success
    assert np.abs(noisy.y - clean.y).max() > 1e-3            # the regression sees the noise
    assert "measurement_noise" in noisy.settings
    with pytest.raises(ValueError, match=r"measurement_noise: expected it to return shape \(2,\)"):
        circuit.simulate("lsd", t_final=0.1, measurement_noise=lambda t: np.zeros(3))


def test_x_bound_stops_an_exploding_loop():
    from powerbalance.examples import ph_lti

    phi = 3 * np.pi / 5  # theta_hat(0) = 0.25 destabilises the certainty-equivalent loop; G+D cannot recover
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        r = ph_lti.simulate("gd", theta0=[0.25], x0=[np.cos(phi), np.sin(phi)], x_bound=100.0, n_points=401)
    assert r.status == 1 and "x_bound" in r.message
    assert r.t[-1] < 20.0 and np.abs(r.x).max() <= 100.0 * 1.01
    ok = ph_lti.simulate("lsd", theta0=[0.25], x0=[np.cos(phi), np.sin(phi)], x_bound=100.0, n_points=401)
    assert ok.status == 0 and abs(ok.theta_hat[-1, 0] - 2.0) < 1e-6


# -- divergence: does the estimate still explain its regression? ------------------------------------------------
def _fake_run(theta_hat, G, N=50, p=3, seed=0, theta=None):
    """A result-like record with Y = Omega^T G(theta) exactly (m = 1)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    omega = rng.normal(size=(N, p, 1))
    theta = np.asarray(theta_hat[-1] if theta is None else theta, dtype=float)
    y = np.einsum("kpm,p->km", omega, G(theta))
    return SimpleNamespace(t=np.linspace(0, 1, N), y=y, omega=omega, theta_hat=np.asarray(theta_hat, dtype=float),
                           settings={})


def _G(th):
    return np.array([th[0], th[0] * th[1], th[1]])


def test_regression_misfit_tells_an_estimate_that_explains_Y_from_one_that_does_not():
    from powerbalance.diagnostics import regression_misfit

    good = _fake_run(np.tile([1.0, 1.5], (50, 1)), _G)
    assert regression_misfit(good, _G) < 1e-12
    wild = _fake_run(np.tile([1.0, -4e6], (50, 1)), _G, theta=[1.0, 1.5])
    assert regression_misfit(wild, _G) > 1e5
    flat = _fake_run(np.tile([1.0, 1.5], (50, 1)), _G)
    flat.y[:] = 0.0
    assert regression_misfit(flat, _G) is None                       # Y zero on the tail: nothing to tell

    def broken(th):
        raise OverflowError("G at a wild estimate")

    assert regression_misfit(good, broken) is None
    gradient = _fake_run(np.tile(_G([1.0, 1.5]), (50, 1)), lambda th: th)   # theta_hat estimates G(theta)
    assert regression_misfit(gradient, None) < 1e-12


def test_a_large_estimate_that_explains_its_regression_is_not_flagged():
    from powerbalance.diagnostics import check_divergence

    th = np.minimum(np.linspace(0.0, 1.5, 50), 1.0)[:, None] * np.array([2e4, 3e4])   # grows 3e4-fold, then right
    run = _fake_run(th, _G)
    est = type("Est", (), {"G": staticmethod(_G)})()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        misfit = check_divergence(run, est)
    assert misfit < 1e-9 and run.settings["regression_misfit"] == misfit
    small = _fake_run(np.tile([1.0, 1.5], (50, 1)), _G)
    assert check_divergence(small, est) is None and "regression_misfit" not in small.settings   # no G calls


def test_simulate_warns_when_a_wrong_T_makes_G_D_diverge():
    """The circuit with T acting on G's third block with the wrong sign (A4 violated): theta_hat_2 runs away
    (to ~1e303, the run stops non-finite), the run says why; the paper's T gives no such warning."""
    import powerbalance as pb
    from powerbalance.diagnostics import DivergingEstimateWarning
    from powerbalance.examples import circuit

    reg = pb.PBEP(circuit.power_balance, filter=10.0)
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=circuit.X_STAR)

    def run(T):
        est = pb.GDEstimator(G=circuit.G, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3),
                             theta0=[0.5, 0.5])
        # compiled: the wrong-T run blows up at t ~ 2-3 s, where LSODA grinds for ~90 s before it gives up
        return pb.simulate(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=[0, 0], t_final=3.0,
                           sources=[15.0], engine="fast", stall=None)

    with pytest.warns(DivergingEstimateWarning, match=r"diverged.*P-monotone \(A4\).*check_monotone"):
        bad = run([[1, 0, 0], [0, 0, -1]])
    assert bad.settings["regression_misfit"] > 1e3 and abs(bad.theta_hat[-1, 1]) > 1e5
    with warnings.catch_warnings():
        warnings.simplefilter("error", DivergingEstimateWarning)
        good = run([[1, 0, 0], [0, 0, 1]])
    assert "regression_misfit" not in good.settings


def test_run_warnings_name_the_users_line(stalled_gd):
    """A stall found in ``circuit.simulate`` (example -> simulate -> check) is reported at the caller's line, not
    inside the package (``powerbalance._stack.user_stacklevel``)."""
    _, caught = stalled_gd
    stall = [w for w in caught if issubclass(w.category, StalledEstimatorWarning)]
    assert stall and all(w.filename == __file__ for w in stall), [w.filename for w in stall]


def test_user_stacklevel_counts_the_package_frames():
    from powerbalance import _stack

    assert _stack.user_stacklevel() == 1       # called from here: this frame is already outside the package
