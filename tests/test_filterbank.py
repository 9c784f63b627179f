"""Compiled filter bank (exact FOH filtering of logs, remark P6/P8) and the vectorised from_data (Proposition 1)."""

import zlib

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import powerbalance as pb
from powerbalance import filterbank
from powerbalance.examples import circuit, ph_lti
from powerbalance.filterbank import filter_bank, foh_matrices, step_matrices
from powerbalance.filters import LTIFilter, first_order
from powerbalance.regression import FilteredRegression, SampledRegression

FILTERS = {
    "first order lam=10": first_order(10.0),
    "double pole 100/(p+10)^2": LTIFilter([100.0], [1.0, 20.0, 100.0]),
    "second order with zero": LTIFilter([30.0, 300.0], [1.0, 13.0, 300.0]),
    "third order": LTIFilter([2.0, 30.0], [1.0, 7.0, 30.0, 24.0]),
    "triple pole (p+100)^3": LTIFilter([1e6], [1.0, 300.0, 3e4, 1e6]),
}


def stamps(kind, N, rng, h=0.01):
    if kind == "uniform":
        return np.linspace(0.0, (N - 1) * h, N)
    if kind == "jittered":
        return np.concatenate([[0.0], np.cumsum(h * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, N - 1)))])
    # irregular: jitter, a long gap (a pause in the log) and a burst of tiny steps
    dt = h * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, N - 1))
    dt[N // 3] = 50.0 * h
    dt[N // 2: N // 2 + 10] = 1e-7
    return np.concatenate([[0.0], np.cumsum(dt)])


class _Channels(FilteredRegression):
    """A regression whose inputs are the state itself, to run SampledRegression on arbitrary channels."""

    def __init__(self, filt, n_low, n_high):
        self.filter, self.n_low, self.n_high = filt, n_low, n_high
        self.n, self.n_p, self.p, self.m = n_low + n_high, 1, 1, 1

    def inputs(self, x, u_p, y_p):
        return x[: self.n_low], x[self.n_low:]

    def assemble(self, F_low, pF_high):
        return np.concatenate([F_low, pF_high]), None


def sampled_loop(filt, t, v, highpass):
    """Reference: the online recursion of SampledRegression, one sample at a time."""
    order = np.concatenate([np.flatnonzero(~highpass), np.flatnonzero(highpass)])
    reg = _Channels(filt, int((~highpass).sum()), int(highpass.sum()))
    online = SampledRegression(reg)
    w = v[:, order]
    out = np.empty_like(v)
    out[0, order] = online.start(w[0], [0.0], [0.0])[0]
    for k in range(1, t.size):
        out[k, order] = online.step(t[k] - t[k - 1], w[k], [0.0], [0.0])[0]
    return out


# --------------------------------------------------------------------------------------------- (a)


@pytest.mark.parametrize("kind", ["uniform", "jittered", "irregular"])
@pytest.mark.parametrize("name", list(FILTERS))
def test_filter_bank_equals_sampled_regression_loop(name, kind):
    filt = FILTERS[name]
    rng = np.random.default_rng(zlib.crc32(f"{name}|{kind}".encode()))
    N, c = 300, 5
    t = stamps(kind, N, rng)
    v = np.cumsum(rng.standard_normal((N, c)), axis=0) + 3.0 * rng.standard_normal(c)  # random walks, offsets
    highpass = np.array([False, True, True, False, True])
    assert filterbank.is_uniform(t) == (kind == "uniform")
    out = filter_bank(filt, t, v, highpass)
    ref = sampled_loop(filt, t, v, highpass)
    scale = np.abs(ref).max(axis=0)
    assert np.all(scale > 0.1)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * scale.max())
    assert np.abs(out - ref).max(axis=0) / scale == pytest.approx(np.zeros(c), abs=1e-12)


@pytest.mark.parametrize("name", list(FILTERS))
def test_batched_step_matrices_equal_scipy_expm(name):
    """The compiled Pade(13) batch equals scipy.linalg.expm per step, from 1e-9 to 1e3 (a gap in a log)."""
    filt = FILTERS[name]
    h = np.concatenate([np.geomspace(1e-9, 1e3, 25), 0.01 * (1.0 + 0.2 * np.linspace(-1.0, 1.0, 7))])
    Ad, B0, B1 = step_matrices(filt, h)
    for k, hk in enumerate(h):
        a, b0, b1 = foh_matrices(filt.A, filt.B, hk)
        # Ad decays like e^{A h} (1e-41 and below for the long steps, where both are only relatively
        # accurate to ~1e-6): compare it against max(|Ad|, 1e-6); the input gains relative to themselves
        np.testing.assert_allclose(Ad[k], a, rtol=0, atol=1e-12 * max(np.abs(a).max(), 1e-6))
        for mine, ref in ((B0[k], b0), (B1[k], b1)):
            np.testing.assert_allclose(mine, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_chunked_recursion_equals_one_chunk(monkeypatch):
    rng = np.random.default_rng(3)
    t = stamps("jittered", 200, rng)
    v = rng.standard_normal((200, 3))
    hp = np.array([True, False, True])
    whole = filter_bank(FILTERS["double pole 100/(p+10)^2"], t, v, hp)
    monkeypatch.setattr(filterbank, "_CHUNK", 7)
    np.testing.assert_array_equal(filter_bank(FILTERS["double pole 100/(p+10)^2"], t, v, hp), whole)


def test_one_dimensional_v_and_scalar_highpass():
    t = np.linspace(0.0, 1.0, 50)
    v = np.sin(3 * t)
    out = filter_bank(10.0, t, v, True)
    assert out.shape == (50,)
    np.testing.assert_array_equal(out, filter_bank(first_order(10.0), t, v[:, None], [True])[:, 0])


def test_rounded_stamps_count_as_uniform():
    assert filterbank.is_uniform(np.linspace(0.0, 400.0, 40001))       # step jitter ~5e-12 from rounding
    assert filterbank.is_uniform(1.7e9 + 0.01 * np.arange(1000))        # Unix time: step jitter ~2e-5
    t = np.linspace(0.0, 1.0, 101)
    t[50] += 1e-9
    assert not filterbank.is_uniform(t)


# --------------------------------------------------------------------------------------------- (b)


@pytest.mark.parametrize("kind", ["uniform", "irregular"])
def test_ramp_through_first_and_double_pole_filters_is_exact(kind):
    """v = t (and 2 + t) is linear, so FOH is exact: closed forms to rounding, also across gaps."""
    lam = 10.0
    t = stamps(kind, 400, np.random.default_rng(5))
    v = np.column_stack([t, 2.0 + t])
    hp = np.array([False, True])
    e = np.exp(-lam * t)
    out = filter_bank(first_order(lam), t, v, hp)
    np.testing.assert_allclose(out[:, 0], t - (1.0 - e) / lam, rtol=0, atol=1e-13 * t.max())
    np.testing.assert_allclose(out[:, 1], 1.0 - e, rtol=0, atol=1e-13)       # pF[2 + t] = F[1]: DC start
    out = filter_bank(LTIFilter([lam ** 2], [1.0, 2 * lam, lam ** 2]), t, v, hp)
    np.testing.assert_allclose(out[:, 0], t - 2.0 / lam + (t + 2.0 / lam) * e, rtol=0, atol=1e-13 * t.max())
    np.testing.assert_allclose(out[:, 1], 1.0 - (1.0 + lam * t) * e, rtol=0, atol=1e-13)


def test_highpass_of_sine_approaches_continuous_response_at_second_order():
    lam, w, T = 10.0, 3.0, 4.0
    exact = lambda t: lam * w * (lam * np.cos(w * t) + w * np.sin(w * t) - lam * np.exp(-lam * t)) / (lam ** 2 + w ** 2)
    errs = []
    for N in (401, 801, 1601):
        t = np.linspace(0.0, T, N)
        errs.append(np.abs(filter_bank(first_order(lam), t, np.sin(w * t), True) - exact(t)).max())
    assert errs[-1] < 3e-5 * np.abs(exact(np.linspace(0, T, 1001))).max()   # h = 2.5e-3: ~ lam w^2 h^2 / 8
    assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5   # O(h^2): the first-order hold


# --------------------------------------------------------------------------------------------- (c)


def _control(t):
    return 1.0 + 0.5 * np.sin(2.0 * t)


@pytest.fixture(scope="module")
def circuit_traj():
    """A noise-free open-loop trajectory of the circuit (eq. (circuit)), dense, so any stamps can be sampled."""
    rhs = lambda t, x: circuit.plant.dynamics(t, x, np.array([_control(t), circuit.E_SOURCE]), circuit.THETA)
    sol = solve_ivp(rhs, (0.0, 10.0), [0.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    assert sol.success

    def sample(t):
        x = sol.sol(t).T
        u_p = np.column_stack([_control(t), np.full(t.size, circuit.E_SOURCE)])
        y_p = np.column_stack([np.zeros(t.size), x[:, 0]])   # y_p = h(x) = (0, x1)
        return t, x, u_p, y_p

    return sample


def _regression_residual(Y, Om, G):
    return np.abs(Y[:, 0] - np.einsum("kp,p->k", Om[:, :, 0], G)).max() / np.abs(Y).max()


def test_from_data_pbep_satisfies_the_regression_to_second_order(circuit_traj):
    """Proposition 1: Y = Omega^T G(theta) along a noise-free trajectory: exact at t0, then the O(h^2) of the FOH."""
    reg = circuit.pbep(10.0)
    G = circuit.G(circuit.THETA)
    errs = []
    for N in (501, 1001, 2001):                      # h = 0.02, 0.01, 0.005
        Y, Om = reg.from_data(*circuit_traj(np.linspace(0.0, 10.0, N)))
        assert Y.shape == (N, 1) and Om.shape == (N, 3, 1)
        assert np.abs(Y).max() > 100.0
        assert Y[0, 0] - Om[0, :, 0] @ G == 0.0
        errs.append(_regression_residual(Y, Om, G))
    assert errs[0] < 1e-3 and errs[-1] < 6e-5       # measured 6.0e-4, 1.5e-4, 3.7e-5
    assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5
    # irregular stamps, dt = 5e-3 (1 + 0.2 U(-1, 1)): as accurate as the uniform record with the same mean step
    dt = 5e-3 * (1.0 + 0.2 * np.random.default_rng(7).uniform(-1.0, 1.0, 1999))
    Y, Om = reg.from_data(*circuit_traj(np.concatenate([[0.0], np.cumsum(dt)])))
    assert _regression_residual(Y, Om, G) < 1.5 * errs[-1]


@pytest.mark.parametrize("which", ["pbep", "standard_lre", "pbep_double_pole"])
def test_from_data_equals_sampled_loop_on_irregular_rows(circuit_traj, which):
    reg = {"pbep": circuit.pbep(10.0), "standard_lre": circuit.standard_lre(10.0),
           "pbep_double_pole": pb.PBEP(circuit.power_balance, ([100.0], [1.0, 20.0, 100.0]))}[which]
    dt = 0.03 * (1.0 + 0.2 * np.random.default_rng(11).uniform(-1.0, 1.0, 299))
    t, x, up, yp = circuit_traj(np.concatenate([[0.0], np.cumsum(dt)]))
    Y, Om = reg.from_data(t, x, up, yp)
    online = reg.sampled()
    Yr, Omr = np.empty_like(Y), np.empty_like(Om)
    Yr[0], Omr[0] = online.start(x[0], up[0], yp[0])
    for k in range(1, t.size):
        Yr[k], Omr[k] = online.step(t[k] - t[k - 1], x[k], up[k], yp[k])
    np.testing.assert_allclose(Y, Yr, rtol=0, atol=1e-12 * np.abs(Yr).max())
    np.testing.assert_allclose(Om, Omr, rtol=0, atol=1e-12 * np.abs(Omr).max())
    # the vectorised assembly equals the per-instant one
    Fl = np.random.default_rng(0).standard_normal((20, reg.n_low))
    Fh = np.random.default_rng(1).standard_normal((20, reg.n_high))
    for got, want in zip(reg.assemble_many(Fl, Fh), FilteredRegression.assemble_many(reg, Fl, Fh)):
        np.testing.assert_array_equal(got, want)


def test_from_data_accepts_one_dimensional_columns_when_the_count_is_one():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.005, 0.015, 200))
    x, u, y = rng.standard_normal((200, 2)), rng.standard_normal((200, 1)), rng.standard_normal((200, 1))
    for reg in (ph_lti.pbep(10.0), ph_lti.standard_lre(10.0)):
        assert (reg.n, reg.n_p) == (2, 1)
        for got, want in zip(reg.from_data(t, x, u[:, 0], y[:, 0]), reg.from_data(t, x, u, y)):
            np.testing.assert_array_equal(got, want)
    bal = pb.PowerBalance(q=1, n=1, n_p=1, phi_S=lambda x: np.array([0.5 * x[0] ** 2]), G_S=lambda th: th,
                          b_s=lambda x, u, y: u[0] * y[0])
    reg = pb.PBEP(bal, 10.0)
    assert (reg.n, reg.n_p) == (1, 1)
    with pytest.raises(ValueError, match=r"y_p: the regression's maps read the port outputs"):
        reg.from_data(t, x[:, 0], u[:, 0])          # the supply reads y_p: no silent zeros
    Y1, O1 = reg.from_data(t, x[:, 0], u[:, 0], np.zeros(200))
    Y2, O2 = reg.from_data(t, x[:, :1], u, np.zeros((200, 1)))
    assert Y1.shape == (200, 1) and O1.shape == (200, 1, 1)
    np.testing.assert_array_equal(Y1, Y2)
    np.testing.assert_array_equal(O1, O2)


# --------------------------------------------------------------------------------------------- (d)

N_BAD = 20
_t = np.linspace(0.0, 0.19, N_BAD)
_x = np.ones((N_BAD, 2))
_u = np.column_stack([np.ones(N_BAD), np.full(N_BAD, 15.0)])
_y = np.zeros((N_BAD, 2))


def _with(arr, row, col, value):
    arr = np.array(arr, dtype=float)
    arr[row, col] = value
    return arr


def _t_with(row, value):
    t = _t.copy()
    t[row] = value
    return t


def _step_after_start(dt=0.01, x=_x[0], u=_u[0], y=_y[0]):
    online = circuit.pbep(10.0).sampled()
    online.start(_x[0], _u[0], _y[0])
    return online.step(dt, x, u, y)


BAD = [
    ("extra x column", lambda: circuit.pbep(10.0).from_data(_t, np.ones((N_BAD, 3)), _u, _y),
     r"x: expected 2 columns \(n = 2 states\), got 3"),
    ("too few u_p columns", lambda: circuit.pbep(10.0).from_data(_t, _x, _u[:, :1], _y),
     r"u_p: expected 2 columns \(n_p = 2 ports\), got 1"),
    ("extra u_p column", lambda: circuit.pbep(10.0).from_data(_t, _x, np.ones((N_BAD, 3)), _y),
     r"u_p: expected 2 columns \(n_p = 2 ports\), got 3"),
    ("y_p wrong columns", lambda: circuit.pbep(10.0).from_data(_t, _x, _u, np.zeros((N_BAD, 1))),
     r"y_p: expected 2 columns \(n_p = 2 ports\), got 1"),
    ("y_p wrong rows", lambda: circuit.pbep(10.0).from_data(_t, _x, _u, np.zeros((N_BAD - 1, 2))),
     rf"y_p: expected {N_BAD} rows"),
    ("1-D x with n = 2", lambda: circuit.pbep(10.0).from_data(_t, np.ones(N_BAD), _u, _y),
     r"x: expected 2 columns .*1-D"),
    ("LRE extra u_p column", lambda: circuit.standard_lre(10.0).from_data(_t, _x, np.ones((N_BAD, 3)), _y),
     r"u_p: expected 2 columns \(n_p = 2 ports\), got 3"),
    ("NaN row in x", lambda: circuit.pbep(10.0).from_data(_t, _with(_x, 7, 1, np.nan), _u, _y),
     r"x: expected finite values, got nan at row 7, column 1"),
    ("inf in u_p", lambda: circuit.pbep(10.0).from_data(_t, _x, _with(_u, 3, 0, np.inf), _y),
     r"u_p: expected finite values, got inf at row 3"),
    ("NaN stamp", lambda: circuit.pbep(10.0).from_data(_t_with(4, np.nan), _x, _u, _y),
     r"t: expected finite sample times, got t\[4\] = nan \(first offending row 4\)"),
    ("decreasing stamp", lambda: circuit.pbep(10.0).from_data(_t_with(5, 0.0), _x, _u, _y),
     r"t: expected strictly increasing .*decreasing stamp, first offending row 5"),
    ("duplicated stamp", lambda: circuit.pbep(10.0).from_data(_t_with(6, _t[5]), _x, _u, _y),
     r"t: expected strictly increasing .*duplicated stamp, first offending row 6"),
    ("N = 1", lambda: circuit.pbep(10.0).from_data(_t[:1], _x[:1], _u[:1], _y[:1]),
     r"t: expected at least 2 samples \(N >= 2\), got N = 1"),
    ("t 2-D", lambda: circuit.pbep(10.0).from_data(_t[:, None], _x, _u, _y), r"t: expected a 1-D vector"),
    ("filter_bank v wrong rows", lambda: filter_bank(10.0, _t, np.ones((N_BAD + 1, 2)), [False, True]),
     rf"v: expected {N_BAD} rows"),
    ("filter_bank NaN in v", lambda: filter_bank(10.0, _t, _with(_x, 9, 0, np.nan), [False, True]),
     r"v: expected finite values, got nan at row 9, column 0"),
    ("filter_bank highpass wrong shape", lambda: filter_bank(10.0, _t, _x, [False, True, True]),
     r"highpass: expected shape \(2,\)"),
    ("filter_bank duplicated stamp", lambda: filter_bank(10.0, _t_with(1, 0.0), _x, [False, True]),
     r"t: .*duplicated stamp, first offending row 1"),
    ("dt = inf in step", lambda: _step_after_start(dt=np.inf), r"dt: expected a finite step length > 0, got inf"),
    ("dt = NaN in step", lambda: _step_after_start(dt=np.nan), r"dt: expected a finite step length > 0, got nan"),
    ("dt = 0 in step", lambda: _step_after_start(dt=0.0), r"dt: expected a finite step length > 0"),
    ("NaN x in step", lambda: _step_after_start(x=[np.nan, 1.0]), r"x: expected finite values"),
    ("short u_p in step", lambda: _step_after_start(u=[1.0]), r"u_p: expected 2 values \(n_p = 2 ports\), got 1"),
    ("NaN in start", lambda: circuit.pbep(10.0).sampled().start(_x[0], [1.0, np.nan], _y[0]),
     r"u_p0: expected finite values"),
    ("inf x0 in start", lambda: circuit.pbep(10.0).sampled().start([np.inf, 0.0], _u[0], _y[0]),
     r"x0: expected finite values"),
    ("extra x0 entry in start", lambda: circuit.pbep(10.0).sampled().start(np.ones(3), _u[0], _y[0]),
     r"x0: expected 2 values \(n = 2 states\), got 3"),
]


@pytest.mark.parametrize("case, call, match", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_rejected_naming_the_argument(case, call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_rejected_step_leaves_the_online_state_unchanged():
    online = circuit.pbep(10.0).sampled()
    online.start(_x[0], _u[0], _y[0])
    online.step(0.01, _x[1], _u[1], _y[1])
    z = online._z.copy()
    for dt in (np.inf, np.nan, -1.0):
        with pytest.raises(ValueError, match="dt:"):
            online.step(dt, _x[2], _u[2], _y[2])
    np.testing.assert_array_equal(online._z, z)
    Y, Om = online.step(0.01, _x[2], _u[2], _y[2])
    assert np.all(np.isfinite(Y)) and np.all(np.isfinite(Om))
    with pytest.raises(TypeError, match="dt: expected a positive float, got str"):
        online.step("0.01", _x[2], _u[2], _y[2])


def test_non_finite_filter_inputs_from_finite_data_are_reported():
    bal = pb.PowerBalance(q=1, n=1, n_p=1, phi_S=lambda x: np.array([0.5 * x[0] ** 2]), G_S=lambda th: th,
                          b_s=lambda x, u, y: float(np.log(x[0] + 1.0)))
    reg = pb.PBEP(bal, 10.0)
    x = np.linspace(0.0, -2.0, 10)                  # log(x + 1) = -inf at x = -1, nan after
    with pytest.raises(ValueError, match=r"filter inputs evaluated at row \d+ are not finite"), \
            np.errstate(divide="ignore", invalid="ignore"):
        reg.from_data(np.arange(10.0), x, np.zeros(10))


def test_sampled_regression_memo_stays_bounded_under_jitter():
    """Jittered stamps give every step its own dt: the memo of hold matrices keeps the latest ones only (it grew
    by one entry a step, ~0.7 kB, without bound), and the output is still the exact recursion's."""
    from powerbalance import regression

    filt = FILTERS[next(iter(FILTERS))]
    rng = np.random.default_rng(7)
    t = stamps("jittered", 2000, rng)
    v = np.cumsum(rng.standard_normal((t.size, 2)), axis=0)
    highpass = np.array([False, True])
    reg = _Channels(filt, 1, 1)
    online = SampledRegression(reg)
    online.start(v[0], [0.0], [0.0])
    for k in range(1, t.size):
        online.step(t[k] - t[k - 1], v[k], [0.0], [0.0])
    assert len(online._cache) <= regression._STEP_CACHE
    np.testing.assert_allclose(sampled_loop(filt, t, v, highpass), filter_bank(filt, t, v, highpass=highpass),
                               rtol=1e-9, atol=1e-12)
