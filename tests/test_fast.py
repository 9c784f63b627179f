"""engine="fast": the compiled closed loop against tight scipy references, its methods, and bad input."""

from __future__ import annotations

import os

import numpy as np
import pytest
from numba import njit

from powerbalance import CertaintyEquivalentController
from powerbalance.estimators.base import AbstractEstimator
from powerbalance.examples import circuit, ph_lti
from powerbalance.fast import RODAS4, RODAS5P, ROS34PW2, FastCompileError, simulate_fast

EXAMPLES = {"circuit": circuit, "ph": ph_lti}

# (max |theta_hat - ref|, max |x - ref|) over the whole 2001-point output grid
TOLERANCES = {
    ("circuit", "gd"): (1e-6, 1e-3),       # the target
    ("circuit", "gradient"): (1e-5, 1e-4),
    ("ph", "gd"): (1e-5, 1e-4),
    ("ph", "gradient"): (1e-4, 1e-4),      # Theta_hat ~ 10 there
    ("circuit", "lsd"): (1e-6, 1e-3),      # estimators inside the Rosenbrock block (compiled_field)
    ("circuit", "drem"): (1e-6, 1e-3),
    ("circuit", "ngd"): (1e-6, 1e-3),      # G+D's partitioned scheme with the normalised gain at the nodes
}


@pytest.fixture(scope="module")
def references():
    """Tight scipy runs (LSODA, rtol = atol = 1e-12), computed once."""
    cache = {}

    def get(example, estimator):
        key = (example, estimator)
        if key not in cache:
            cache[key] = EXAMPLES[example].simulate(estimator, rtol=1e-12, atol=1e-12, stall=None)
        return cache[key]

    return get


@pytest.mark.parametrize("example, estimator", [
    pytest.param(*k, marks=pytest.mark.slow) if k == ("ph", "gradient") else k   # its tight reference: ~20 s
    for k in TOLERANCES])
def test_fast_matches_tight_scipy_reference(references, example, estimator):
    ref = references(example, estimator)
    res = EXAMPLES[example].simulate(estimator, engine="fast", stall=None)
    tol_theta, tol_x = TOLERANCES[(example, estimator)]
    assert res.status == 0, res.message
    assert res.engine == "fast"
    np.testing.assert_array_equal(res.t, ref.t)
    assert res.x.shape == ref.x.shape and res.theta_hat.shape == ref.theta_hat.shape
    assert res.y.shape == ref.y.shape and res.omega.shape == ref.omega.shape and res.u.shape == ref.u.shape
    assert np.abs(res.theta_hat - ref.theta_hat).max() < tol_theta
    assert np.abs(res.x - ref.x).max() < tol_x
    assert np.abs(res.u - ref.u).max() < 100 * tol_x
    if estimator == "gradient":
        assert res.delta is None
    else:      # Delta relative (DREM's det(s Omega_e) reaches 1.6e5 on the circuit)
        assert (np.abs(res.delta - ref.delta) / np.maximum(1.0, np.abs(ref.delta))).max() < 10 * tol_theta
    for arr in (res.x, res.u, res.theta_hat, res.theta_used, res.y, res.omega):
        assert np.all(np.isfinite(arr))
    assert res.nsteps > 0 and res.nfev > res.nsteps and res.njev > 0
    assert res.settings["rtol"] > 0 and res.settings["h_max_used"] > 0


def test_fast_is_cheap_in_steps_for_the_circuit(references):
    """Cost cap: the structure-exploiting scheme needs a few hundred steps for 20 s, not tens of thousands."""
    res = circuit.simulate("gd", engine="fast", stall=None)
    assert res.nsteps < 600
    assert res.nfev < 10_000


@pytest.mark.parametrize("estimator", ["lsd", "drem"])
def test_both_schemes_report_the_estimate_and_its_delta(references, estimator):
    """Partitioned (default) and block schemes integrate the same loop; the result holds theta_hat (q) and Delta."""
    ref = references("circuit", estimator)
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build(estimator)
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=20.0, sources=circuit.EXAMPLE.sources)
    runs = {scheme: simulate_fast(circuit.plant, reg, est, ctrl, scheme=scheme, **kw)
            for scheme in ("partitioned", "block")}
    for scheme, res in runs.items():
        assert res.settings["scheme"].startswith(scheme)
        assert res.status == 0 and res.theta_hat.shape == (2001, 2) and res.delta.shape == (2001,)
        assert res.delta[0] == 0.0 and res.delta[-1] > 0.0
        assert np.abs(res.theta_hat - ref.theta_hat).max() < 1e-6
    assert runs["partitioned"].nsteps < runs["block"].nsteps / 4      # why partitioned is the default
    field = est.compiled_field()
    assert field.n1 == est.n_states - 2 and field.first_step is not None


def test_a_redone_pass_keeps_an_own_first_stage_and_integrates_gd_again(monkeypatch, references):
    """``Opts.refresh_first_stage``: G+D (gain gamma_g) integrates its first stage again on a redone pass's
    signals, LS+D and DREM keep theirs; kept or integrated again, LS+D stays within 1e-6 of the reference and
    the two runs within 1e-7 of each other."""
    from powerbalance.compiled import api

    seen = []
    run = api._run

    def spy(loop, x0, args, refresh=None):
        opts = args[5]
        seen.append(opts.refresh_first_stage)
        if refresh is not None:
            args = args[:5] + (opts._replace(refresh_first_stage=refresh),) + args[6:]
        return run(loop, x0, args)

    monkeypatch.setattr(api, "_run", spy)
    kept = circuit.simulate("lsd", engine="fast", stall=None)
    circuit.simulate("gd", engine="fast", t_final=1.0, stall=None)
    assert seen == [False, True]
    monkeypatch.setattr(api, "_run", lambda loop, x0, args: spy(loop, x0, args, refresh=True))
    again = circuit.simulate("lsd", engine="fast", stall=None)
    ref = references("circuit", "lsd")
    assert kept.settings["n_corrected"] > 0
    for res in (kept, again):
        assert res.status == 0 and np.abs(res.theta_hat - ref.theta_hat).max() < 1e-6
    assert np.abs(kept.theta_hat - again.theta_hat).max() < 1e-7


