"""Allocation-free variants of user functions (powerbalance._into) and their use in engine="fast"."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from powerbalance import CertaintyEquivalentController, Plant
from powerbalance._into import into_variant
from powerbalance.examples import circuit
from powerbalance.compiled.api import _DRIVER_CACHE
from powerbalance.fast import simulate_fast

SCALE = 3.0


@njit
def lit_vector(x, theta):
    return np.array([x[0] * theta[0], -x[1] ** 2, SCALE])


@njit
def lit_matrix(x, theta):
    return np.array([[x[0], 1.0, 0.0], [theta[1], x[1] * x[0], -2.0]])


@njit
def lit_tuple_branches(x, theta):
    if x[0] > 0.0:
        return np.array((x[0], theta[0]), dtype=np.float64)
    return np.asarray((0.0, -theta[0]))


@njit
def alloc_matrix(x, theta):
    """Docstring and a loop: the allocated name is filled element-wise."""
    out = np.zeros((2, 3))
    for i in range(2):
        out[i, i] = x[i] * theta[i]
    out[1, 2] = x[0] - x[1]
    return out


@njit
def alloc_3d(x):
    out = np.zeros((2, 2, 3))
    out[0, 0, 0] = -x[1]
    out[1, 0, 2] = x[0]
    return out


@njit
def alloc_vector_slices(x, theta):
    v = np.empty(4)
    v[:2] = x[:2]
    v[2:] = theta[0]
    return v


@njit
def lit_with_temporary(x, theta):
    return np.array([np.sum(x * x), theta[0]])        # x * x allocates: the variant keeps reference counting


def closure_factory(k):
    @njit
    def scaled(x, theta):
        return np.array([k * x[0], k * theta[1]])
    return scaled


# forms that are left alone
@njit
def computed(x, theta):
    return x * theta[0]


@njit
def alias(x, theta):
    return x


@njit
def rebound(x, theta):
    out = np.zeros(2)
    out = out + x
    return out


@njit
def matrix_row_slice(x, theta):
    out = np.zeros((2, 2))
    out[0, :] = x
    return out


@njit
def matrix_passed_on(x, theta):
    out = np.zeros((2, 2))
    out[0, 0] = x[0]
    return helper(out)


@njit
def helper(a):
    return a


@njit
def with_default(x, theta, k=2.0):
    return np.array([k * x[0]])


def _points():
    rng = np.random.default_rng(7)
    return [(rng.standard_normal(2), rng.standard_normal(2)) for _ in range(6)]


REWRITTEN = [lit_vector, lit_matrix, lit_tuple_branches, alloc_matrix, alloc_vector_slices, closure_factory(2.5),
             lit_with_temporary]


@pytest.mark.parametrize("func", REWRITTEN, ids=lambda f: f.py_func.__name__)
def test_rewritten_variant_writes_what_the_function_returns(func):
    pts = _points()
    shape = func(*pts[0]).shape
    var = into_variant(func, pts[:2], shape)
    assert var is not None
    for args in pts:                         # also at points it was not checked at
        buf = np.full(int(np.prod(shape)), np.nan)
        var(*args, buf)
        np.testing.assert_array_equal(buf, func(*args).ravel())
    # compiled without reference counting unless the body allocates (array temporaries, slice copies)
    assert var.targetoptions.get("_nrt", True) is (func in (lit_with_temporary, alloc_vector_slices))


def test_three_dimensional_value():
    x = np.array([0.3, -1.2])
    var = into_variant(alloc_3d, [(x,)], (2, 2, 3))
    buf = np.full(12, np.nan)
    var(x, buf)
    np.testing.assert_array_equal(buf, alloc_3d(x).ravel())


@pytest.mark.parametrize("func", [computed, alias, rebound, matrix_row_slice, matrix_passed_on, with_default],
                         ids=lambda f: f.py_func.__name__)
def test_other_forms_are_left_alone(func):
    pts = _points()
    shape = np.shape(func(*pts[0]))
    assert into_variant(func, pts[:2], shape) is None


def test_a_variant_that_disagrees_at_a_probe_is_refused():
    # the literal has 3 elements but the caller claims the value has 2: never accepted
    pts = _points()
    assert into_variant(lit_vector, pts[:1], (2,)) is None
    # a plain Python function (no dispatcher) is not rewritten
    assert into_variant(lambda x, t: np.array([x[0]]), pts[:1], (1,)) is None


# --- engine="fast" with and without the variants ----------------------------------------------
@njit
def f_alloc(x, theta):
    return np.array([0.0, -theta[1] * x[1] / theta[0] ** 2]) + 0.0 * x      # not rewritable: computed


@njit
def beta_alloc(x, theta, t):
    u = -10.0 * (theta[1] * 225.0 / 15.0 * x[1] - 15.0 * x[0]) + 1.0
    return u * np.ones(1)                                                 # not rewritable: computed


def _generated_source(plant, ctrl):
    for key, (funcs, L, info) in _DRIVER_CACHE.items():
        if key[0] is plant.f and key[8][:2] == ("static", ctrl.beta):
            return info["source"], funcs["model"]
    raise AssertionError("model not in the cache")


def test_fast_engine_gives_the_same_run_with_allocating_user_functions():
    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=2.0, sources=circuit.EXAMPLE.sources, n_points=201)
    ref_ctrl = CertaintyEquivalentController(circuit.beta, m=1)
    a = simulate_fast(circuit.plant, reg, est, ref_ctrl, **kw)
    plant = Plant(f_alloc, circuit.g, h=circuit.h, n=2, m=1, n_p=2, q=2, theta=circuit.THETA)
    ctrl = CertaintyEquivalentController(beta_alloc, m=1)
    b = simulate_fast(plant, reg, est, ctrl, **kw)
    assert a.status == b.status == 0
    assert a.nsteps == b.nsteps
    np.testing.assert_allclose(b.x, a.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.theta_hat, a.theta_hat, rtol=1e-12, atol=1e-12)
    src_a, model_a = _generated_source(circuit.plant, ref_ctrl)
    src_b, model_b = _generated_source(plant, ctrl)
    assert "beta__into" in src_a and "f__into" in src_a
    assert "beta__into" not in src_b and "f__into" not in src_b and "g__into" in src_b
    # reference counting is off only where nothing in the model allocates
    assert model_a.targetoptions.get("_nrt") is False
    assert model_b.targetoptions.get("_nrt", True) is True


@njit
def beta_divides(x, theta, t):
    if t > 0.5:
        return np.array([1.0 / (x[0] - x[0])])       # ZeroDivisionError (numba's Python error model)
    return np.array([-10.0 * (theta[1] * 225.0 / 15.0 * x[1] - 15.0 * x[0]) + 1.0])


def test_exception_in_a_rewritten_user_function_stops_the_run_cleanly():
    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")
    ctrl = CertaintyEquivalentController(beta_divides, m=1)
    res = simulate_fast(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=2.0,
                        sources=circuit.EXAMPLE.sources, n_points=201)
    assert res.status < 0 and "ZeroDivisionError" in res.message
    assert 0 < res.t[-1] <= 0.51
    for arr in (res.x, res.u, res.theta_hat, res.y, res.omega, res.delta):
        assert np.all(np.isfinite(arr))
    src, _ = _generated_source(circuit.plant, ctrl)
    assert "beta__into" in src


@njit
def _helper_allocating(x):
    tmp = np.empty(3)                # allocates: cannot be compiled without reference counting
    tmp[:] = x[0]
    return tmp.sum()


def _model_signature():
    from numba import types

    v1 = types.float64[::1]
    return types.void(types.int64, types.float64, v1, v1, v1, v1, v1)


def _run_model(funcs, y):
    out = np.zeros(1)
    funcs["model"](0, 0.0, np.asarray(y, dtype=float), np.zeros(1), np.zeros(1), np.zeros(1), out)
    return out[0]


def test_generated_code_calls_a_probed_allocating_function_without_counting_itself():
    """The callee is compiled (counted) before, as the code generator's probes do; the model itself is lean."""
    from powerbalance.compiled.codegen import _Codegen

    assert _helper_allocating(np.array([1.0])) == 3.0            # the probe: compiled with reference counting
    cg = _Codegen()
    cg.emit("def model(op, t, y, P, bd, W, out):", 0)
    cg.emit(f"out[0] = {cg.fn('helper', _helper_allocating)}(y)")
    cg.emit("return")
    funcs, _ = cg.compile(["model"], signatures={"model": _model_signature()})
    assert _run_model(funcs, [2.0]) == 6.0
    assert funcs["model"].targetoptions.get("_nrt") is False
    assert _helper_allocating(np.array([1.0])) == 3.0            # the user's function is untouched


def test_generated_code_that_allocates_itself_keeps_reference_counting():
    from powerbalance.compiled.codegen import _Codegen

    cg = _Codegen()
    cg.emit("def model(op, t, y, P, bd, W, out):", 0)
    cg.emit("tmp = np.empty(2)")
    cg.emit("tmp[:] = y[0]")
    cg.emit("out[0] = tmp.sum()")
    cg.emit("return")
    funcs, _ = cg.compile(["model"], signatures={"model": _model_signature()})
    assert _run_model(funcs, [2.5]) == 5.0
    assert funcs["model"].targetoptions.get("_nrt", True) is True


@njit
def _inner_allocating(x):
    t = np.empty(2)
    t[:] = x[0]
    return t.sum()


@njit
def calls_allocating_helper(x, theta):
    return np.array([_inner_allocating(x), theta[0]])


def test_variant_calling_an_allocating_function_leaves_it_usable():
    pts = _points()
    var = into_variant(calls_allocating_helper, pts[:2], (2,))
    assert var is not None
    buf = np.zeros(2)
    var(*pts[3], buf)
    np.testing.assert_array_equal(buf, calls_allocating_helper(*pts[3]))
    assert _inner_allocating(np.array([1.5, 0.0])) == 3.0
