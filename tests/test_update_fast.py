"""The compiled entry of ``update`` (issue 11): same numbers as the exact step, same errors, same state handling."""

import copy
import warnings

import numpy as np
import pytest
import scipy.linalg
from numba import njit

import powerbalance as pb
from powerbalance.estimators import Box, DREMEstimator, LSDEstimator, NormalizedGDEstimator
from powerbalance.estimators.mixing import CompileFallbackWarning

T = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
THETA = np.array([1.0, 1.5])
DT = 1e-3


def G_py(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def G_jac_py(th):
    return np.array([[1.0, 0.0], [2.0 * th[0], 0.0], [0.0, 1.0]])


G_nb = njit(G_py)


def gd(G=G_py, **kw):
    args = dict(G=G, T=T, P=np.diag([1.0, 2.0]), gamma_g=50.0, gamma=40.0, theta_g0=np.array([0.1, -0.2, 0.3]),
                theta0=np.array([0.4, 2.0]))
    args.update(kw)
    return pb.GDEstimator(**args)


def ngd(**kw):
    args = dict(G=G_py, T=T, P=np.eye(2), gamma_g=200.0, gamma=40.0, mu=0.1, theta_g0=np.zeros(3),
                theta0=np.array([0.4, 2.0]))
    args.update(kw)
    return NormalizedGDEstimator(**args)


def lsd(**kw):
    args = dict(G=G_py, T=T, P=np.eye(2), beta=0.5, f0=1e3, gamma=5.0, theta0=np.array([0.4, 2.0]))
    args.update(kw)
    return LSDEstimator(**args)


def drem(**kw):
    args = dict(G=G_py, T=T, P=np.eye(2), a=1.0, gamma=5.0, theta0=np.array([0.4, 2.0]))
    args.update(kw)
    return DREMEstimator(**args)


def signals(n, scale=1.0, seed=0):
    """Held samples of a regression ``y = omega^T G(THETA)`` with a slowly turning, noisy ``omega``."""
    rng = np.random.default_rng(seed)
    t = DT * np.arange(n)
    om = scale * np.stack([np.sin(3 * t) + 1.2, np.cos(5 * t), 0.5 + np.sin(11 * t)], axis=1)
    om += 0.05 * scale * rng.normal(size=om.shape)
    return om @ G_py(THETA) + 0.01 * rng.normal(size=n), om


class ReferenceGD:
    """The exact sampled G+D step with numpy and scipy (``expm`` of the augmented matrix)."""

    def __init__(self, est):
        self.PT, self.gamma_g, self.gamma, self.g0 = est.P @ est.T, est.gamma_g, est.gamma, est.theta_g0.copy()
        self.mu = getattr(est, "mu", 0.0)
        self.theta_g, self.Phi, self.theta = self.g0.copy(), np.eye(3), est.theta0.copy()

    def update(self, y, om, dt):
        n2 = om @ om
        h = dt / (1.0 + self.mu * n2)
        if n2 > 0.0:
            c = -np.expm1(-self.gamma_g * h * n2) / n2
            self.theta_g = self.theta_g - c * om * (om @ self.theta_g - y)
            self.Phi = self.Phi - c * np.outer(om, om @ self.Phi)
        A = np.eye(3) - self.Phi
        delta = np.linalg.det(A)
        adj = np.array([[(-1.0) ** (i + j) * np.linalg.det(np.delete(np.delete(A, j, 0), i, 1)) for j in range(3)]
                        for i in range(3)])                        # cofactors: A is singular at the start
        calY = adj @ (self.theta_g - self.Phi @ self.g0)
        F = self.gamma * delta * self.PT @ (calY - delta * G_py(self.theta))
        J = -self.gamma * delta ** 2 * self.PT @ G_jac_py(self.theta)
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2] = dt * J, dt * F
        self.theta = self.theta + scipy.linalg.expm(M)[:2, 2]
        return self.theta.copy()


