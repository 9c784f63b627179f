"""LS+D, DREM and normalised G+D against closed forms; shared second stage, projection, compiled-step protocol."""

import numpy as np
import pytest
from numba import njit
from scipy.integrate import quad, solve_ivp

import powerbalance as pb
from powerbalance.estimators import Box, ConvexSet, DREMEstimator, LSDEstimator, NormalizedGDEstimator
from powerbalance.examples import circuit


@njit(cache=True)
def G_id1(th):
    return np.array([th[0]])


@njit(cache=True)
def G_mix2(th):
    return np.array([th[0], th[0] + th[1]])


@njit(cache=True)
def G_circuit(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def G_circuit_py(th):
    return np.array([th[0], th[0] ** 2, th[1]])


T_CIRCUIT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
THETA = np.array([1.0, 1.5])

# ---------------------------------------------------------------- scalar regressor excited only on [0, 1]
W, TH_STAR, TH0, GAMMA = 1.3, 2.0, 0.5, 4.0


def scalar(kind, **kw):
    common = dict(G=G_id1, T=[[1.0]], P=[[1.0]], gamma=GAMMA, theta0=[TH0])
    if kind == "lsd":
        return LSDEstimator(f0=kw.pop("f0", 50.0), beta=kw.pop("beta", 0.0), **common, **kw)
    if kind == "drem":
        return DREMEstimator(a=kw.pop("a", 0.7), mu=kw.pop("mu", 0.5), **common, **kw)
    return NormalizedGDEstimator(gamma_g=kw.pop("gamma_g", 3.0), mu=kw.pop("mu", 0.5), theta_g0=[0.0], **common, **kw)


def delta_closed_form(kind, t, beta=0.0):
    """Delta(t) for omega = W on [0, 1), 0 afterwards (defaults of ``scalar``)."""
    s = min(t, 1.0)
    if kind == "lsd":
        f0 = 50.0
        if beta == 0.0:
            m = W * W * s
            return f0 * m / (1.0 + f0 * m)
        e = np.expm1(beta * s)
        return W * W * f0 * e / (W * W * f0 * e + beta)          # M / psi is frozen once omega = 0
    if kind == "drem":
        a, mu = 0.7, 0.5
        wn2 = W * W / (1.0 + mu * W * W)
        Om_e = wn2 * (1.0 - np.exp(-a * s)) / a * np.exp(-a * max(t - 1.0, 0.0))
        return a * Om_e                                            # s = p a, p = 1
    k = 3.0 * W * W / (1.0 + 0.5 * W * W)
    return 1.0 - np.exp(-k * s)


def theta_closed_form(kind, t, beta=0.0):
    """theta_hat' = -gamma Delta^2 (theta_hat - theta): theta_hat = theta + e0 exp(-gamma int Delta^2)."""
    integral = quad(lambda s: delta_closed_form(kind, s, beta) ** 2, 0.0, t, points=[1.0], epsabs=1e-14,
                    epsrel=1e-13, limit=200)[0]
    return TH_STAR + (TH0 - TH_STAR) * np.exp(-GAMMA * integral)


def omega_of(t):
    return W if t < 1.0 else 0.0


CASES = [("lsd", {}), ("lsd", dict(beta=0.8)), ("drem", {}), ("ngd", {})]
IDS = ["lsd", "lsd-forgetting", "drem", "ngd"]


@pytest.mark.parametrize("kind, kw", CASES, ids=IDS)
def test_scalar_continuous_face_matches_closed_form(kind, kw):
    est = scalar(kind, **kw)
    beta = kw.get("beta", 0.0)
    y = lambda t: np.array([omega_of(t) * TH_STAR])  # noqa: E731
    sol1 = solve_ivp(lambda t, s: est.rhs(s, y(t), np.array([[W]])), (0, 1.0), est.state, method="Radau",
                     rtol=1e-12, atol=1e-14)
    sol2 = solve_ivp(lambda t, s: est.rhs(s, np.zeros(1), np.zeros((1, 1))), (1.0, 3.0), sol1.y[:, -1],
                     method="Radau", rtol=1e-12, atol=1e-14, dense_output=True)
    for t in (1.0, 2.0, 3.0):
        s = sol2.sol(t)
        assert est.delta_of(s) == pytest.approx(delta_closed_form(kind, t, beta), rel=1e-8, abs=1e-12)
        assert s[-1] == pytest.approx(theta_closed_form(kind, t, beta), rel=1e-8)


@pytest.mark.parametrize("kind, kw", CASES, ids=IDS)
@pytest.mark.parametrize("dt", [1e-3, 0.1, 0.5])
def test_scalar_sampled_first_stage_exact_at_any_dt(kind, kw, dt):
    est = scalar(kind, **kw)
    n = int(round(3.0 / dt))
    for k in range(n):
        om = omega_of(k * dt)
        est.update(om * TH_STAR, [om], dt)
        t = (k + 1) * dt
        assert est.delta == pytest.approx(delta_closed_form(kind, t, kw.get("beta", 0.0)), rel=1e-12, abs=1e-15)
        assert est.calY[0] == pytest.approx(est.delta * TH_STAR, rel=1e-12, abs=1e-15)  # mixing identity


@pytest.mark.parametrize("kind, kw", CASES, ids=IDS)
def test_scalar_sampled_converges_first_order_to_closed_form(kind, kw):
    ref = theta_closed_form(kind, 3.0, kw.get("beta", 0.0))
    errs = []
    for n in (300, 600, 1200):
        est = scalar(kind, **kw)
        dt = 3.0 / n
        for k in range(n):
            om = omega_of(k * dt)
            est.update(om * TH_STAR, [om], dt)
        errs.append(abs(est.theta_hat[0] - ref))
    assert errs[-1] < 2e-3
    assert 1.7 < errs[0] / errs[1] < 2.3 and 1.7 < errs[1] / errs[2] < 2.3


# ---------------------------------------------------------------- two directions excited one after the other
def two_dir(kind):
    common = dict(G=G_mix2, T=np.eye(2), P=np.eye(2), gamma=5.0, theta0=np.array([0.3, -0.2]))
    if kind == "lsd":
        return LSDEstimator(f0=100.0, **common)
    if kind == "drem":
        return DREMEstimator(a=0.0, mu=1.0, **common)
    return NormalizedGDEstimator(gamma_g=20.0, mu=1.0, theta_g0=np.zeros(2), **common)


DELTA_AFTER_BOTH = {"lsd": (100.0 / 101.0) ** 2,            # prod f0 lambda / (1 + f0 lambda), lambda = 1
                    "drem": (2.0 * 0.5) ** 2,                # det(p Omega_e), Omega_e = diag(1/2, 1/2)
                    "ngd": (1.0 - np.exp(-10.0)) ** 2}       # (1 - exp(-gamma_g / (1 + mu)))^2


@pytest.mark.parametrize("kind", ["lsd", "drem", "ngd"])
def test_two_directions_excited_one_after_the_other(kind):
    """Delta = 0 until both directions are excited: theta_hat does not move, then converges without excitation."""
    est = two_dir(kind)
    th_star = np.array([1.0, 2.0])
    Gs = G_mix2(th_star)
    dt = 0.01
    for _ in range(100):  # direction e1 only, for 1 s
        est.update(Gs[0], [1.0, 0.0], dt)
        assert abs(est.delta) < 1e-14
        np.testing.assert_allclose(est.theta_hat, [0.3, -0.2], rtol=0, atol=1e-14)
    for _ in range(100):  # then e2
        est.update(Gs[1], [0.0, 1.0], dt)
    assert est.delta == pytest.approx(DELTA_AFTER_BOTH[kind], rel=1e-12)
    for _ in range(3000):  # no more excitation: the mixing keeps converging
        est.update(0.0, [0.0, 0.0], dt)
    assert est.delta == pytest.approx(DELTA_AFTER_BOTH[kind], rel=1e-12)
    np.testing.assert_allclose(est.theta_hat, th_star, atol=1e-8)


# ---------------------------------------------------------------- LS+D: derived representation and properties
def om_of(t):
    return np.array([1.0 + 0.5 * np.sin(t), np.cos(3 * t), 0.2 + t])


@pytest.mark.parametrize("beta", [0.0, 0.7])
def test_lsd_representation_matches_direct_least_squares(beta):
    """(M, N, psi) reproduce F, theta_g, Phi of F' = beta F - F Om Om^T F, theta_g' = F Om (Y - Om^T theta_g), Phi' = -F Om Om^T Phi."""
    f0, p = 5.0, 3
    tg0 = np.array([0.3, -1.0, 2.0])
    Gt = G_circuit(THETA)
    est = LSDEstimator(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), f0=f0, beta=beta, gamma=5.0, theta0=[0.5, 0.5],
                       theta_g0=tg0)

    def direct(t, s):
        F, tg, Phi = s[:9].reshape(3, 3), s[9:12], s[12:].reshape(3, 3)
        om = om_of(t)
        dF = beta * F - F @ np.outer(om, om) @ F
        return np.concatenate([dF.ravel(), F @ om * (om @ Gt - om @ tg), (-F @ np.outer(om, om) @ Phi).ravel()])

    s0 = np.concatenate([(f0 * np.eye(p)).ravel(), tg0, np.eye(p).ravel()])
    ref = solve_ivp(direct, (0, 2.0), s0, method="Radau", rtol=1e-12, atol=1e-14).y[:, -1]
    sol = solve_ivp(lambda t, s: est.rhs(s, np.array([om_of(t) @ Gt]), om_of(t)[:, None]), (0, 2.0), est.state,
                    method="Radau", rtol=1e-12, atol=1e-14)
    est.state = sol.y[:, -1]
    F, tg, Phi = ref[:9].reshape(3, 3), ref[9:12], ref[12:].reshape(3, 3)
    np.testing.assert_allclose(est.F, F, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(est.theta_g, tg, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(est.Phi, Phi, rtol=1e-7, atol=1e-9)
    assert est.delta == pytest.approx(np.linalg.det(np.eye(3) - Phi), rel=1e-7)
    adj = np.linalg.det(np.eye(3) - Phi) * np.linalg.inv(np.eye(3) - Phi)
    np.testing.assert_allclose(est.calY, adj @ (tg - Phi @ tg0), rtol=1e-6, atol=1e-9)
    if beta == 0.0:  # NOTES: Phi = (I + f0 int Om Om^T)^-1 without forgetting
        Mint = solve_ivp(lambda t, m: np.outer(om_of(t), om_of(t)).ravel(), (0, 2.0), np.zeros(9), rtol=1e-12,
                         atol=1e-14).y[:, -1].reshape(3, 3)
        np.testing.assert_allclose(est.Phi, np.linalg.inv(np.eye(3) + f0 * Mint), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("dt", [1e-5, 1e-2, 1.0, 10.0])
def test_lsd_mixing_identity_delta_bounded_and_monotone(rng, dt):
    est = LSDEstimator(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), f0=1e4, gamma=50.0, theta0=[0.5, 0.5])
    Gt = G_circuit(THETA)
    d_prev = 0.0
    for _ in range(200):
        om = rng.normal(size=3) * rng.choice([0.0, 1e-3, 1.0, 225.0])
        est.update(float(om @ Gt), om, dt)
        d = est.delta
        assert 0.0 <= d <= 1.0
        # non-decreasing, up to the factor a rounding-level eigenvalue of M (eps ||M||) contributes
        assert d >= d_prev * (1 - 1e-12) - 4 * np.finfo(float).eps * est.f0 * np.linalg.norm(est.information, 2)
        d_prev = d
        # accuracy floor of the mixing: rounding of M in a barely excited direction, divided by psi = 1/f0
        floor = 1e-13 * est.f0 * np.linalg.norm(est.information, 2) * np.abs(Gt).max()
        np.testing.assert_allclose(est.calY, d * Gt, rtol=1e-9, atol=floor + 1e-12)
        assert np.all(np.isfinite(est.theta_hat))


def test_lsd_forgetting_never_winds_up():
    """Long forgetting without excitation: F -> inf, but Delta and theta_hat stay finite and frozen."""
    est = LSDEstimator(G=G_id1, T=[[1.0]], P=[[1.0]], f0=10.0, beta=5.0, gamma=1.0, theta0=[0.0])
    for _ in range(50):
        est.update(2.0, [1.0], 0.01)
    d, th = est.delta, est.theta_hat
    for _ in range(100):
        est.update(0.0, [0.0], 10.0)   # e^{-5000}: psi and M underflow to 0
    assert np.isfinite(est.delta) and np.all(np.isfinite(est.theta_hat))
    assert est.delta in (0.0, pytest.approx(d))
    assert abs(est.theta_hat[0] - 2.0) <= abs(th[0] - 2.0)


# ---------------------------------------------------------------- every mixing estimator on the circuit's G
def make(kind, G=G_circuit, **kw):
    common = dict(G=G, T=T_CIRCUIT, P=np.eye(2), gamma=kw.pop("gamma", 5.0), theta0=np.array([0.5, 0.5]))
    common.update(kw)
    if kind == "gd":
        return pb.GDEstimator(gamma_g=10.0, theta_g0=np.zeros(3), **common)
    if kind == "lsd":
        return LSDEstimator(f0=100.0, **common)
    if kind == "lsd-forgetting":
        return LSDEstimator(f0=100.0, beta=0.5, **common)
    if kind == "drem":
        return DREMEstimator(a=0.5, **common)
    return NormalizedGDEstimator(gamma_g=10.0, mu=0.3, theta_g0=np.zeros(3), **common)


KINDS = ["gd", "lsd", "lsd-forgetting", "drem", "ngd"]


@pytest.mark.parametrize("kind", KINDS)
def test_step_equals_batch(rng, kind):
    t = np.cumsum(rng.uniform(1e-3, 2e-2, size=300))
    t -= t[0]
    Om = rng.normal(size=(300, 3))
    Y = Om @ G_circuit(THETA)
    a = make(kind)
    out = [a.theta_hat]
    for k in range(1, 300):
        out.append(a.update(Y[k - 1], Om[k - 1], t[k] - t[k - 1]))
    b = make(kind).batch(t, Y, Om)
    assert np.array_equal(np.array(out), b.estimate)
    assert b.delta.shape == (300,)


@pytest.mark.parametrize("kind", KINDS)
def test_sampled_approaches_continuous_as_dt_shrinks(kind):
    Gt = G_circuit(THETA)
    est = make(kind)
    sol = solve_ivp(lambda t, s: est.rhs(s, np.array([om_of(t) @ Gt]), om_of(t)[:, None]), (0, 1.0), est.state,
                    method="Radau", rtol=1e-12, atol=1e-13)
    ref = sol.y[-2:, -1]
    errs = []
    for n in (200, 400, 800):
        e = make(kind)
        h = 1.0 / n
        for k in range(n):
            om = om_of((k + 0.5) * h)
            e.update(float(om @ Gt), om, h)
        errs.append(np.abs(e.theta_hat - ref).max())
    assert errs[-1] < 1e-3
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] / errs[2] > 1.5  # first order


@pytest.mark.parametrize("kind", KINDS)
def test_numba_and_python_backends_agree(rng, kind):
    a, b = make(kind, G=G_circuit), make(kind, G=G_circuit_py)
    b.compile_G = False                  # keep the Python face (a plain G is compiled at the first update)
    assert (a.backend, b.backend) == ("numba", "python")
    for _ in range(300):
        om = rng.normal(size=3)
        y = float(om @ G_circuit(THETA))
        a.update(y, om, 0.01)
        b.update(y, om, 0.01)
    np.testing.assert_allclose(a.theta_hat, b.theta_hat, rtol=1e-12, atol=1e-12)
    if kind == "gd":
        np.testing.assert_allclose(a.theta_hat, THETA, atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_vector_y_regression(rng, kind):
    """omega (p, m) with m = 2: the mixing identity holds and the estimate converges."""
    est = make(kind, gamma=20.0)
    Gt = G_circuit(THETA)
    for _ in range(2000):
        Om = rng.normal(size=(3, 2))
        est.update(Om.T @ Gt, Om, 0.01)
    np.testing.assert_allclose(est.calY, est.delta * Gt, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(est.theta_hat, THETA, atol=1e-6)


# ---------------------------------------------------------------- compiled-step protocol
@pytest.mark.parametrize("kind", KINDS + ["gradient", "lsd-box"])
def test_compiled_step_protocol_equals_update(rng, kind):
    if kind == "gradient":
        est, ref = pb.GradientEstimator(gamma=3.0, theta0=np.zeros(3)), pb.GradientEstimator(gamma=3.0,
                                                                                              theta0=np.zeros(3))
    elif kind == "lsd-box":
        est, ref = (make("lsd", projection=Box([0.2, 0.2], [3.0, 3.0])) for _ in range(2))
    else:
        est, ref = make(kind), make(kind)
    kernel, params, aux = est.compiled_step()
    assert params.dtype == np.float64 and aux.dtype == np.float64 and params.ndim == aux.ndim == 1
    work = est.state
    for _ in range(50):
        om = rng.normal(size=(3, 1))
        y = om[:, 0] @ G_circuit(THETA) * np.ones(1)
        assert kernel(work, params, y, om, 0.02, aux) == 0
        ref.update(y, om, 0.02)
    assert np.array_equal(work, ref.state)
    assert np.array_equal(ref.output(work), ref.theta_hat)
    if kind != "gradient":
        assert aux[0] == ref.delta and np.allclose(aux[1:], ref.calY, rtol=1e-14, atol=0)
    assert kernel(work, params, np.array([np.nan]), om, 0.02, aux) == 1


def test_compiled_step_refuses_python_G():
    with pytest.raises(TypeError, match="compiled_step: LSDEstimator needs G"):
        make("lsd", G=G_circuit_py).compiled_step()


# ---------------------------------------------------------------- projection
def test_box_projection_is_the_metric_projection(rng):
    from scipy.optimize import minimize

    box = Box([0.0, -1.0, 0.5], [1.0, 1.0, np.inf])
    for _ in range(20):
        A = rng.normal(size=(3, 3))
        W = A @ A.T + 0.1 * np.eye(3)
        z = rng.normal(size=3) * 2
        got = box.project(z, W)
        ref = minimize(lambda th: (th - z) @ W @ (th - z), np.clip(z, box.lower, box.upper), jac=lambda th: 2 * W @ (th - z),
                       bounds=list(zip(box.lower, box.upper)), method="L-BFGS-B", options=dict(ftol=1e-15, gtol=1e-12)).x
        assert (got - z) @ W @ (got - z) <= (ref - z) @ W @ (ref - z) + 1e-10
        assert box.contains(got)


def test_box_tangent_removes_only_outward_components():
    box = Box([0.0, 0.0], [1.0, 1.0])
    W = np.eye(2)
    np.testing.assert_array_equal(box.tangent([0.0, 0.5], [-1.0, 2.0], W), [0.0, 2.0])
    np.testing.assert_array_equal(box.tangent([0.0, 0.5], [1.0, 2.0], W), [1.0, 2.0])
    np.testing.assert_array_equal(box.tangent([1.0, 1.0], [3.0, 2.0], W), [0.0, 0.0])
    np.testing.assert_array_equal(box.tangent([0.5, 0.5], [3.0, -2.0], W), [3.0, -2.0])
    np.testing.assert_allclose(box.tangent([0.005, 0.5], [-1.0, 0.0], W), [-0.5, 0.0])  # half-way in the 1% layer
    P = np.array([[1.0, 0.5], [0.5, 1.0]])  # removal along the P^-1-metric normal P e_1 / P_11
    np.testing.assert_allclose(box.tangent([0.0, 0.5], [-1.0, 0.0], np.linalg.inv(P)), [0.0, 0.5])


@njit(cache=True)
def G_lin2(th):
    return np.array([th[0], th[1]])


P_TILTED = np.array([[1.0, 0.9], [0.9, 1.0]])


def projected(kind, projection):
    common = dict(G=G_lin2, T=np.eye(2), P=P_TILTED, gamma=20.0, theta0=np.array([0.05, 3.0]), projection=projection)
    if kind == "gd":
        return pb.GDEstimator(gamma_g=50.0, theta_g0=np.zeros(2), **common)
    return LSDEstimator(f0=100.0, **common)


@pytest.mark.parametrize("kind", ["gd", "lsd"])
def test_projection_keeps_estimate_in_box_and_converges(kind):
    """With P tilted the unprojected estimate leaves theta1 > 0; projected it stays and converges, V non-increasing."""
    th_star = np.array([1.0, 1.0])
    box = Box([0.02, 0.02], [10.0, 10.0])
    free, proj = projected(kind, None), projected(kind, box)
    V = lambda e: 0.5 * e @ e  # noqa: E731  (A4 in the P-form: the Euclidean V decreases, see .projection)
    mins = [np.inf, np.inf]
    v_prev = V(proj.theta_hat - th_star)
    for k in range(1500):
        om = np.array([1.0, 0.0]) if k % 2 else np.array([0.3, 1.0])
        for i, e in enumerate((free, proj)):
            e.update(float(om @ th_star), om, 0.01)
            mins[i] = min(mins[i], e.theta_hat[0])
        v = V(proj.theta_hat - th_star)
        assert v <= v_prev * (1 + 1e-12) + 1e-300
        v_prev = v
        assert box.contains(proj.theta_hat)
    assert mins[0] < 0.0            # the unprojected estimate crosses theta1 = 0 (beta undefined there)
    assert mins[1] >= 0.02
    np.testing.assert_allclose(proj.theta_hat, th_star, atol=1e-6)


M_ROT = np.array([[3.0, 4.0], [-4.0, -1.0]])
P_CERT = np.array([[1.154, 0.615], [0.615, 1.462]])


@njit(cache=True)
def G_rot(th):
    return np.array([3.0 * th[0] + 4.0 * th[1], -4.0 * th[0] - th[1]])


def test_projection_metric_nondiagonal_P():
    """Issue 10's reproduction: A4 holds in the P-form (P from check_monotone) but T G is not monotone without P.

    G(theta) = M theta, T = I: (a-b)^T P M (a-b) >= rho |a-b|^2 with this P, while M itself is
    indefinite. Projected in the P^-1 metric the estimate stuck at the corner (0.5, 10); in the
    Euclidean metric it converges to the truth, like the unprojected run.
    """
    from powerbalance.symbolic import check_monotone

    assert np.linalg.eigvalsh(0.5 * (P_CERT @ M_ROT + (P_CERT @ M_ROT).T))[0] > 0
    assert np.linalg.eigvalsh(0.5 * (M_ROT + M_ROT.T))[0] < 0
    cert = check_monotone(G_rot, [(-10.0, 10.0), (-10.0, 10.0)], T=np.eye(2), P=P_CERT)
    assert cert.ok
    th_star = np.array([1.0, 1.0])
    box = Box([0.5, -10.0], [10.0, 10.0])
    runs = {}
    for label, K in (("free", None), ("box", box)):
        est = LSDEstimator(G=G_rot, T=np.eye(2), P=P_CERT, gamma=5.0, f0=100.0, theta0=np.array([3.0, 5.0]),
                           projection=K)
        norms = []
        for k in range(4000):
            om = np.array([1.0, 0.2 * np.sin(0.01 * k)]) if k % 2 else np.array([0.3, 1.0])
            est.update(float(om @ G_rot(th_star)), om, 0.01)
            norms.append(np.linalg.norm(est.theta_hat - th_star))
            if K is not None:
                assert K.contains(est.theta_hat)
        runs[label] = (est.theta_hat.copy(), np.array(norms))
    np.testing.assert_allclose(runs["free"][0], th_star, atol=1e-6)
    np.testing.assert_allclose(runs["box"][0], th_star, atol=1e-6)
    assert np.all(np.diff(runs["box"][1]) <= 1e-12)      # |e| never increases (V = |e|^2 / 2)


def test_projection_metric_nondiagonal_P_continuous_face():
    th_star = np.array([1.0, 1.0])
    est = LSDEstimator(G=G_rot, T=np.eye(2), P=P_CERT, gamma=5.0, f0=100.0, theta0=np.array([3.0, 5.0]),
                       projection=Box([0.5, -10.0], [10.0, 10.0]))
    om = lambda t: np.array([1.0 + np.sin(5 * t), np.cos(3 * t)])  # noqa: E731
    sol = solve_ivp(lambda t, s: est.rhs(s, np.array([om(t) @ G_rot(th_star)]), om(t)[:, None]), (0, 20.0),
                    est.state, method="LSODA", rtol=1e-10, atol=1e-12, max_step=0.01)
    th = sol.y[-2:]
    assert th[0].min() > 0.5 - 1e-6
    np.testing.assert_allclose(th[:, -1], th_star, atol=1e-4)


def test_projection_continuous_face_stays_in_box():
    th_star = np.array([1.0, 1.0])
    est = projected("lsd", Box([0.02, 0.02], [10.0, 10.0]))
    om = lambda t: np.array([1.0 + np.sin(5 * t), np.cos(5 * t)])  # noqa: E731
    sol = solve_ivp(lambda t, s: est.rhs(s, np.array([om(t) @ th_star]), om(t)[:, None]), (0, 15.0), est.state,
                    method="LSODA", rtol=1e-10, atol=1e-12, max_step=0.01)
    th = sol.y[-2:]
    assert th[0].min() > 0.02 - 1e-6
    np.testing.assert_allclose(th[:, -1], th_star, atol=1e-5)


class Disk(ConvexSet):
    """User hook: the Euclidean disk of radius r around c (projection in the metric W by bisection on the multiplier)."""

    q = 2

    def __init__(self, c, r):
        self.c, self.r = np.asarray(c, float), float(r)

    def contains(self, theta):
        return bool(np.linalg.norm(np.asarray(theta) - self.c) <= self.r * (1 + 1e-12))

    def project(self, z, W):
        if self.contains(z):
            return np.array(z, float)
        lo, hi = 0.0, 1e8
        for _ in range(200):
            m = 0.5 * (lo + hi)
            th = np.linalg.solve(W + m * np.eye(2), W @ z + m * self.c)
            lo, hi = (m, hi) if np.linalg.norm(th - self.c) > self.r else (lo, m)
        return np.linalg.solve(W + hi * np.eye(2), W @ z + hi * self.c)


@pytest.mark.parametrize("kind", KINDS)
def test_plain_python_G_is_compiled_at_the_first_update(rng, kind):
    a, b = make(kind, G=G_circuit), make(kind, G=G_circuit_py)
    assert b.backend == "python"
    for _ in range(50):
        om = rng.normal(size=3)
        y = float(om @ G_circuit(THETA))
        a.update(y, om, 0.01)
        b.update(y, om, 0.01)
    assert b.backend == "numba"
    np.testing.assert_allclose(a.theta_hat, b.theta_hat, rtol=1e-12, atol=1e-12)


def test_uncompilable_G_warns_and_runs_from_python():
    from powerbalance.estimators.mixing import CompileFallbackWarning

    from types import SimpleNamespace

    cfg = SimpleNamespace(k=1.0)            # a Python object numba cannot type

    def G_py(th):
        return np.array([cfg.k * th[0], th[0], th[1]])

    est = LSDEstimator(G=G_py, T=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], P=np.eye(2), f0=1e3, gamma=5.0,
                       theta0=[0.5, 0.5])
    with pytest.warns(CompileFallbackWarning, match="G could not be compiled by numba"):
        est.update(1.0, np.array([1.0, 0.5, 0.2]), 0.01)
    assert est.backend == "python"
    est.update(1.0, np.array([1.0, 0.5, 0.2]), 0.01)          # warned once
    assert np.all(np.isfinite(est.theta_hat))


def test_convex_set_hook_runs_from_python_and_converges():
    th_star = np.array([1.0, 1.0])
    est = LSDEstimator(G=G_lin2, T=np.eye(2), P=P_TILTED, f0=100.0, gamma=20.0, theta0=np.array([0.3, 2.5]),
                       projection=Disk([1.0, 1.5], 1.3))
    assert est.backend == "python"
    for k in range(1500):
        om = np.array([1.0, 0.0]) if k % 2 else np.array([0.3, 1.0])
        est.update(float(om @ th_star), om, 0.01)
        assert est.projection.contains(est.theta_hat)
    np.testing.assert_allclose(est.theta_hat, th_star, atol=1e-6)


# ---------------------------------------------------------------- bad input
def lsd(**kw):
    args = dict(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), f0=1e4, gamma=50.0, theta0=np.ones(2))
    args.update(kw)
    return LSDEstimator(**args)


def drem(**kw):
    args = dict(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), a=1.0, gamma=50.0, theta0=np.ones(2))
    args.update(kw)
    return DREMEstimator(**args)


