"""Open-loop identification experiments: OpenLoop inputs and the multisine (issue 9, item 6)."""

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

import powerbalance as pb
from powerbalance.control import AbstractInput
from powerbalance.inputs import Multisine

# First-order lag x' = -a x + b u, theta = (a, b). Power balance with S = x^2 / 2:
# dS/dt = -a x^2 + b u x, so s = (u x) b, d = (x^2) a and G = col(G_s, G_d) = (b, a).
A, B = 2.0, 3.0
THETA = np.array([A, B])
G_TRUE = np.array([B, A])

LAG = pb.Plant(lambda x, th: np.array([-th[0] * x[0]]), lambda x, th: np.array([[th[1]]]), n=1, m=1, q=2)
BALANCE = pb.PowerBalance(q=2, n=1, n_p=1, phi_s=lambda x, u, y: np.array([u[0] * x[0]]),
                          G_s=lambda th: np.array([th[1]]), b_S=lambda x: 0.5 * x[0] ** 2,
                          phi_d=lambda x: np.array([x[0] ** 2]), G_d=lambda th: np.array([th[0]]))


def run(inp, t_final=5.0, x0=0.5, n_points=201, gamma=20.0, **kw):
    est = pb.GradientEstimator(gamma=gamma, theta0=np.zeros(2))
    return pb.simulate(LAG, pb.PBEP(BALANCE, 10.0), est, inp, theta=THETA, x0=[x0], t_final=t_final,
                       n_points=n_points, stall=None, **kw)


def lag_reference(u_of_t, t, x0):
    sol = solve_ivp(lambda tt, x: -A * x + B * u_of_t(tt), (0.0, t[-1]), [x0], t_eval=t, rtol=1e-11, atol=1e-13,
                    method="LSODA")
    return sol.y[0]


# --------------------------------------------------------------------------- the interface


def test_openloop_and_controller_share_the_abstract_input():
    ctrl = pb.CertaintyEquivalentController(lambda x, th, t: np.zeros(1), m=1)
    ol = pb.OpenLoop(np.sin)
    assert isinstance(ctrl, AbstractInput) and isinstance(ol, AbstractInput)
    assert ol.m == 1 and ol.x_star(0.3) is None
    np.testing.assert_array_equal(ol(0.4, np.ones(1), np.arange(3.0)), [np.sin(0.4)])   # state, estimate ignored
    np.testing.assert_array_equal(ol.parameters([1.0, 2.0]), [1.0, 2.0])
    with pytest.raises(TypeError, match="controller: expected a CertaintyEquivalentController or an OpenLoop"):
        run(lambda t: 0.0)


# --------------------------------------------------------------------------- OpenLoop drives a known plant


def test_callable_input_matches_analytic_lag_response():
    w, x0 = 3.0, 0.5
    res = run(pb.OpenLoop(lambda t: np.sin(w * t)), x0=x0)
    t = res.t
    c = B / (A ** 2 + w ** 2)
    x_exact = c * (A * np.sin(w * t) - w * np.cos(w * t)) + (x0 + c * w) * np.exp(-A * t)
    assert res.success
    np.testing.assert_allclose(res.x[:, 0], x_exact, atol=1e-7)
    np.testing.assert_allclose(res.u[:, 0], np.sin(w * t), atol=1e-14)
    assert res.x_star is None                                   # an experiment has no set point
    np.testing.assert_array_equal(res.theta_used, res.theta_hat)
    assert res.settings["input"].startswith("OpenLoop(")
    assert np.any(res.theta_hat[-1] != 0.0)                     # the estimator ran
    res.to_pandas()


def test_table_input_is_linearly_interpolated_and_matches_solve_ivp():
    ts = np.linspace(0.0, 5.0, 26)
    us = np.sin(1.3 * ts) + 0.3 * (ts > 2.0)
    res = run(pb.OpenLoop((ts, us)), x0=0.0, max_step=0.05)
    ref = lag_reference(lambda tt: np.interp(tt, ts, us), res.t, 0.0)
    np.testing.assert_allclose(res.u[:, 0], np.interp(res.t, ts, us), atol=1e-12)
    np.testing.assert_allclose(res.x[:, 0], ref, atol=1e-7)