@pytest.mark.parametrize("build", [gd, ngd], ids=["gd", "ngd"])
def test_update_equals_the_exact_step(build):
    Y, Om = signals(400)
    est = build()
    ref = ReferenceGD(est)
    worst = 0.0
    for y, om in zip(Y, Om):
        got = est.update(y, om, DT)
        worst = max(worst, np.abs(got - ref.update(y, om, DT)).max())
    assert est._entry is not None and est.backend == "numba"        # the fast path ran
    assert worst <= 1e-12
    assert np.abs(est.theta_hat - est.theta0).max() > 1e-3           # and the estimate moved


def _kernel_run(est, Y, Om):
    """The same sequence through the compiled-step protocol (the compiled engine's kernel)."""
    kernel, params, aux = est.compiled_step()
    work = est.initial_state()
    out = []
    for y, om in zip(Y, Om):
        assert kernel(work, params, np.array([y]), om.reshape(-1, 1).copy(), DT, aux) == 0
        out.append(est.output(work).copy())
    return np.array(out)


CASES = {           # gains large enough for the estimate to move and the boxes to bind within 0.3 s
    "gd": lambda: gd(gamma=4e3),
    "gd compiled G, user Jacobian": lambda: gd(G=G_nb, G_jacobian=njit(G_jac_py), gamma=4e3),
    "gd box": lambda: gd(gamma=4e3, projection=([0.0, 0.0], [0.6, 2.5])),
    "gd large gain (expm branch)": lambda: gd(gamma=4e5),
    "ngd": lambda: ngd(gamma=4e3),
    "ngd box": lambda: ngd(gamma=4e3, projection=Box([0.0, 0.0], [0.6, 2.5])),
    "lsd": lambda: lsd(),
    "drem box": lambda: drem(scale=100.0, gamma=500.0, projection=([0.0, 0.0], [0.6, 2.5])),
}


#: the default run keeps one case per entry (G+D, the mixing estimators' buffered entry with a box); the rest
#: (~25 s) run with -m slow
_DEFAULT_CASES = ("gd", "lsd", "drem box")


@pytest.mark.parametrize("name", [n if n in _DEFAULT_CASES else pytest.param(n, marks=pytest.mark.slow)
                                  for n in CASES])
def test_entry_matches_the_compiled_step_kernel(name):
    Y, Om = signals(300, scale=3.0, seed=1)
    est = CASES[name]()
    got = np.array([est.update(y, om, DT) for y, om in zip(Y, Om)])
    assert est._entry is not None
    assert np.abs(got[-1] - est.theta0).max() > 0.1
    if est.projection is not None:
        assert np.any(got[:, 0] == est.projection.upper[0])
    np.testing.assert_array_equal(got, _kernel_run(est, Y, Om))


@pytest.mark.parametrize("build", [gd, ngd, lsd, drem], ids=["gd", "ngd", "lsd", "drem"])
def test_other_argument_forms_give_the_same_numbers(build):
    """Lists, (p, 1) columns, strided and float32 arrays, ints: the general path, the same step."""
    Y, Om = signals(40, seed=2)
    a, b = build(), build()
    big = np.zeros((3, 2))
    for k, (y, om) in enumerate(zip(Y, Om)):
        want = a.update(y, om, DT)
        forms = [(float(y), om.tolist(), DT), (np.array([y]), om.reshape(3, 1), DT),
                 (y, np.ascontiguousarray(np.stack([om, om], 1))[:, 0], DT)]
        big[:, 0] = om
        forms.append((y, big[:, 0], DT))
        if k == 0:
            forms[0] = (float(y), om.tolist(), np.float32(DT))
        args = forms[k % len(forms)]
        got = b.update(*args)
        if k == 0:
            np.testing.assert_allclose(got, want, rtol=1e-6)
            b.state = a.state                        # float32 dt: another step length; start again from a
        else:
            np.testing.assert_array_equal(got, want)
    y, om = 1.0, np.array([1.0, 0.5, 0.2])
    np.testing.assert_allclose(a.update(1, om.astype(np.float32), 1), b.update(y, om, 1.0), rtol=1e-6)