def ngd(**kw):
    args = dict(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), gamma_g=100.0, mu=1.0, gamma=50.0, theta0=np.ones(2),
                theta_g0=np.zeros(3))
    args.update(kw)
    return NormalizedGDEstimator(**args)


CONSTRUCTION_CASES = [
    ("lsd zero f0", lambda: lsd(f0=0.0), ValueError, r"f0: expected a positive scalar"),
    ("lsd negative beta", lambda: lsd(beta=-1.0), ValueError, r"beta: expected a non-negative scalar"),
    ("lsd theta_g0 wrong length", lambda: lsd(theta_g0=np.zeros(2)), ValueError, r"theta_g0, G: .*theta_g0 of shape \(3,\)"),
    ("lsd unknown keyword", lambda: lsd(gamma_g=1.0), TypeError, r"LSDEstimator: unexpected keyword argument\(s\): gamma_g"),
    ("lsd P not positive definite", lambda: lsd(P=-np.eye(2)), ValueError, r"P: .*positive definite"),
    ("lsd p < q", lambda: lsd(G=lambda th: np.ones(1), T=np.ones((2, 1))), ValueError, r"G: A3 needs p >= q = 2"),
    ("drem negative a", lambda: drem(a=-0.1), ValueError, r"a: expected a non-negative scalar"),
    ("drem zero scale", lambda: drem(scale=0.0), ValueError, r"scale: expected a positive scalar"),
    ("drem negative mu", lambda: drem(mu=-1.0), ValueError, r"mu: expected a non-negative scalar"),
    ("drem G not callable", lambda: drem(G=3.0), TypeError, r"G: expected a callable"),
    ("drem T wrong size", lambda: drem(T=np.eye(2)), ValueError, r"T: expected a matrix of shape \(2, 3\)"),
    ("ngd negative mu", lambda: ngd(mu=-1.0), ValueError, r"mu: expected a non-negative scalar"),
    ("ngd NaN gamma_g", lambda: ngd(gamma_g=np.nan), ValueError, r"gamma_g: expected finite"),
    ("ngd missing mu", lambda: NormalizedGDEstimator(G=G_circuit, T=T_CIRCUIT, P=np.eye(2), gamma_g=1.0, gamma=1.0,
                                                    theta0=np.ones(2), theta_g0=np.zeros(3)), TypeError, r"mu"),
    ("box lower >= upper", lambda: Box([1.0], [0.5]), ValueError, r"lower < upper"),
    ("box NaN", lambda: Box([np.nan], [1.0]), ValueError, r"NaN"),
    ("projection wrong dimension", lambda: lsd(projection=Box([0.0], [2.0])), ValueError, r"projection: expected a set in R\^2"),
    ("projection wrong type", lambda: lsd(projection="box"), TypeError, r"projection: expected None, a Box"),
    ("theta0 outside the box", lambda: lsd(projection=([0.0, 0.0], [0.5, 2.0])), ValueError,
     r"theta0: expected a point of the projection set"),
]