def test_scheme_argument_is_checked():
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("gd")
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=0.1, sources=circuit.EXAMPLE.sources)
    with pytest.raises(ValueError, match="scheme: expected"):
        simulate_fast(circuit.plant, reg, est, ctrl, scheme="split", **kw)
    with pytest.raises(ValueError, match="scheme: G\\+D runs only in the partitioned"):
        simulate_fast(circuit.plant, reg, est, ctrl, scheme="block", **kw)


def test_information_first_step_is_exact_quadrature():
    """With beta = 0 and node data of a quintic, the Radau step of M' = Omega Omega^T integrates it exactly."""
    from powerbalance.estimators._fields import information_first_step
    from powerbalance.compiled.tableaus import _RADAU_A, _RADAU_C, _RADAU_DD, _RADAU_U1

    p, m, h = 2, 1, 0.3
    om = lambda t: np.array([[1.0 + t], [2.0 - t * t]])            # Omega Omega^T: degree <= 4
    nodes = np.concatenate([np.concatenate([om(c * h).ravel() for c in _RADAU_C]), np.zeros(3 * m),
                            om(0.0).ravel(), np.zeros(m)])
    n1 = p * p + p + 1
    b0 = np.concatenate([np.eye(p).ravel(), np.zeros(p), [0.5]])
    out = np.zeros(4 * n1)
    information_first_step(b0, h, nodes, p, m, n1, 0.0, 0.0, _RADAU_A, _RADAU_DD, _RADAU_U1, out)
    ts = np.linspace(0.0, h, 20001)
    exact = np.eye(p) + np.trapezoid([om(t) @ om(t).T for t in ts], ts, axis=0)
    np.testing.assert_allclose(out[2 * n1:2 * n1 + p * p].reshape(p, p), exact, rtol=1e-8)
    assert out[2 * n1 + p * p + p] == 0.5                            # psi' = 0 without forgetting


def test_block_field_kernel_equals_the_estimator_rhs():
    """The compiled field the engine integrates is MixingEstimator.rhs (first stage and eq. (thet))."""
    from powerbalance.estimators._fields import SCRATCH

    def check_field(kernel, state, y, omega, params, p, m, q, G_hat):
        out = np.zeros(state.size)
        delta = kernel(state, y.ravel(), omega.ravel(), params, p, m, q, G_hat, np.zeros(SCRATCH(p)), out)
        return float(delta), out

    rng = np.random.default_rng(3)
    for kind in ("lsd", "drem"):
        _, est, _, _, _ = circuit.EXAMPLE.build(kind)
        field, mix, params, n1, _ = est.compiled_field()
        for _ in range(5):
            state = est.initial_state()
            A = rng.normal(size=(3, 3))
            state[:9] = (A @ A.T).ravel()
            state[9:12] = rng.normal(size=3)
            state[n1:] = rng.uniform(0.2, 2.0, size=2)
            y, om = rng.normal(size=1), rng.normal(size=(3, 1))
            delta, out = check_field(field, state, y, om, params, 3, 1, 2, circuit.G(state[n1:]))
            np.testing.assert_allclose(out, est.rhs(state, y, om), rtol=1e-10, atol=1e-12)
            assert delta == pytest.approx(est.delta_of(state), rel=1e-12)


@pytest.mark.parametrize("estimator", ["lsd", "drem", "ngd"])
def test_box_projection_runs_compiled_and_matches_scipy(estimator):
    """ph's examples project LS+D, DREM and normalised G+D onto a box: the compiled engine applies the same
    smooth projection (box_tangent_flat) to the estimate's field."""
    ref = ph_lti.simulate(estimator, rtol=1e-11, atol=1e-12, stall=None, t_final=5.0, n_points=501)
    res = ph_lti.simulate(estimator, engine="fast", stall=None, t_final=5.0, n_points=501)
    assert res.status == 0, res.message
    assert np.abs(res.theta_hat - ref.theta_hat).max() < 1e-5 * max(1.0, np.abs(ref.theta_hat).max())
    assert np.abs(res.x - ref.x).max() < 1e-4


def _box_tangent_reference(theta, v, lower, upper, layer, P):
    """Pomet-Praly smooth projection written plainly (active set grown until no face is left outward)."""
    q = theta.size
    f, v = v.copy(), v.copy()
    s, side = np.ones(q), np.zeros(q)
    for i in range(q):
        if theta[i] < lower[i] + layer[i]:
            s[i], side[i] = max(0.0, (theta[i] - lower[i]) / layer[i]), -1.0
        elif theta[i] > upper[i] - layer[i]:
            s[i], side[i] = max(0.0, (upper[i] - theta[i]) / layer[i]), 1.0
    active = np.zeros(q, dtype=bool)
    for _ in range(q):
        new = (~active) & (side * v > 0.0)
        if not new.any():
            break
        active |= new
        idx = np.flatnonzero(active)
        lam = np.linalg.solve(P[np.ix_(idx, idx)], (1.0 - s[idx]) * f[idx])
        v = f - P[:, idx] @ lam
    return v