UPDATE_CASES = [
    ("NaN in y", (np.nan, np.ones(3), 0.01), ValueError, r"y: expected finite"),
    ("inf in y", (np.inf, np.ones(3), 0.01), ValueError, r"y: expected finite"),
    ("y too large", (1e200, np.ones(3), 0.01), ValueError, r"y: \|y\|\^2 would overflow"),
    ("NaN in omega", (1.0, np.array([1.0, np.nan, 0.0]), 0.01), ValueError, r"omega: expected finite"),
    ("omega too large", (1.0, np.array([1.0, 1e80, 0.0]), 0.01), ValueError, r"omega: \|omega\|\^2 would overflow"),
    ("omega wrong length", (1.0, np.ones(4), 0.01), ValueError, r"omega: expected shape \(3,\)"),
    ("omega 0-d", (1.0, np.float64(1.0) * np.ones(()), 0.01), ValueError, r"omega: expected shape"),
    ("dt negative", (1.0, np.ones(3), -1e-3), ValueError, r"dt: expected a finite step length > 0"),
    ("dt zero", (1.0, np.ones(3), 0.0), ValueError, r"dt: expected a finite step length > 0"),
    ("dt inf", (1.0, np.ones(3), np.inf), ValueError, r"dt: expected a finite step length > 0"),
    ("dt NaN", (1.0, np.ones(3), np.nan), ValueError, r"dt: expected"),
    ("dt bool", (1.0, np.ones(3), True), TypeError, r"dt: expected a positive float, got bool"),
    ("y bool", (True, np.ones(3), 0.01), TypeError, r"y: expected real numbers, got booleans"),
    ("y string", ("1.0", np.ones(3), 0.01), TypeError, r"y: expected a real number or array, got the string"),
]


@pytest.mark.parametrize("case, args, exc, match", UPDATE_CASES, ids=[c[0] for c in UPDATE_CASES])
@pytest.mark.parametrize("build", [gd, ngd, lsd], ids=["gd", "ngd", "lsd"])
def test_bad_input_on_the_fast_path_raises_naming_the_argument(build, case, args, exc, match):
    est = build()
    est.update(0.3, np.array([1.0, 0.5, 0.2]), 0.01)
    assert est._entry is not None                    # the next call would take the compiled entry
    before = est.state
    with pytest.raises(exc, match=match):
        est.update(*args)
    assert np.array_equal(est.state, before)
    assert np.all(np.isfinite(est.update(0.3, np.array([1.0, 0.5, 0.2]), 0.01)))


def test_non_finite_G_on_the_fast_path_raises_and_keeps_state():
    @njit
    def G_bad(th):
        return np.array([th[0], np.nan if th[0] > 0.45 else th[0] ** 2, th[1]])

    est = gd(G=G_bad, theta0=np.array([0.44, 1.0]))
    Y, Om = signals(3000, seed=3)
    with pytest.raises(FloatingPointError, match="non-finite estimate"):
        for y, om in zip(Y, Om):
            before = est.state
            est.update(y, om, 0.01)
    assert np.array_equal(est.state, before) and np.all(np.isfinite(before))


def test_largest_signals_accepted_by_the_general_path_still_step():
    """Each |omega_i| <= 1e75 passes validation though |omega|^2 > 1e150: the entry declines, the kernel steps."""
    est = gd()
    est.update(0.0, np.ones(3), DT)
    out = est.update(1e74, np.full(3, 0.9e75), DT)
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(est.state))


def test_vector_y_takes_the_kernel_and_agrees_with_python():
    a, b = gd(), gd()
    b.compile_G = False
    rng = np.random.default_rng(4)
    for _ in range(50):
        om = rng.normal(size=(3, 2))
        y = om.T @ G_py(THETA)
        np.testing.assert_allclose(a.update(y, om, 0.01), b.update(y, om, 0.01), rtol=1e-12, atol=1e-14)
    assert (a.backend, b.backend) == ("numba", "python")