def test_dataframe_and_series_inputs():
    ts = np.linspace(0.0, 5.0, 51)
    us = np.cos(2.0 * ts)
    df = pd.DataFrame({"u1": us}, index=pd.Index(ts, name="t"))
    ol = pb.OpenLoop(df)
    assert ol.m == 1 and ol.t_range == (0.0, 5.0)
    res = run(ol, x0=0.2, max_step=0.05)
    ref = lag_reference(lambda tt: np.interp(tt, ts, us), res.t, 0.2)
    np.testing.assert_allclose(res.x[:, 0], ref, atol=1e-7)
    # a Series, and a timedelta index in seconds, give the same input
    ser = pd.Series(us, index=pd.to_timedelta(ts, unit="s"))
    np.testing.assert_allclose(pb.OpenLoop(ser).sample(res.t), ol.sample(res.t), atol=1e-12)
    # two columns: two controls
    two = pb.OpenLoop(pd.DataFrame({"u1": us, "u2": -us}, index=ts))
    assert two.m == 2
    np.testing.assert_allclose(two.sample([0.05, 1.0]), np.c_[np.interp([0.05, 1.0], ts, us),
                                                              -np.interp([0.05, 1.0], ts, us)])


def test_multisine_experiment_identifies_the_lag():
    ms = pb.multisine(20.0, band=(0.05, 2.0), amplitude=1.0, n_freq=10, offset=0.5)
    res = run(ms, t_final=20.0, gamma=50.0, x0=0.0)
    np.testing.assert_allclose(res.theta_hat[-1], G_TRUE, atol=5e-3)       # online estimate during the experiment
    np.testing.assert_allclose(res.u, ms.sample(res.t), atol=1e-12)
    assert res.settings["input"].startswith("multisine(")


# --------------------------------------------------------------------------- the multisine


def _period_samples(ms, N=4096):
    t = np.arange(N) * ms.period / N
    return t, ms.sample(t)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_multisine_spectrum_only_at_grid_lines_in_band(m):
    T, band = 10.0, (0.3, 4.0)
    ms = pb.multisine(T, band=band, amplitude=1.5, n_freq=10, m=m, offset=0.25)
    t, U = _period_samples(ms)
    assert U.shape == (t.size, m)
    harm = np.atleast_2d(ms.harmonics)
    freqs = np.atleast_2d(ms.frequencies)
    np.testing.assert_allclose(freqs, harm / T)
    assert np.all((freqs >= band[0]) & (freqs <= band[1]))
    assert len(np.unique(harm)) == harm.size                   # interleaved: no line shared by two channels
    for j in range(m):
        X = np.fft.rfft(U[:, j]) / t.size
        assert X[0].real == pytest.approx(0.25, abs=1e-12)      # offset
        lines = np.zeros(X.size, bool)
        lines[harm[j]] = True
        on = np.abs(X[lines])
        np.testing.assert_allclose(on, ms.line_amplitude[j] / 2, rtol=1e-10)   # flat amplitude spectrum
        off = np.abs(X[~lines])[1:]
        assert off.max() < 1e-12 * on.max()
    if m > 1:                                                   # channels uncorrelated over a period
        C = np.corrcoef(U.T)
        np.testing.assert_allclose(C - np.diag(np.diag(C)), 0.0, atol=1e-12)


@pytest.mark.parametrize("crest", ["schroeder", "random"])
def test_multisine_peak_equals_amplitude(crest):
    ms = pb.multisine(8.0, band=(0.2, 3.0), amplitude=0.7, n_freq=12, offset=-1.0, crest=crest, seed=5)
    t = np.linspace(0.0, ms.period, 200_001)
    d = np.abs(ms.sample(t)[:, 0] + 1.0)
    assert d.max() <= 0.7 * (1 + 1e-9)
    i = int(np.argmax(d))
    r = minimize_scalar(lambda s: -abs(ms.signal(s)[0] + 1.0), bounds=(t[max(i - 1, 0)], t[min(i + 1, t.size - 1)]),
                        method="bounded", options=dict(xatol=1e-13))
    assert -r.fun == pytest.approx(0.7, rel=1e-8)