@pytest.mark.parametrize("case, build, exc, match", CONSTRUCTION_CASES, ids=[c[0] for c in CONSTRUCTION_CASES])
def test_construction_rejects(case, build, exc, match):
    with pytest.raises(exc, match=match):
        build()


UPDATE_CASES = [
    ("NaN in y", (np.nan, np.ones(3), 0.01), ValueError, r"y: expected finite"),
    ("inf in omega", (1.0, [1.0, np.inf, 0.0], 0.01), ValueError, r"omega: expected finite"),
    ("omega wrong length", (1.0, np.ones(4), 0.01), ValueError, r"omega: expected shape \(3,\)"),
    ("dt zero", (1.0, np.ones(3), 0.0), ValueError, r"dt: expected a finite step length > 0"),
    ("dt string", (1.0, np.ones(3), "0.1"), TypeError, r"dt: expected a positive float, got str"),
]


@pytest.mark.parametrize("case, args, exc, match", UPDATE_CASES, ids=[c[0] for c in UPDATE_CASES])
@pytest.mark.parametrize("build", [lsd, drem, ngd], ids=["lsd", "drem", "ngd"])
def test_update_rejects_and_keeps_state(build, case, args, exc, match):
    est = build()
    est.update(1.0, [1.0, 0.5, 0.2], 0.01)
    before = est.state
    with pytest.raises(exc, match=match):
        est.update(*args)
    assert np.array_equal(est.state, before)


