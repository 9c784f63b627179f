"""Symbolic front-end: derived separation, checks, compiled core objects equal to the hand-written ones."""

import numpy as np
import pytest
import sympy as sp

import powerbalance as pb
from powerbalance.examples import circuit, ph_lti
from powerbalance.symbolic import DissipativeModel, PowerBalanceError

x1, x2, u, E = sp.symbols("x1 x2 u E")
t1, t2 = sp.symbols("theta1 theta2", positive=True)


@pytest.fixture(scope="module")
def circ():
    return circuit.symbolic_model()


@pytest.fixture(scope="module")
def circ_run():
    """A closed-loop run of the hand-written circuit (G+D), to replay through both implementations."""
    r = circuit.simulate("gd", t_final=4.0, n_points=401)
    u_p = np.column_stack([r.u[:, 0], np.full(r.t.size, circuit.E_SOURCE)])
    y_p = np.array([circuit.plant.output(r.t[k], r.x[k], u_p[k], circuit.THETA) for k in range(r.t.size)])
    return r, u_p, y_p


def test_circuit_separation_is_the_papers(circ):
    sep = circ.separation
    assert list(sep.G) == [t1, t1 ** 2, t2]                      # (calg) with alpha = 2
    assert list(sep.phi_S) == [x1 ** 2 / 2, x2 ** 2 / 2] and list(sep.phi_d) == [x2 ** 2]
    assert sep.b_s == E * x1 and sep.b_S == 0 and sep.b_d == 0 and sep.sizes == {"s": 0, "S": 2, "d": 1}
    assert circ.verification["power_balance"].startswith("symbolic")
    comb = circ.combined                                          # P10: s - d in one block
    assert list(comb.G) == [t2, t1, t1 ** 2] and list(comb.phi_sd) == [-x2 ** 2] and comb.b_sd == E * x1


def test_circuit_standard_parameterisation_is_the_papers(circ):
    A6 = circ.standard_parameterisation()
    assert list(A6.C) == [1 / t1, 1 / t1 ** 2, t2 / t1 ** 2]      # Theta of §5.2
    assert A6.w_f == sp.Matrix([[0, 0, 0], [0, 0, -x2]])
    assert A6.phi_g[0] == sp.Matrix([[-x2, 1], [0, 0]]) and A6.phi_g[1] == sp.Matrix([[0, 0], [x1, 0]])


def test_circuit_regressions_equal_hand_written_along_a_simulation(circ, circ_run):
    r, u_p, y_p = circ_run
    pairs = [(circ.pbep(10.0), circuit.pbep(10.0)), (circ.standard_lre(10.0), circuit.standard_lre(10.0))]
    for sym, hand in pairs:
        Ys, Os = sym.from_data(r.t, r.x, u_p, y_p)
        Yh, Oh = hand.from_data(r.t, r.x, u_p, y_p)
        assert np.abs(Yh).max() > 1.0
        np.testing.assert_allclose(Ys, Yh, rtol=0, atol=1e-12 * np.abs(Yh).max())
        np.testing.assert_allclose(Os, Oh, rtol=0, atol=1e-12 * np.abs(Oh).max())
        # the continuous-time face at the same filter states
        z = hand.initial_state(r.x[0], u_p[0], y_p[0])
        for k in range(0, r.t.size, 40):
            a, b = sym.evaluate(z, r.x[k], u_p[k], y_p[k]), hand.evaluate(z, r.x[k], u_p[k], y_p[k])
            for va, vb in zip(a, b):
                np.testing.assert_allclose(va, vb, rtol=1e-12, atol=1e-12)
    pl = circ.plant()
    G, J = circ.G_function(jacobian=True)
    for k in range(0, r.t.size, 25):
        th = r.theta_hat[k]
        np.testing.assert_allclose(pl.f(r.x[k], th), circuit.f(r.x[k], th), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pl.g(r.x[k], th), circuit.g(r.x[k], th), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(G(th), circuit.G(th), rtol=1e-12)
        np.testing.assert_allclose(J(th), circuit.G_jacobian(th), rtol=1e-12)
    assert all(info.backend == "numba" for info in circ.compile_info.values())


def test_circuit_symbolic_closed_loop_matches_hand_written(circ, circ_run):
    r = circ_run[0]
    G, J = circ.G_function(jacobian=True)
    est = pb.GDEstimator(G=G, G_jacobian=J, T=[[1, 0, 0], [0, 0, 1]], P=np.eye(2), gamma_g=100.0, gamma=50.0,
                         theta_g0=np.zeros(3), theta0=[0.5, 0.5])
    assert est.backend == "numba"
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=circuit.X_STAR)
    rs = pb.simulate(circ.plant(), circ.pbep(10.0), est, ctrl, theta=circuit.THETA, x0=[0, 0], t_final=4.0,
                     sources=[15.0], n_points=401)
    assert np.abs(rs.theta_hat - r.theta_hat).max() < 1e-6        # integrator tolerance, not rounding
    assert np.abs(rs.x - r.x).max() < 1e-4
    # the model's symbols name the result (names flow through: plant -> settings -> pandas)
    assert rs.settings["names"]["x"] == [str(s) for s in circ.states]
    assert rs.settings["names"]["theta"] == [str(s) for s in circ.params]
    df = rs.to_pandas()
    assert [str(s) for s in circ.states] == df.columns[:2].tolist()