def test_box_tangent_flat_equals_the_sampled_face():
    from powerbalance.estimators import Box
    from powerbalance.estimators._fields import PROJ_SCRATCH, box_tangent_flat

    rng = np.random.default_rng(5)
    box = Box([0.1, -1.0, 0.0], [5.0, 1.0, 2.0], layer=[0.2, 0.1, 0.3])
    W = np.diag([1.0, 2.0, 0.5])
    for _ in range(200):
        th = rng.uniform([0.0, -1.1, -0.1], [5.1, 1.1, 2.1])
        v = rng.normal(size=3)
        want = _box_tangent_reference(th, v, box.lower, box.upper, box.layer, np.linalg.inv(W))
        np.testing.assert_allclose(box.tangent(th, v, W), want, rtol=1e-12, atol=1e-14)
        got = v.copy()
        box_tangent_flat(th, got, box.continuous_tail(W), 3, np.zeros(PROJ_SCRATCH(3)))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_non_box_projection_is_refused():
    from powerbalance.estimators import ConvexSet

    class Ball(ConvexSet):
        def contains(self, theta):
            return float(np.sum(np.square(theta))) <= 100.0

        def project(self, z, W):
            return z

        def tangent(self, theta, v, W):
            return v

    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("lsd")
    est.projection = Ball()
    with pytest.raises(FastCompileError, match="projection"):
        simulate_fast(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=0.1,
                      sources=circuit.EXAMPLE.sources)


def test_regression_identity_holds_along_the_fast_run():
    """Y - Omega^T G(theta) stays at integration-error level (the signals are interpolated linearly)."""
    res = circuit.simulate("gd", engine="fast", stall=None)
    resid = res.regression_residual(circuit.G(circuit.THETA))
    assert np.abs(resid).max() < 1e-5 * np.abs(res.y).max()


def test_fixed_step_converges_to_the_adaptive_solution(references):
    ref = references("ph", "gd")
    errs = []
    for dt in (4e-3, 2e-3):
        res = ph_lti.simulate("gd", engine="fast", dt=dt, stall=None)
        assert res.status == 0
        errs.append(np.abs(res.theta_hat - ref.theta_hat).max())
    assert errs[1] < errs[0] / 3          # at least second order (third expected)


def test_plain_python_functions_are_compiled():
    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")

    def beta(x, theta, t):  # not decorated: numba compiles it
        return np.array([-10.0 * (theta[1] * 225.0 / 15.0 * x[1] - 15.0 * x[0]) + 1.0])

    ref_ctrl = CertaintyEquivalentController(circuit.beta, m=1)
    ctrl = CertaintyEquivalentController(beta, m=1)
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=1.0, sources=circuit.EXAMPLE.sources, n_points=11)
    a = simulate_fast(circuit.plant, reg, est, ctrl, **kw)
    b = simulate_fast(circuit.plant, reg, est, ref_ctrl, **kw)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-12)


def test_non_compilable_function_raises_a_clear_error():
    import scipy.linalg

    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")

    def beta_scipy(x, theta, t):
        return scipy.linalg.expm(np.eye(1)) @ x[:1]

    ctrl = CertaintyEquivalentController(beta_scipy, m=1)
    with pytest.raises(FastCompileError, match=r"beta .*beta_scipy.*cannot be compiled.*engine='scipy'"):
        simulate_fast(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=1.0,
                      sources=circuit.EXAMPLE.sources)
    assert issubclass(FastCompileError, TypeError)


def test_unsupported_estimator_raises():
    reg, _, ctrl, _, _ = circuit.EXAMPLE.build("gd")

    class Frozen(AbstractEstimator):
        p = 3

        def __init__(self):
            self._state = np.ones(2)

        def initial_state(self):
            return np.ones(2)

        def output(self, state):
            return state

    with pytest.raises(FastCompileError, match="Frozen.*not supported.*engine='scipy'"):
        simulate_fast(circuit.plant, reg, Frozen(), ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=1.0,
                      sources=circuit.EXAMPLE.sources)


@pytest.mark.parametrize("kwargs, match", [
    (dict(rtol=0.0), "rtol"),
    (dict(dt=-1.0), "dt"),
    (dict(method="RK45"), "method"),
    (dict(t_eval=[0.0, 0.5, 0.4]), "t_eval"),
    (dict(bogus=1), "bogus"),
])
def test_bad_options(kwargs, match):
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("gd")
    with pytest.raises((ValueError, TypeError), match=match):
        simulate_fast(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=1.0,
                      sources=circuit.EXAMPLE.sources, **kwargs)


@njit
def _beta_exploding(x, theta, t):
    return np.array([np.exp(10.0 * t) * (1.0 + x[0] * x[0])])


def test_blow_up_stops_with_a_status_and_no_nan():
    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")
    ctrl = CertaintyEquivalentController(_beta_exploding, m=1)
    res = simulate_fast(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.ones(2), t_final=100.0,
                        sources=circuit.EXAMPLE.sources, dt=0.01)
    assert res.status < 0
    assert "non-finite" in res.message
    assert 0 < res.t.size < 2001 and res.t[-1] < 100.0
    for arr in (res.x, res.u, res.theta_hat, res.y, res.omega, res.delta):
        assert np.all(np.isfinite(arr))


# --- the methods ------------------------------------------------------------------------------
def _rosenbrock_solve(tab, f, jac, ft, y0, T, N):
    """Fixed steps of a Rosenbrock tableau in transformed form (the arithmetic of the compiled loop)."""
    y = np.array(y0, dtype=float)
    h = T / N
    for k in range(N):
        t = k * h
        M = np.eye(y.size) / (h * tab.gamma) - jac(t, y)
        U = []
        for i in range(tab.stages):
            Ys = y + sum(tab.a[i, j] * U[j] for j in range(i))
            R = f(t + tab.c[i] * h, Ys) + tab.d[i] * h * ft(t, y) + sum(tab.C[i, j] / h * U[j] for j in range(i))
            U.append(np.linalg.solve(M, R))
        y = y + sum(tab.m[i] * U[i] for i in range(tab.stages))
    return y