@pytest.mark.parametrize("K", [10, 20, 50])
def test_schroeder_crest_factor_below_two(K):
    ms = pb.multisine(50.0, band=(0.02, 2.0), amplitude=1.0, n_freq=K)
    t, U = _period_samples(ms, N=8192)
    crest = np.abs(U).max() / np.sqrt(np.mean(U ** 2))
    assert crest < 2.0
    assert ms.crest_factor[0] == pytest.approx(1.0 / np.sqrt(np.mean(U ** 2)), rel=1e-9)
    random = pb.multisine(50.0, band=(0.02, 2.0), amplitude=1.0, n_freq=K, crest="random", seed=1)
    assert random.crest_factor[0] > ms.crest_factor[0]         # Schroeder phases beat these random ones


def test_multisine_seed_reproducible_and_default_grid():
    t = np.linspace(0.0, 10.0, 501)
    a = pb.multisine(10.0, band=(0.1, 3.0), amplitude=1.0, crest="random", seed=7, m=2)
    b = pb.multisine(10.0, band=(0.1, 3.0), amplitude=1.0, crest="random", seed=7, m=2)
    c = pb.multisine(10.0, band=(0.1, 3.0), amplitude=1.0, crest="random", seed=8, m=2)
    np.testing.assert_array_equal(a.sample(t), b.sample(t))
    assert not np.allclose(a.sample(t), c.sample(t))
    assert isinstance(a, Multisine) and isinstance(a, pb.OpenLoop)
    assert a.frequencies.shape == (2, 15)                      # all 30 lines 0.1, 0.2, ..., 3.0 Hz, dealt in turn
    np.testing.assert_allclose(np.sort(a.frequencies.ravel()), np.arange(1, 31) / 10.0)
    one = pb.multisine(10.0, band=(0.1, 3.0), amplitude=1.0)
    assert one.frequencies.shape == (30,)
    np.testing.assert_allclose(one.phases, -np.pi * np.arange(1, 31) * np.arange(30) / 30)   # Schroeder
    np.testing.assert_allclose(one.signal(1.23), one.sample([1.23])[0])            # scalar and vector agree
    np.testing.assert_allclose(one(1.23, None, None), one.sample([1.23])[0])


# --------------------------------------------------------------------------- bad input

T5 = np.linspace(0.0, 5.0, 6)