def test_ph_lti_from_port_hamiltonian_front_end():
    m = ph_lti.symbolic_model()
    th = m.params[0]
    assert list(m.separation.G) == [th, th ** 2] and list(m.separation.phi_s) == [m.controls[0] * s for s in m.states]
    assert m.separation.b_S == (m.states[0] ** 2 + m.states[1] ** 2) / 2
    r = ph_lti.simulate("gd", t_final=3.0, n_points=301)
    y_p = np.array([ph_lti.plant.output(r.t[k], r.x[k], r.u[k], ph_lti.THETA) for k in range(r.t.size)])
    for sym, hand in ((m.pbep(10.0), ph_lti.pbep(10.0)), (m.standard_lre(10.0), ph_lti.standard_lre(10.0))):
        Ys, Os = sym.from_data(r.t, r.x, r.u, y_p)
        Yh, Oh = hand.from_data(r.t, r.x, r.u, y_p)
        np.testing.assert_allclose(Ys, Yh, rtol=0, atol=1e-12 * max(np.abs(Yh).max(), 1.0))
        np.testing.assert_allclose(Os, Oh, rtol=0, atol=1e-12 * max(np.abs(Oh).max(), 1.0))
    pl = m.plant()
    for k in range(0, r.t.size, 30):
        np.testing.assert_allclose(pl.output(r.t[k], r.x[k], r.u[k], ph_lti.THETA), y_p[k], rtol=1e-12, atol=1e-14)
    res = m.check_monotone(T=[[1.0, 0.0]])
    assert res.ok and res.certified and res.global_certificate and res.rho == pytest.approx(1.0, rel=1e-9)


def test_minimal_separation_merges_dependent_columns():
    """(theta1 + theta2) x1 and theta1 (x1 + 2 x1) share regressors: p = 2, not 4; constants and 1 go to b."""
    m = DissipativeModel(states=[x1, x2], controls=[u], params=[t1, t2], storage=(x1 ** 2 + x2 ** 2) / 2,
                         dissipation=(t1 + t2) * x1 ** 2 + 3 * t1 * x1 ** 2 + t2 * x2 ** 2 + 2 * t2 * x1 ** 2,
                         supply=u * x1, verify=False)
    sep = m.separation
    assert sep.p == 2 and sep.sizes["d"] == 2
    recon = sp.expand((sep.phi_d.T * sep.G_d)[0, 0] + sep.b_d)
    assert recon == sp.expand(m.dissipation)
    # proportional regressors: theta1 x1^2 + theta2 * 2 x1^2 -> one column theta1 + 2 theta2
    m2 = DissipativeModel(states=[x1], controls=[u], params=[t1, t2], storage=x1 ** 2 / 2,
                          dissipation=t1 * x1 ** 2 + 2 * t2 * x1 ** 2, supply=u * x1, verify=False)
    assert m2.separation.p == 1 and sp.expand(m2.separation.G_d[0] * m2.separation.phi_d[0]) == \
        sp.expand((t1 + 2 * t2) * x1 ** 2)
    # parameter functions dependent through a constant: theta1/(theta1+theta2) + theta2/(theta1+theta2) = 1
    with pytest.warns(UserWarning, match=r"\['theta2'\] do not enter the power balance"):
        m3 = DissipativeModel(states=[x1], controls=[u], params=[t1, t2], storage=x1 ** 2 / 2,
                              dissipation=(t1 / (t1 + t2) + t2 / (t1 + t2) + t1) * x1 ** 2, supply=u * x1,
                              verify=False)
    assert list(m3.separation.G_d) == [t1] and sp.simplify(m3.separation.b_d - x1 ** 2) == 0