@pytest.mark.parametrize("tab", [ROS34PW2, RODAS4, RODAS5P], ids=lambda t: t.name)
def test_rosenbrock_tableaus_reach_their_order(tab):
    def f(t, y):
        return np.array([y[1], -y[0] + 0.1 * np.cos(t) * y[0] ** 2])

    def jac(t, y):
        return np.array([[0.0, 1.0], [-1.0 + 0.2 * np.cos(t) * y[0], 0.0]])

    def ft(t, y):
        return np.array([0.0, -0.1 * np.sin(t) * y[0] ** 2])

    from scipy.integrate import solve_ivp

    ref = solve_ivp(f, (0.0, 1.0), [1.0, 0.0], method="DOP853", rtol=1e-13, atol=1e-14).y[:, -1]
    e1 = np.abs(_rosenbrock_solve(tab, f, jac, ft, [1.0, 0.0], 1.0, 8) - ref).max()
    e2 = np.abs(_rosenbrock_solve(tab, f, jac, ft, [1.0, 0.0], 1.0, 16) - ref).max()
    assert np.log2(e1 / e2) > tab.order - 0.4


@pytest.mark.parametrize("m", [1, 2])
def test_radau_first_stage_keeps_the_gd_identity(m):
    """With Y = Omega^T G, theta_g - Phi theta_g0 = (I - Phi) G survives stiff steps (gamma_g |Omega|^2 h ~ 1e4),
    on the rank-one path (m = 1) and the general collocation (m = 2, a standard LRE's)."""
    from numba import njit

    from powerbalance.compiled import layout
    from powerbalance.compiled.first_stage import _radau_first_stage
    from powerbalance.compiled.tableaus import _RADAU_A, _RADAU_DD, _RADAU_U1

    @njit
    def radau_step(h, gamma_g, mu, RA, DD, U1, col, rw):     # the kernel has no Python wrapper: a compiled caller
        return _radau_first_stage(h, gamma_g, mu, RA, DD, U1, 1e-9, 1e-7, col, rw)

    rng = np.random.default_rng(7)
    p = 3
    G = np.array([1.0, 1.0, 1.5])
    tg0 = np.array([0.3, -0.2, 0.1])
    dims = layout.Dims(n=2, nz=2, ne=2, nb=p + p * p, p=p, q=2, m=1, my=m, q_used=2, nch=1, r=2, max_steps=1,
                       o_u=0, o_thu=1, o_Y=3, o_Om=4, o_v=7, nv=1, o_est=0, o_A=0, fs=1, o_out=0)
    opts = layout.Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0,
                       corr_tol=0.3, U1=_RADAU_U1, expo=0.2, autonomous=True, n_pred_max=4)
    tab = layout.Tableau(*(np.zeros((6, 6)) if k in ("a", "C", "H") else np.zeros(6) for k in layout.Tableau._fields))
    b0 = np.concatenate([tg0, np.eye(p).ravel()])
    _, fw = layout.work_arrays(np.zeros(6), b0, np.zeros(40), dims, opts, tab, np.zeros(1, dtype=np.int64))
    col = fw.col
    for k in range(20):
        Om = rng.standard_normal((3, p, m)) * 10.0
        Y = np.einsum("jpm,p->jm", Om, G)
        col.Om_nodes[:] = Om
        col.Y_nodes[:] = Y
        col.Om0[:] = Om[0]
        col.Y0[:] = Y[0]
        assert radau_step(1.0, 100.0, 0.0, _RADAU_A, _RADAU_DD, _RADAU_U1, col, fw.rw)
        col.b[:] = col.Bst[2]
    tg, Phi = col.b[:p], col.b[p:].reshape(p, p)
    np.testing.assert_allclose(tg - Phi @ tg0, (np.eye(p) - Phi) @ G, atol=1e-10)


@pytest.mark.parametrize("p", [1, 2, 3, 5])
def test_rank_one_radau_step_equals_the_general_collocation(p):
    """One output (``m = 1``, every PBEP) takes its own arithmetic (``_radau_rank_one``): its stage values and
    error estimate equal those of the general ``3m x 3m`` collocation (LU, inverse, Woodbury), on stiff and
    mild steps, G+D and normalised G+D, both branches of the refinement."""
    from powerbalance.compiled import layout
    from powerbalance.compiled.first_stage import (_node_gain, _radau5_error, _radau_collocation, _radau_matrices,
                                                   _radau_rank_one)
    from powerbalance.compiled.kernels import _inverse_at
    from powerbalance.compiled.tableaus import _RADAU_A, _RADAU_DD, _RADAU_U1

    @njit
    def both(h, gamma_g, mu, RA, DD, U1, atol, rtol, col, rw):
        hw0 = _node_gain(h, gamma_g, mu, col.Om_nodes[0])
        hw1 = _node_gain(h, gamma_g, mu, col.Om_nodes[1])
        hw2 = _node_gain(h, gamma_g, mu, col.Om_nodes[2])
        g0 = _node_gain(1.0, gamma_g, mu, col.Om0)
        ok = _radau_rank_one(hw0, hw1, hw2, h, g0, RA, DD, U1, atol, rtol, col, rw)
        one = np.concatenate((col.Bst.ravel(), col.err_b))
        _radau_matrices(hw0, hw1, hw2, RA, g0 / (U1 / h), col, rw)
        ok2 = _inverse_at(rw.K, 0, 3, rw.Ki, 0, rw.pv) and _inverse_at(rw.Wm, 0, 1, rw.Wmi, 0, rw.pw)
        _radau_collocation(hw0, hw1, hw2, RA, col, rw)
        _radau5_error(h, g0, DD, U1, atol, rtol, col, rw)
        return ok, ok2, one, np.concatenate((col.Bst.ravel(), col.err_b))

    rng = np.random.default_rng(11 + p)
    dims = layout.Dims(n=2, nz=2, ne=2, nb=p + p * p, p=p, q=2, m=1, my=1, q_used=2, nch=1, r=2, max_steps=1,
                       o_u=0, o_thu=1, o_Y=3, o_Om=4, o_v=7, nv=1, o_est=0, o_A=0, fs=1, o_out=0)
    opts = layout.Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0,
                       corr_tol=0.3, U1=_RADAU_U1, expo=0.2, autonomous=True, n_pred_max=4)
    tab = layout.Tableau(*(np.zeros((6, 6)) if k in ("a", "C", "H") else np.zeros(6) for k in layout.Tableau._fields))
    for h, scale, mu, tol in [(0.05, 1.0, 0.0, 1e30), (0.05, 1.0, 0.0, 1e-30), (1.0, 10.0, 0.0, 1e-7),
                              (0.3, 3.0, 0.5, 1e-9), (1e-4, 0.1, 0.0, 1e-30), (0.2, 1.0, 2.0, 1e30)]:
        b0 = np.concatenate([rng.standard_normal(p), 0.3 * rng.standard_normal(p * p)])
        _, fw = layout.work_arrays(np.zeros(6), b0, np.zeros(40), dims, opts, tab, np.zeros(1, dtype=np.int64))
        col = fw.col
        col.b[:] = b0
        Om = rng.standard_normal((3, p, 1)) * scale
        col.Om_nodes[:], col.Y_nodes[:] = Om, rng.standard_normal((3, 1))
        col.Om0[:], col.Y0[:] = 0.7 * Om[0], rng.standard_normal(1)
        ok, ok2, one, general = both(h, 100.0, mu, _RADAU_A, _RADAU_DD, _RADAU_U1, tol, tol, col, fw.rw)
        assert ok and ok2
        nB = 3 * (p + p * p)          # stage values, then the error estimate (a difference of them: their rounding)
        scale_B = np.abs(general[:nB]).max()
        np.testing.assert_allclose(one[:nB], general[:nB], rtol=1e-11, atol=1e-13 * scale_B)
        np.testing.assert_allclose(one[nB:], general[nB:], rtol=1e-9, atol=1e-11 * scale_B)