def test_returned_estimate_is_a_new_array_and_state_handling():
    est = gd()
    om = np.array([1.0, 0.5, 0.2])
    first = est.update(0.3, om, DT)
    second = est.update(0.3, om, DT)
    assert first is not second and not np.shares_memory(first, second)
    second[:] = 99.0
    assert np.all(est.theta_hat != 99.0)
    snap = est.state
    third = est.update(0.3, om, DT)
    assert not np.array_equal(third, second)
    est.state = snap                                   # the setter writes into the entry's buffer
    np.testing.assert_array_equal(est.update(0.3, om, DT), third)
    est.reset()
    np.testing.assert_array_equal(est.theta_hat, est.theta0)
    np.testing.assert_array_equal(est.update(0.3, om, DT), first)


def test_deepcopy_is_independent():
    est = gd()
    om = np.array([1.0, 0.5, 0.2])
    est.update(0.3, om, DT)
    twin = copy.deepcopy(est)
    a = [est.update(0.3, om, DT) for _ in range(5)]
    b = [twin.update(0.3, om, DT) for _ in range(5)]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(twin.theta_hat, b[-1])
    est.reset()
    np.testing.assert_array_equal(twin.theta_hat, b[-1])


def test_plain_G_is_compiled_and_an_uncompilable_G_falls_back_with_the_same_numbers():
    from types import SimpleNamespace

    cfg = SimpleNamespace(k=1.0)                        # a Python object numba cannot type

    def G_obj(th):
        return np.array([cfg.k * th[0], th[0] ** 2, th[1]])

    a, b = gd(), gd(G=G_obj)
    Y, Om = signals(200, seed=5)
    a.update(Y[0], Om[0], DT)
    assert a.backend == "numba"
    with pytest.warns(CompileFallbackWarning, match="G could not be compiled by numba"):
        b.update(Y[0], Om[0], DT)
    assert b.backend == "python" and b._entry is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # warned once
        for y, om in zip(Y[1:], Om[1:]):
            np.testing.assert_allclose(b.update(y, om, DT), a.update(y, om, DT), rtol=1e-12, atol=1e-14)


def test_a_box_set_after_construction_is_laid_out_with_the_entry():
    """The entry's buffer is laid out at the first compiled update, for the projection set then."""
    est = gd(gamma=4e3)
    est.projection = Box([0.0, 0.0], [0.6, 2.5])
    Y, Om = signals(300, scale=3.0, seed=1)
    got = np.array([est.update(y, om, DT) for y, om in zip(Y, Om)])
    assert got[:, 0].max() == 0.6
    np.testing.assert_array_equal(got, _kernel_run(est, Y, Om))
    y2 = np.array([Y[0], Y[1]])
    est.update(y2, np.stack([Om[0], Om[1]], 1), DT)       # (p, 2): the kernel with the same constants
    assert est.theta_hat[0] <= 0.6


def test_read_only_and_unaligned_omega_take_the_entry():
    a, b = gd(), gd()
    om = np.array([1.0, 0.5, 0.2])
    a.update(0.3, om, DT)
    b.update(0.3, om, DT)
    ro = om.copy()
    ro.flags.writeable = False
    unaligned = np.frombuffer(b"\0" + om.tobytes(), dtype=np.float64, offset=1)
    assert not unaligned.flags.aligned
    for arg in (ro, unaligned, np.broadcast_to(np.float64(0.5), (3,))):
        np.testing.assert_array_equal(a.update(0.3, arg, DT), b.update(0.3, np.array(arg), DT))


def test_one_output_rows_take_the_entry(monkeypatch):
    """The rows of a result or of SampledRegression.step (``y`` (1,), ``omega`` (p, 1)), as README's loop passes
    them, go to the compiled entry like a float and a (p,) vector (4.9 -> 1.2 us a call, measured)."""
    from powerbalance.estimators.base import AbstractEstimator

    a, b = gd(), gd()
    a.update(1.0, np.ones(3), DT)
    b.update(1.0, np.ones(3), DT)
    assert a._entry is not None

    def general(*args, **kwargs):
        raise AssertionError("the general path ran")

    monkeypatch.setattr(AbstractEstimator, "update", general)
    Y, Om = signals(20, seed=5)
    for y, om in zip(Y, Om):
        np.testing.assert_array_equal(a.update(np.array([y]), om.reshape(3, 1).copy(), DT), b.update(float(y), om, DT))