def test_user_G_overrides_and_reexpresses():
    S = (t1 * x1 ** 2 + t1 ** 2 * x2 ** 2) / 2
    m = DissipativeModel(states=[x1, x2], controls=[u], sources=[E], params=[t1, t2], storage=S,
                         dissipation=t2 * x2 ** 2, supply=E * x1, G={"S": [2 * t1, t1 ** 2], "d": [t2 / 3]},
                         verify=False)
    assert list(m.separation.G_S) == [2 * t1, t1 ** 2] and list(m.separation.phi_S) == [x1 ** 2 / 4, x2 ** 2 / 2]
    assert list(m.separation.phi_d) == [3 * x2 ** 2]
    flat = DissipativeModel(states=[x1, x2], controls=[u], sources=[E], params=[t1, t2], storage=S,
                            dissipation=t2 * x2 ** 2, supply=E * x1, G=[t2, t1 ** 2, t1], verify=False)
    assert list(flat.separation.G) == [t1 ** 2, t1, t2]           # each block keeps the entries it uses


def test_promote_unknown_constant_source_P9():
    """DC motor with an unknown constant load torque: tau_L becomes a parameter (remark P9)."""
    i, w, V, tl = sp.symbols("i omega V tau_L")
    R, b = sp.symbols("R b", positive=True)
    L, K, J = sp.Rational(1, 20), 2, sp.Rational(1, 100)
    m = DissipativeModel(states=[i, w], controls=[V], sources=[tl], params=[R, b],
                         storage=L * i ** 2 / 2 + J * w ** 2 / 2, dissipation=R * i ** 2 + b * w ** 2,
                         supply=V * i - tl * w, dynamics=[(-R * i - K * w + V) / L, (K * i - b * w - tl) / J],
                         outputs=[i, -w])
    m9 = m.promote_sources(tl, domain={tl: (0.0, 1.0)})
    assert m9.params == [R, b, tl] and m9.sources == [] and m9.n_p == 1
    assert list(m9.separation.G_s) == [tl] and list(m9.separation.phi_s) == [-w] and m9.separation.b_s == V * i
    assert m9.verification["power_balance"].startswith("symbolic")
    th = np.array([2.0, 0.05, 0.3])
    x = np.array([0.4, -1.2])
    pl, pl0 = m9.plant(), m.plant()
    np.testing.assert_allclose(pl.dynamics(0.0, x, np.array([3.0]), th),
                               pl0.dynamics(0.0, x, np.array([3.0, 0.3]), th[:2]), rtol=1e-14)
    reg = m9.pbep(10.0)
    Y, Om = reg.signals(reg.initial_state(x, np.array([3.0]), np.array([0.4])), x, np.array([3.0]), np.array([0.4]))
    assert Om.shape == (3, 1)


def test_mass_matrix_form_and_numeric_fallback():
    """A 2-state model in mass-matrix form is verified and compiled (inline solve)."""
    q, qd, tau = sp.symbols("q q_dot tau")
    mm = sp.Symbol("m", positive=True)
    model = DissipativeModel(states=[q, qd], controls=[tau], params=[mm], storage=mm * qd ** 2 / 2 + q ** 2 / 2,
                             dissipation=qd ** 2 / 10, supply=qd * tau, mass_matrix=sp.diag(1, mm),
                             dynamics=[qd, tau - q - qd / 10], outputs=[qd])
    assert model.verification["power_balance"].startswith("symbolic")
    pl = model.plant()
    np.testing.assert_allclose(pl.dynamics(0.0, np.array([0.3, -0.2]), np.array([1.0]), np.array([2.0])),
                               [-0.2, (1.0 - 0.3 + 0.02) / 2.0], rtol=1e-14)


def test_numba_fallback_records_reason():
    from powerbalance.symbolic import compile_function

    k = sp.Symbol("k")
    fn, info = compile_function("weird", [sp.besselj(0, k)], [("x", [k])], shape=(1,))
    assert info.backend == "python" and "lambdify" in info.reason
    assert fn(np.array([0.0]))[0] == pytest.approx(1.0)


def test_port_hamiltonian_reparameterises_dissipation_P7():
    """Quadratic H = x^T Q x / 2 with R unknown: G_d are the distinct entries of Q R Q, phi_d = (2 - delta_ij) x_i x_j."""
    q1, q2, r1, r2 = sp.symbols("q1 q2 r1 r2", positive=True)
    Q = sp.Matrix([[q1, sp.Rational(1, 2)], [sp.Rational(1, 2), q2]])
    R = sp.diag(r1, r2)
    m = pb.port_hamiltonian(states=[x1, x2], J=[[0, -1], [1, 0]], R=R, H=(sp.Matrix([x1, x2]).T * Q *
                                                                          sp.Matrix([x1, x2]))[0, 0] / 2,
                            g=[[1], [0]], controls=[u], params=[q1, q2, r1, r2])
    D = (Q * R * Q).applyfunc(sp.expand)
    assert [sp.expand(g) for g in m.separation.G_d] == [D[0, 0], D[0, 1], D[1, 1]]
    assert list(m.separation.phi_d) == [x1 ** 2, 2 * x1 * x2, x2 ** 2]
    assert m.verification["power_balance"].startswith("symbolic")
    assert list(m.separation.G_s) == [q1] and m.separation.b_s == u * x2 / 2      # s = u y, y = g^T grad H