@pytest.mark.parametrize("tol, refined", [(1e30, False), (1e-30, True)])
def test_radau5_error_is_refined_only_where_it_would_reject(tol, refined):
    """The first-stage error estimate (Hairer & Wanner IV.8) against numpy: the first sweep
    ``e1 = (U1/h - J)^-1 (f(w) + sum DD_i (B_i - w) / h)`` where it passes the tolerance, the refined
    ``e2 = (U1/h - J)^-1 (f(w + e1) + ...)`` where it would reject the step."""
    from powerbalance.compiled import layout
    from powerbalance.compiled.first_stage import _radau_first_stage
    from powerbalance.compiled.tableaus import _RADAU_A, _RADAU_DD, _RADAU_U1

    @njit
    def radau_step(h, gamma_g, RA, DD, U1, atol, rtol, col, rw):
        return _radau_first_stage(h, gamma_g, 0.0, RA, DD, U1, atol, rtol, col, rw)

    rng = np.random.default_rng(3)
    p, m, h, g = 3, 1, 0.05, 100.0
    dims = layout.Dims(n=2, nz=2, ne=2, nb=p + p * p, p=p, q=2, m=1, my=m, q_used=2, nch=1, r=2, max_steps=1,
                       o_u=0, o_thu=1, o_Y=3, o_Om=4, o_v=7, nv=1, o_est=0, o_A=0, fs=1, o_out=0)
    opts = layout.Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0,
                       corr_tol=0.3, U1=_RADAU_U1, expo=0.2, autonomous=True, n_pred_max=4)
    tab = layout.Tableau(*(np.zeros((6, 6)) if k in ("a", "C", "H") else np.zeros(6) for k in layout.Tableau._fields))
    b0 = np.concatenate([rng.standard_normal(p), 0.1 * rng.standard_normal(p * p)])
    _, fw = layout.work_arrays(np.zeros(6), b0, np.zeros(40), dims, opts, tab, np.zeros(1, dtype=np.int64))
    col = fw.col
    col.b[:] = b0
    Om = rng.standard_normal((3, p, m))
    Y = rng.standard_normal((3, m))
    col.Om_nodes[:], col.Y_nodes[:] = Om, Y
    col.Om0[:], col.Y0[:] = 0.5 * Om[0], Y[0]
    assert radau_step(h, g, _RADAU_A, _RADAU_DD, _RADAU_U1, tol, tol, col, fw.rw)

    def cols(b):     # (theta_g, Phi) as p x (p + 1) columns
        return np.column_stack([b[:p], b[p:].reshape(p, p)])

    W, B = cols(b0), [cols(col.Bst[i]) for i in range(3)]
    Om0, Y0 = col.Om0, col.Y0
    forcing = np.zeros((m, p + 1))
    forcing[:, 0] = Y0

    def f(w):        # b' = -g Om0 (Om0^T w - c Y0) at the start, column by column
        return g * Om0 @ (forcing - Om0.T @ w)

    base = sum(_RADAU_DD[i] * (B[i] - W) for i in range(3)) / h
    M = _RADAU_U1 / h * np.eye(p) + g * Om0 @ Om0.T
    e1 = np.linalg.solve(M, f(W) + base)
    e2 = np.linalg.solve(M, f(W + e1) + base)
    expected = e2 if refined else e1
    assert not np.allclose(e1, e2, rtol=1e-6, atol=0.0)       # the refinement changes this stiff step's estimate
    np.testing.assert_allclose(cols(col.err_b), expected, rtol=1e-9, atol=1e-14)