@pytest.mark.parametrize("build", [lsd, drem, ngd], ids=["lsd", "drem", "ngd"])
def test_non_finite_G_raises_and_keeps_state(build):
    def G_bad(th):
        return np.array([th[0], np.nan if th[0] > 0.6 else th[0] ** 2, th[1]])

    est = build(G=G_bad, theta0=np.array([0.5, 0.5]), gamma=50.0)
    Gt = G_circuit(THETA)
    with pytest.raises((FloatingPointError, ValueError)):
        for _ in range(3000):
            for om in np.eye(3):
                est.update(float(om @ Gt), om, 0.01)
    assert np.all(np.isfinite(est.state))


# ---------------------------------------------------------------- examples accept every estimator by name
@pytest.mark.parametrize("name", ["lsd", "drem", "ngd", "default"])
def test_circuit_examples_by_name(name):
    r = circuit.simulate(name, t_final=20.0, n_points=201)
    assert r.success and np.all(np.isfinite(r.theta_hat))
    assert r.settings["estimator"] == ("lsd" if name == "default" else name)
    np.testing.assert_allclose(r.theta_hat[-1], circuit.THETA, atol=1e-4)
    if name == "default":
        assert r.settings["estimator_requested"] == "default"


def test_example_rejects_theta_g0_for_drem_and_bad_names():
    with pytest.raises(ValueError, match=r"theta_g0: the DREM estimator has no theta_g0"):
        circuit.simulate("drem", theta_g0=np.zeros(3))
    with pytest.raises(ValueError, match=r"estimator: expected one of"):
        circuit.simulate("rls")


def test_sampled_second_stage_is_first_order_in_dt():
    """The exponential-Euler second stage is exact only for frozen Delta, calY: with (y, omega) held it is O(dt)."""
    G1 = lambda th: np.array([th[0]])  # noqa: E731
    make = lambda: pb.GDEstimator(G=G1, T=np.eye(1), P=np.eye(1), gamma_g=1.0, gamma=5.0,  # noqa: E731
                                  theta_g0=np.zeros(1), theta0=np.zeros(1))
    om, y = np.array([1.0]), 2.0
    ref = make()
    sol = solve_ivp(lambda t, s: ref.rhs(s, np.array([y]), om[:, None]), (0, 1.0), ref.state, method="Radau",
                    rtol=1e-12, atol=1e-14)
    th_ref = ref.output(sol.y[:, -1])[0]
    errs = []
    for dt in (0.1, 0.01):
        est = make()
        for _ in range(int(round(1.0 / dt))):
            est.update(y, om, dt)
        errs.append(abs(est.theta_hat[0] - th_ref))
    assert 7.0 < errs[0] / errs[1] < 13.0          # first order
    assert 5e-3 < errs[1] < 1.5e-2                 # the README's figure (8.6e-3 at dt = 0.01)