def test_measured_outputs_in_the_supply():
    """With outputs as a dict, the supply may use y_p itself (a measured port); the check substitutes it."""
    y = sp.Symbol("y")
    m = DissipativeModel(states=[x1, x2], controls=[u], params=[t1], storage=t1 * (x1 ** 2 + x2 ** 2) / 2,
                         dissipation=t1 * x2 ** 2, supply=u * y, outputs={y: t1 * x1},
                         dynamics=[-x2 + u, x1 - x2])
    assert m.separation.b_s == u * y and m.separation.p == 2
    reg = m.pbep(5.0)
    x, up, yp = np.array([0.3, -0.4]), np.array([1.5]), np.array([0.3 * 1.2])
    Y, Om = reg.signals(reg.initial_state(x, up, yp), x, up, yp)
    assert Om.shape == (2, 1)


def test_numerical_verification_paths():
    from powerbalance.symbolic.separation import Sampler, is_identity

    k = sp.Symbol("k", positive=True)
    ok, how, res = is_identity(sp.gamma(k + 3) - (k + 2) * (k + 1) * sp.gamma(k + 1) + 0 * k, Sampler({k: (0.5, 2)}))
    assert ok and res < 1e-12
    q, v, w, z, tau = sp.symbols("q v w z tau")
    mm = sp.Symbol("m", positive=True)
    # mass-matrix form with n = 4 and no costate: checked at random points
    model = DissipativeModel(states=[q, v, w, z], controls=[tau], params=[mm],
                             storage=(q ** 2 + w ** 2) / 2 + mm * (v ** 2 + z ** 2) / 2, dissipation=v ** 2,
                             supply=v * tau, mass_matrix=sp.diag(1, mm, 1, mm), dynamics=[v, tau - q - v, z, -w],
                             outputs=[v])
    assert model.verification["power_balance"].startswith("numerical at 24 random points")
    with pytest.raises(PowerBalanceError, match="relative residual"):
        DissipativeModel(states=[q, v, w, z], controls=[tau], params=[mm],
                         storage=(q ** 2 + w ** 2) / 2 + mm * (v ** 2 + z ** 2) / 2, dissipation=2 * v ** 2,
                         supply=v * tau, mass_matrix=sp.diag(1, mm, 1, mm), dynamics=[v, tau - q - v, z, -w])


def test_combined_form_P10_closed_loop(circ):
    """The P10 form (G = (theta2, theta1, theta1^2)) runs the G+D loop and keeps Y = Omega^T G(theta)."""
    G, J = circ.G_function(combined=True, jacobian=True)
    np.testing.assert_allclose(G(circuit.THETA), [1.5, 1.0, 1.0])
    mono = circ.check_monotone(combined=True)
    assert mono.ok and mono.certified and mono.global_certificate
    est = pb.GDEstimator(G=G, G_jacobian=J, T=mono.T, P=mono.P, gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3),
                         theta0=[0.5, 0.5])
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=circuit.X_STAR)
    r = pb.simulate(circ.plant(), circ.pbep(10.0, combined=True), est, ctrl, theta=circuit.THETA, x0=[0, 0],
                    t_final=4.0, sources=[15.0], n_points=201)
    resid = r.y[:, 0] - r.omega[:, :, 0] @ G(circuit.THETA)
    assert np.abs(resid).max() < 1e-6 * np.abs(r.y).max()
    assert np.abs(r.theta_hat[-1] - circuit.THETA).max() < 1e-3


def test_verification_says_when_the_power_balance_was_not_checked():
    """``verify=False`` with dynamics is recorded as such, not as 'no dynamics'."""
    x1, x2, u, k, c = sp.symbols("x1 x2 u k c")
    kw = dict(states=[x1, x2], controls=[u], params=[k, c], storage=k * x1 ** 2 / 2 + x2 ** 2 / 2,
              dissipation=c * x2 ** 2, supply=x2 * u, numba=False)
    skipped = pb.DissipativeModel(dynamics=[x2, -k * x1 - c * x2 + u], verify=False, **kw)
    assert skipped.verification["power_balance"] == "not checked (verify=False)"
    assert pb.DissipativeModel(verify=False, **kw).verification["power_balance"] == "not checked (no dynamics)"