def test_gauss_jordan_inverse_against_numpy():
    """``_inverse_at`` (Gauss-Jordan, partial pivoting) at an offset: numpy's inverse for 1-8 rows, a matrix whose
    leading entries are zero (pivoting needed), an ill-conditioned one within its condition; False on a singular one."""
    from powerbalance.compiled.kernels import _inverse_at

    @njit
    def inv(A, o):
        n = A.shape[1]
        S = np.zeros((o + 2 * n, n))
        S[o:o + n] = A
        piv = np.zeros(o + 2 * n, dtype=np.int64)
        ok = _inverse_at(S, o, n, S, o + n, piv)
        return ok, S[o + n:o + 2 * n].copy()

    rng = np.random.default_rng(2)
    cases = [rng.standard_normal((n, n)) + (n if n > 4 else 0) * np.eye(n) for n in range(1, 9)]
    cases.append(np.array([[0.0, 2.0, 1.0], [0.0, 0.0, 3.0], [4.0, 1.0, 0.0]]))
    U, _ = np.linalg.qr(rng.standard_normal((5, 5)))
    cases.append(U @ np.diag([1.0, 1e-2, 1e-4, 1e-6, 1e-8]) @ U.T)
    for A in cases:
        for o in (0, 3):
            ok, Ai = inv(A, o)
            assert ok
            ref = np.linalg.inv(A)
            cond = np.linalg.cond(A)
            assert np.abs(Ai - ref).max() <= 1e-13 * cond * np.abs(ref).max()
    ok, _ = inv(np.array([[1.0, 2.0], [2.0, 4.0]]), 1)
    assert not ok


def test_newton_form_of_the_stage_polynomial_equals_lagrange():
    """The Rosenbrock pass and the outputs read ``(Delta, calY)`` from the Newton form of the collocation
    polynomial (``_newton_divided`` + ``_newton_eval``): it reproduces a cubic through 4 nodes at absolute times,
    and equals the Lagrange form through 2-7 nodes."""
    from powerbalance.compiled.kernels import _newton_divided, _newton_eval

    @njit
    def newton(ts, vals, tau):
        k = ts.shape[0]
        z, coef, a = np.zeros(k), np.zeros((k, vals.shape[1])), np.zeros(vals.shape[1])
        _newton_divided(ts, vals, k, z, coef)
        _newton_eval(z, coef, k, tau, a)
        return a

    def lagrange(ts, vals, tau):
        w = [np.prod([(tau - tj) / (ti - tj) for j, tj in enumerate(ts) if j != i]) for i, ti in enumerate(ts)]
        return np.asarray(w) @ vals

    rng = np.random.default_rng(5)
    c = rng.standard_normal((4, 3))
    ts = 17.3 + np.array([0.0, 0.0155, 0.0645, 0.1])
    vals = np.array([[np.polyval(c[:, j], t - 17.0) for j in range(3)] for t in ts])
    for tau in (17.29, 17.35, 17.45, 17.6):
        np.testing.assert_allclose(newton(ts, vals, tau), [np.polyval(c[:, j], tau - 17.0) for j in range(3)],
                                   rtol=1e-9, atol=1e-12)
    for k in range(2, 8):
        ts = np.sort(rng.uniform(3.0, 3.5, k))
        vals = rng.standard_normal((k, 4))
        b = lagrange(ts, vals, 3.6)
        np.testing.assert_allclose(newton(ts, vals, 3.6), b, rtol=1e-8, atol=1e-10 * np.abs(b).max())


def test_hermite_interpolation_reproduces_quintics():
    from powerbalance.compiled.kernels import _hermite_newton, _newton_eval

    c = np.array([0.3, -1.0, 2.0, 0.5, -0.7, 0.2])
    ts = np.array([-0.5, 0.0, 0.8])
    vals = np.polyval(c, ts).reshape(3, 1)
    ders = np.polyval(np.polyder(c), ts).reshape(3, 1)
    z, coef, out = np.empty(6), np.empty((6, 1)), np.empty(1)
    _hermite_newton(ts + 1.0, 1.0, vals, ders, 0, 3, z, coef)
    for tau in (-0.3, 0.1, 0.55):
        _newton_eval(z, coef, 6, tau, out)
        assert abs(out[0] - np.polyval(c, tau)) < 1e-12


def test_gd_on_a_vector_regression_matches_scipy():
    """G+D on the standard LRE (vector Y, m = 2): the rank-m Radau reduction and its error estimate."""
    from powerbalance import GDEstimator, simulate

    reg = circuit.standard_lre(10.0)
    est = GDEstimator(G=circuit.C, T=np.array([[1.0, 0, 0], [0, 0, 1.0]]), P=np.eye(2), gamma_g=100.0, gamma=5.0,
                      theta_g0=np.zeros(3), theta0=np.array([0.8, 1.2]))
    ctrl = CertaintyEquivalentController(circuit.beta, m=1)
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=3.0, sources=circuit.EXAMPLE.sources, n_points=301)
    ref = simulate(circuit.plant, reg, est, ctrl, rtol=1e-12, atol=1e-12, stall=None, **kw)
    res = simulate_fast(circuit.plant, reg, est, ctrl, **kw)
    assert res.status == 0
    assert res.y.shape == ref.y.shape == (301, 2)
    assert np.abs(res.theta_hat - ref.theta_hat).max() < 1e-6
    assert np.abs(res.delta - ref.delta).max() < 1e-6
    assert np.abs(res.x - ref.x).max() < 1e-4


# --- p > 3: the first stage's adjugate by SVD -------------------------------------------------
@njit
def _f_rl(x, theta):
    return np.array([-theta[2] * x[0] / theta[0], -theta[1] * x[1] / theta[0] ** 2])


@njit
def _g_rl(x, theta):
    return np.array([[-x[1] / theta[0], 1.0 / theta[0]], [x[0] / theta[0] ** 2, 0.0]])


@njit
def _phi_d_rl(x):
    return np.array([x[1] ** 2, x[0] ** 2])


@njit
def _G_d_rl(theta):
    return np.array([theta[1], theta[2]])


@njit
def _G_rl(theta):
    return np.array([theta[0], theta[0] ** 2, theta[1], theta[2]])


@njit
def _source_rl(t):
    return np.array([15.0 + 10.0 * np.sin(7.0 * t) + 5.0 * np.sin(23.0 * t)])