BAD = [
    ("non-increasing stamps", lambda: pb.OpenLoop(([0.0, 1.0, 1.0, 2.0], [0.0, 1.0, 2.0, 3.0])),
     r"t_samples: expected strictly increasing time stamps, got t_samples\[2\] = 1.0 <= t_samples\[1\] = 1.0"),
    ("decreasing stamps", lambda: pb.OpenLoop(([0.0, 2.0, 1.0], [0.0, 1.0, 2.0])), r"t_samples: expected strictly"),
    ("NaN stamp", lambda: pb.OpenLoop(([0.0, np.nan, 2.0], [0.0, 1.0, 2.0])), r"t_samples: expected finite"),
    ("NaN sample", lambda: pb.OpenLoop((T5, [0, 1, np.nan, 3, 4, 5])),
     r"u_samples: expected finite values, got nan at row 2 \(t = 2.0\)"),
    ("one stamp", lambda: pb.OpenLoop(([0.0], [1.0])), r"t_samples: expected a vector of at least 2"),
    ("rows != stamps", lambda: pb.OpenLoop((T5, np.zeros(5))),
     r"u_samples: expected shape \(6,\) or \(6, m\).*got shape \(5,\)"),
    ("wrong m, table", lambda: pb.OpenLoop((T5, np.zeros((6, 2))), m=1),
     r"u_samples: expected shape \(6,\) or \(6, 1\).*m = 1.*got shape \(6, 2\)"),
    ("wrong m, vector table", lambda: pb.OpenLoop((T5, np.zeros(6)), m=2), r"u_samples: expected shape \(6, 2\)"),
    ("wrong m, callable", lambda: pb.OpenLoop(lambda t: np.zeros(2), m=1), r"u: expected it to return shape \(1,\)"),
    ("callable NaN", lambda: pb.OpenLoop(lambda t: np.nan), r"u: expected finite values"),
    ("callable raises", lambda: pb.OpenLoop(lambda t: 1 / 0), r"u: calling it at t = 0 raised ZeroDivisionError"),
    ("m not positive", lambda: pb.OpenLoop(np.sin, m=0), r"m: expected a positive integer"),
    ("DataFrame NaN", lambda: pb.OpenLoop(pd.DataFrame({"u": [0.0, np.nan, 1.0]}, index=[0.0, 1.0, 2.0])),
     r"u \(values\): expected finite values"),
    ("DataFrame stamps", lambda: pb.OpenLoop(pd.Series([0.0, 1.0, 1.0], index=[0.0, 2.0, 1.0])),
     r"u.index: expected strictly increasing"),
    ("band reversed", lambda: pb.multisine(10.0, band=(2.0, 1.0), amplitude=1.0),
     r"band: expected \(f_lo, f_hi\) in Hz with 0 < f_lo < f_hi, got \(2.0, 1.0\)"),
    ("band f_lo = 0", lambda: pb.multisine(10.0, band=(0.0, 1.0), amplitude=1.0), r"band: expected .*0 < f_lo"),
    ("band f_lo < 0", lambda: pb.multisine(10.0, band=(-1.0, 1.0), amplitude=1.0), r"band: expected .*0 < f_lo"),
    ("band equal", lambda: pb.multisine(10.0, band=(1.0, 1.0), amplitude=1.0), r"band: expected .*f_lo < f_hi"),
    ("band not a pair", lambda: pb.multisine(10.0, band=(1.0, 2.0, 3.0), amplitude=1.0), r"band: expected"),
    ("band without lines", lambda: pb.multisine(10.0, band=(0.01, 0.05), amplitude=1.0),
     r"band: \(0.01, 0.05\) Hz holds 0 multiple\(s\) of 1/t_final = 0.1 Hz"),
    ("too few lines", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=1.0, n_freq=6, m=2),
     r"expected at least n_freq \* m = 12"),
    ("amplitude zero", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=0.0), r"amplitude: expected a positive"),
    ("amplitude negative", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=[1.0, -1.0], m=2),
     r"amplitude: expected a positive"),
    ("amplitude shape", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=[1.0, 1.0]),
     r"amplitude: expected a positive scalar or shape \(1,\)"),
    ("t_final", lambda: pb.multisine(0.0, band=(0.1, 1.0), amplitude=1.0), r"t_final: expected a positive"),
    ("n_freq", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=1.0, n_freq=0), r"n_freq: expected a positive"),
    ("crest", lambda: pb.multisine(10.0, band=(0.1, 1.0), amplitude=1.0, crest="flat"),
     r"crest: expected 'schroeder' or 'random', got 'flat'"),
    ("horizon beyond table", lambda: run(pb.OpenLoop((T5, np.ones(6))), t_final=6.0),
     r"t_final: expected at most 5.0 \(the last time stamp of the OpenLoop table.*got 6.0"),
    ("table starts late", lambda: run(pb.OpenLoop((T5 + 1.0, np.ones(6))), t_final=5.0),
     r"u: expected the OpenLoop table to start at t <= 0"),
    ("plant has another m", lambda: run(pb.OpenLoop(lambda t: np.zeros(2))),
     r"controller: expected m = 1 controls, got m = 2"),
    ("evaluated off the table", lambda: pb.OpenLoop((T5, np.ones(6))).sample([1.0, 7.0]),
     r"t: expected times within the OpenLoop table's range \[0, 5\].*got t = 7.0"),
]


@pytest.mark.parametrize("case, make, match", BAD, ids=[c[0] for c in BAD])
def test_bad_input_is_rejected(case, make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize("u, match", [
    (np.zeros(5), r"u: expected a callable u\(t\) -> \(m,\), a pair \(t_samples, u_samples\) or a pandas"),
    (pd.Series([0.0, 1.0], index=pd.to_datetime(["2024-01-01", "2024-01-02"])), r"u.index: expected time in seconds"),
    (pd.DataFrame({"u": ["a", "b"]}, index=[0.0, 1.0]), r"u: expected numeric values"),
])
def test_bad_input_kind_is_a_type_error(u, match):
    with pytest.raises(TypeError, match=match):
        pb.OpenLoop(u)
