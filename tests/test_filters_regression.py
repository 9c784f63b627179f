"""Filters (eq. (f), remark P8), exact start-up, PBEP and standard LRE identities."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import powerbalance as pb
from powerbalance.examples import circuit, ph_lti
from powerbalance.filters import as_filter


def test_first_order_realisation():
    F = pb.first_order(10.0)
    assert F.order == 1 and F.dc_gain == pytest.approx(1.0)
    assert F.A.tolist() == [[-10.0]] and F.C.tolist() == [10.0]


def test_filter_transfer_function_matches_frequency_response():
    F = pb.LTIFilter([2.0, 30.0], [1.0, 7.0, 30.0, 24.0])  # (2s+30)/((s+1)(s+2)(s+4)... ) strictly proper
    for w in (0.1, 1.0, 10.0):
        s = 1j * w
        tf = np.polyval(F.num, s) / np.polyval(F.den, s)
        ss = F.C @ np.linalg.solve(s * np.eye(F.order) - F.A, F.B)
        assert ss == pytest.approx(tf, rel=1e-12)


def test_python_control_transfer_function_accepted():
    control = pytest.importorskip("control")
    F = as_filter(control.tf([20.0], [1.0, 20.0]))
    assert F.order == 1 and F.dc_gain == pytest.approx(1.0)


@pytest.mark.parametrize(
    "num, den, match",
    [
        ([1.0, 1.0], [1.0, 1.0], "strictly proper"),
        ([1.0], [1.0, -1.0], "Hurwitz"),
        ([1.0], [1.0], "degree >= 1"),
        ([0.0], [1.0, 2.0], "non-zero"),
        ([np.nan], [1.0, 2.0], "finite"),
    ],
)
def test_bad_filters(num, den, match):
    with pytest.raises(ValueError, match=match):
        pb.LTIFilter(num, den)


@pytest.mark.parametrize("filt", [10.0, ([30.0, 300.0], [1.0, 13.0, 300.0])])
def test_highpass_start_makes_pF_equal_F_of_derivative(filt):
    """pF[v] from the DC-steady start equals F[dv/dt] from a zero start, for v = sin(3t) + 2."""
    F = as_filter(filt)
    A, B, C = F.A, F.B, F.C
    v = lambda t: np.sin(3 * t) + 2.0
    dv = lambda t: 3 * np.cos(3 * t)
    r = F.order

    def rhs(t, s):
        return np.concatenate([A @ s[:r] + B * v(t), A @ s[r:] + B * dv(t)])

    s0 = np.concatenate([F.initial_state([v(0.0)], highpass=True)[:, 0], np.zeros(r)])
    sol = solve_ivp(rhs, (0, 3), s0, rtol=1e-12, atol=1e-12, dense_output=True)
    for t in np.linspace(0, 3, 31):
        s = sol.sol(t)
        pF = C @ (A @ s[:r] + B * v(t))
        Fd = C @ s[r:]
        assert pF == pytest.approx(Fd, abs=1e-9)


@pytest.fixture(scope="module")
def circuit_tight():
    return circuit.simulate("gd", rtol=1e-12, atol=1e-12, t_final=10.0, n_points=501)


def test_pbep_identity_along_closed_loop_circuit(circuit_tight):
    r = circuit_tight
    resid = r.regression_residual(circuit.G(circuit.THETA))
    scale = np.abs(r.y).max()
    assert scale > 100.0
    assert np.abs(resid).max() <= 1e-8 * scale  # relative; |Y| reaches ~340 here
    assert np.abs(resid[0]).max() == 0.0  # exact at t = 0 by construction


def test_standard_lre_identity_along_closed_loop_circuit():
    r = circuit.simulate("gradient", t_final=5.0, n_points=201)
    resid = r.regression_residual(circuit.C(circuit.THETA))
    assert np.abs(resid).max() <= 1e-9 * max(1.0, np.abs(r.y).max())


def test_pbep_identity_ph_example():
    r = ph_lti.simulate("gd", t_final=5.0, n_points=201)
    resid = r.regression_residual(ph_lti.G(ph_lti.THETA))
    assert np.abs(resid).max() <= 1e-8 * max(1.0, np.abs(r.y).max())


def test_pbep_layout_circuit():
    reg = circuit.pbep(10.0)
    assert (reg.p, reg.m) == (3, 1)
    z0 = reg.initial_state(np.array([1.0, 2.0]), np.array([1.0, 15.0]), np.array([0.0, 1.0]))
    Y, Om = reg.signals(z0, np.array([1.0, 2.0]), np.array([1.0, 15.0]), np.array([0.0, 1.0]))
    assert Y.shape == (1,) and Om.shape == (3, 1)
    np.testing.assert_array_equal(Om, 0.0)  # all filtered signals start at zero


def test_combined_form_gives_same_regression_as_separable():
    """Remark P10: parameterising s - d at once gives the same Y and Omega up to ordering."""
    bal = pb.PowerBalance.combined(
        q=2, n=2, n_p=2,
        phi_sd=lambda x, up, yp: np.array([-x[1] ** 2]), G_sd=lambda th: np.array([th[1]]),
        b_sd=lambda x, up, yp: up[1] * yp[1],
        phi_S=circuit.phi_S, G_S=circuit.G_S,
    )
    reg_c = pb.PBEP(bal, 10.0)
    reg_s = circuit.pbep(10.0)
    x, up, yp = np.array([3.0, 2.0]), np.array([1.2, 15.0]), np.array([0.0, 3.0])
    z = np.linspace(0.1, 0.9, reg_s.n_states)  # any state: same channels in another order
    # channels: separable low = (phi_d, b_s - b_d), combined low = (-phi_sd, b_sd): the same signals
    zc = z.copy()
    Ys, Os = reg_s.signals(z, x, up, yp)
    Yc, Oc = reg_c.signals(zc, x, up, yp)
    assert Yc == pytest.approx(Ys)
    # separable order (S1, S2, d); combined order (sd, S1, S2), s - d = E x1 - theta2 x2^2
    np.testing.assert_allclose(Oc[[1, 2, 0], 0], Os[:, 0], rtol=1e-14)


def test_from_data_approaches_continuous_regression(circuit_tight):
    r = circuit_tight
    reg = circuit.pbep(10.0)
    u_p = np.column_stack([r.u[:, 0], np.full(r.t.size, 15.0)])
    y_p = np.column_stack([np.zeros(r.t.size), r.x[:, 0]])
    Y, Om = reg.from_data(r.t, r.x, u_p, y_p)
    err = np.abs(Y[:, 0] - r.y[:, 0]).max() / np.abs(r.y).max()
    assert err < 2e-3
    resid = Y[:, 0] - np.einsum("kp,p->k", Om[:, :, 0], circuit.G(circuit.THETA))
    assert np.abs(resid).max() / np.abs(Y).max() < 5e-3