@njit
def _beta_rl(x, theta, t):
    return np.array([1.0 + 0.5 * np.sin(11.0 * t)])      # open loop: excitation from u and E


def test_gd_with_p4_matches_scipy():
    """A circuit with a series resistance theta3 in the inductor branch: G = (theta1, theta1^2, theta2, theta3)."""
    from powerbalance import PBEP, GDEstimator, Plant, PowerBalance, simulate

    theta = np.array([1.0, 1.5, 0.2])
    plant = Plant(_f_rl, _g_rl, h=circuit.h, n=2, m=1, n_p=2, q=3, theta=theta)
    pb = PowerBalance(q=3, n=2, n_p=2, b_s=circuit.b_s, phi_S=circuit.phi_S, G_S=circuit.G_S, phi_d=_phi_d_rl,
                      G_d=_G_d_rl, theta=theta)
    reg = PBEP(pb, 10.0)
    T = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    est = GDEstimator(G=_G_rl, T=T, P=np.eye(3), gamma_g=100.0, gamma=1e6, theta_g0=np.zeros(4),
                      theta0=np.array([0.8, 1.2, 0.3]))
    ctrl = CertaintyEquivalentController(_beta_rl, m=1)
    kw = dict(theta=theta, x0=np.zeros(2), t_final=2.0, sources=_source_rl, n_points=201)
    ref = simulate(plant, reg, est, ctrl, rtol=1e-12, atol=1e-12, stall=None, **kw)
    res = simulate_fast(plant, reg, est, ctrl, **kw)
    assert res.status == 0, res.message
    assert res.omega.shape == (201, 4, 1)
    assert ref.delta.max() > 1e-3                        # the fourth direction is excited
    assert np.abs(res.theta_hat - ref.theta_hat).max() < 1e-5
    assert np.abs(ref.theta_hat[-1] - ref.theta_hat[0]).min() > 1e-2   # and the estimate moves
    assert np.abs(res.delta - ref.delta).max() < 1e-6 * ref.delta.max()
    assert np.abs(res.x - ref.x).max() < 1e-4


# ------------------------------------------------------------------ disk cache of the generated code
def test_generated_file_key_covers_code_and_data(tmp_path, monkeypatch):
    from powerbalance.compiled.codegen import _generated_file

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))

    def f1(x):
        return x + 1.0

    def f2(x):
        return x + 2.0

    src = "def model(x):\n    return _g(x)\n"
    a = _generated_file(src, {"_g": f1, "_c": np.array([1.0, 2.0])})
    assert a == _generated_file(src, {"_g": f1, "_c": np.array([1.0, 2.0])})
    assert open(a).read() == src and a.startswith(str(tmp_path))
    assert a != _generated_file(src, {"_g": f2, "_c": np.array([1.0, 2.0])})        # other code
    assert a != _generated_file(src, {"_g": f1, "_c": np.array([1.0, 3.0])})        # other data
    assert a != _generated_file(src + "\n", {"_g": f1, "_c": np.array([1.0, 2.0])})  # other source


@pytest.mark.slow
def test_second_process_loads_the_cached_model(tmp_path):
    """A model seen before (same NUMBA_CACHE_DIR) is loaded, not compiled, and gives the same run."""
    import json
    import subprocess
    import sys

    code = ("import json, time; from powerbalance.examples import circuit; t0 = time.perf_counter(); "
            "r = circuit.simulate('lsd', engine='fast', t_final=2.0); "
            "print(json.dumps([time.perf_counter() - t0, r.theta_hat[-1].tolist(), r.x[-1].tolist(), "
            "r.settings['build_seconds']]))")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    runs, files = [], []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        files.append(sorted(p.name for p in (tmp_path / "powerbalance-fast").iterdir()))
    # not bitwise: a process that compiles runs code of other floating-point order than one that loads it (measured
    # |dx| 5e-11 of 13.4 on this 2 s run; the set of cached signatures of the scipy-side kernels differs between the two)
    np.testing.assert_allclose(runs[0][1] + runs[0][2], runs[1][1] + runs[1][2], rtol=1e-9, atol=0)
    assert runs[1][0] < 0.5 * runs[0][0]
    assert any(f.startswith("pbfast_") for f in files[0])
    # the model and the allocation-free variants of the user's functions are loaded, not generated again: the
    # key of a function must not depend on the process (marshal.dumps of the same code differs between two)
    assert files[1] == files[0]
    assert runs[1][3] < 0.5                    # build: measured 0.03 s loaded, 3-6 s compiled



def test_function_fingerprint_is_the_same_in_two_processes(tmp_path):
    """The disk-cache key of generated code (user-function variants) must not depend on the process."""
    import subprocess
    import sys

    src = tmp_path / "gen.py"
    src.write_text("def f(x, out):\n    for i in range(x.shape[0]):\n        out[i] = 2.0 * x[i] + 1.5\n")
    code = (f"ns = {{}}\nexec(compile(open({str(src)!r}).read(), {str(src)!r}, 'exec'), ns)\n"
            "from powerbalance._gencache import fingerprint\nprint(fingerprint(ns['f']))\n")
    keys = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            for _ in range(3)}
    assert len(keys) == 1


def test_function_fingerprint_holds_what_a_closure_captures_and_its_defaults():
    """Two closures of one factory (or two functions differing in a default) compile to different code: their
    keys must differ, and a function capturing itself must not recurse for ever."""
    from powerbalance._gencache import fingerprint

    def make(alpha, w):
        def G(theta, scale=1.0, *, shift=0.0):
            return np.array([alpha * theta[0], w @ theta, theta[1]]) * scale + shift
        return G

    def make_defaults(scale, shift):
        def G(theta, scale=scale, *, shift=shift):
            return theta * scale + shift
        return G

    base = fingerprint(make(2.0, np.ones(2)))
    assert base == fingerprint(make(2.0, np.ones(2)))
    assert base != fingerprint(make(3.0, np.ones(2)))
    assert base != fingerprint(make(2.0, np.array([1.0, 2.0])))
    assert fingerprint(make_defaults(1.0, 0.0)) != fingerprint(make_defaults(2.0, 0.0))
    assert fingerprint(make_defaults(1.0, 0.0)) != fingerprint(make_defaults(1.0, 0.5))

    def recursive():
        def f(n):
            return 0 if n <= 0 else f(n - 1)
        return f

    assert fingerprint(recursive()) == fingerprint(recursive())


def test_function_fingerprint_survives_a_profiled_call():
    """numba rewrites a jitted function's co_flags the first time it is called under a profiler (0x1000003 ->
    0x2 with numba 0.68, Python 3.11): the function's key, and the loop's, must not change with it."""
    import cProfile

    from numba import njit

    from powerbalance._gencache import _code_key, fingerprint

    ns = {}
    exec(compile("from __future__ import annotations\nimport numpy as np\n"
                 "def G(theta):\n    return np.array([theta[0], theta[0] ** 2, theta[1]])\n",
                 __file__, "exec"), ns)
    G = njit(ns["G"])
    G(np.ones(2))
    before = fingerprint(G)
    profiler = cProfile.Profile()
    profiler.enable()
    try:
        G(np.ones(2))
    finally:
        profiler.disable()
    assert fingerprint(G) == before
    code = G.py_func.__code__
    assert _code_key(code.replace(co_flags=0x2)) == _code_key(code.replace(co_flags=0x1000003))
    assert _code_key(code.replace(co_flags=code.co_flags | 0x20)) != _code_key(code)   # a generator is not


def test_simulate_runs_either_engine_with_one_interface():
    """pb.simulate(engine="fast") is the compiled engine with the scipy engine's result and stall report."""
    import powerbalance as pb

    reg, est, ctrl, truth, _ = circuit.EXAMPLE.build("lsd")
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=5.0, sources=circuit.EXAMPLE.sources, n_points=101)
    a = pb.simulate(circuit.plant, reg, est, ctrl, **kw)
    b = pb.simulate(circuit.plant, reg, est, ctrl, engine="fast", **kw)
    assert a.engine.startswith("scipy") and b.engine == "fast"
    assert b.stall is not None and a.stall is not None
    np.testing.assert_allclose(b.theta_hat, a.theta_hat, atol=1e-5)
    with pytest.raises(ValueError, match="engine: expected 'auto', 'scipy' or 'fast'"):
        pb.simulate(circuit.plant, reg, est, ctrl, engine="casadi", **kw)
    with pytest.raises(ValueError, match="measurement_noise.*engine='scipy' only"):
        pb.simulate(circuit.plant, reg, est, ctrl, engine="fast", measurement_noise=lambda t: np.zeros(2), **kw)


def _twice(x):
    return np.array([2.0 * x[0]])


def _thrice(x):
    return np.array([3.0 * x[0]])


def test_codegen_keeps_the_functions_it_rewrote_alive():
    """The allocation-free rewrite of a user function is keyed by its dispatcher's ``id``: the generated code
    must keep the dispatcher alive, else a later function whose dispatcher gets the freed id would be handed
    the earlier one's rewrite and buffer (measured: the integral example's model called ``phi_d`` for
    ``phi_S`` when the dispatchers of a first pass over the terms were freed)."""
    import gc
    import weakref

    from powerbalance.compiled.codegen import _as_dispatcher, _Codegen, _probe, _probes

    cg = _Codegen()
    x = np.array([1.5])
    d = _as_dispatcher("twice", _twice)
    alive = weakref.ref(d)
    assert cg.value("_a", "twice", d, "x", _probes((x,)), _probe("twice", d, (x,)))
    del d
    gc.collect()
    assert alive() is not None
    d3 = _as_dispatcher("thrice", _thrice)
    assert cg.value("_b", "thrice", d3, "x", _probes((x,)), _probe("thrice", d3, (x,)))
    src = "\n".join(cg.lines)
    assert "twice__into" in src and "thrice__into" in src


@pytest.mark.parametrize("kind", ["gd", "lsd"])
def test_second_order_filter_runs_the_general_stage_solve(kind):
    """A second-order filter (r = 2) takes the stage solve's general filter blocks (first-order filters have their
    own scalar path): the compiled run agrees with scipy at tight tolerances on the circuit."""
    import powerbalance as pb
    from powerbalance.estimators import LSDEstimator

    reg = pb.PBEP(circuit.power_balance, filter=([100.0], [1.0, 20.0, 100.0]))
    assert reg.filter.order == 2
    if kind == "gd":
        est = pb.GDEstimator(G=circuit.G, T=[[1, 0, 0], [0, 0, 1]], P=np.eye(2), gamma_g=100.0, gamma=50.0,
                             theta_g0=np.zeros(3), theta0=[0.5, 0.5])
    else:
        est = LSDEstimator(G=circuit.G, T=[[1, 0, 0], [0, 0, 1]], P=np.eye(2), f0=1.0, gamma=50.0, theta0=[0.5, 0.5])
    ctrl = CertaintyEquivalentController(circuit.beta, m=1, x_star=circuit.X_STAR)
    common = dict(theta=circuit.THETA, x0=[0, 0], t_final=20.0, sources=[15.0], stall=None)
    a = pb.simulate(circuit.plant, reg, est, ctrl, engine="fast", **common)
    b = pb.simulate(circuit.plant, reg, est, ctrl, engine="scipy", rtol=1e-11, atol=1e-12, **common)
    assert a.settings["engine"] == "fast" and a.status == 0
    assert np.abs(a.theta_hat - b.theta_hat).max() < 5e-6
    assert np.abs(a.x - b.x).max() < 1e-4
