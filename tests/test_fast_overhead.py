"""The compiled engine's per-call shortcuts give the same errors and numbers as the long way (issue 11).

The compiled engine skips the Python evaluation of the field at t = 0 (the run checks it, ``Opts.check_start``),
reuses the work arrays of an earlier run of the same layout and answers numba's lookup
of the model's compile result from a cache. Pinned here: a bad signal at t = 0 still raises the ValueError
naming it (the one ``ClosedLoop.start`` raises), a user function raising at t = 0 still raises its
``UserFunctionError``, a run the start check stops although Python finds the field finite runs again as
without the check, and repeated runs give the same numbers bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

import powerbalance as pb
from powerbalance._numba_compat import cache_compile_result
from powerbalance.compiled import api, calls, driver, layout
from powerbalance.compiled.status import _START_NONFINITE
from powerbalance.examples import circuit
from powerbalance.fast import simulate_fast
from powerbalance.loop import ClosedLoop

THETA = circuit.THETA
KW = dict(theta=THETA, t_final=0.05, sources=[15.0], n_points=11)


@njit
def f_bad_at(x, theta):
    """The circuit's drift; NaN where the capacitor voltage exceeds 3, ZeroDivisionError where it is -1."""
    if x[1] == -1.0:
        return np.array([1.0 / (x[1] + 1.0), 0.0])
    out = np.array([0.0, -theta[1] * x[1] / theta[0] ** 2])
    return out * np.nan if x[1] > 3.0 else out


PLANT = pb.Plant(f_bad_at, circuit.g, h=circuit.h, n=2, m=1, n_p=2, q=2, theta=THETA)


def parts(kind="lsd"):
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build(kind)
    return reg, est, ctrl


def run(x0, kind="lsd"):
    reg, est, ctrl = parts(kind)
    return simulate_fast(PLANT, reg, est, ctrl, x0=np.asarray(x0, dtype=float), **KW)


def python_start_error(x0, kind="lsd"):
    reg, est, ctrl = parts(kind)
    loop = ClosedLoop(PLANT, reg, est, ctrl, theta=THETA, sources=KW["sources"])
    with pytest.raises(ValueError) as info:
        loop.start(np.asarray(x0, dtype=float))
    return info.type, str(info.value)


@pytest.fixture(scope="module")
def compiled():
    """The plant's model compiled (a good start), so that later runs take the cached path."""
    res = run([0.0, 0.0])
    assert res.status == 0
    return res


@pytest.mark.parametrize("kind", ["lsd", "gd"])
def test_nonfinite_field_at_start_is_named_on_a_cached_model(compiled, kind):
    run([0.0, 0.0], kind)            # this estimator's model compiled
    key_count = len(api._DRIVER_CACHE)
    with pytest.raises(ValueError) as info:
        run([0.0, 4.0], kind)
    assert len(api._DRIVER_CACHE) == key_count
    assert (info.type, str(info.value)) == python_start_error([0.0, 4.0], kind)
    assert "dx/dt" in str(info.value) and "t = 0" in str(info.value)


@pytest.mark.parametrize("kind", ["lsd", "gd"])
def test_a_model_not_compiled_yet_leaves_the_start_check_to_the_run(compiled, kind, monkeypatch):
    """The Python check at t = 0 never runs before the compiled run (it would compile the estimator's Python-side
    kernels, 4-6 s with an empty cache); a bad signal is named all the same, after the run stopped at t = 0."""
    checks = []
    real_start = ClosedLoop.start

    def start(self, x0, *, check_field=True):
        checks.append(check_field)
        return real_start(self, x0, check_field=check_field)

    monkeypatch.setattr(ClosedLoop, "start", start)
    monkeypatch.setattr(api, "_DRIVER_CACHE", {})     # no model compiled in this process
    with pytest.raises(ValueError) as info:
        run([0.0, 4.0], kind)
    assert checks[0] is False and checks[-1] is True     # skipped before the run, run after it stopped at t = 0
    assert (info.type, str(info.value)) == python_start_error([0.0, 4.0], kind)
    res = run([0.0, 0.0], kind)
    assert res.status == 0 and checks[-1] is False


def test_user_error_at_start_is_named_on_a_cached_model(compiled):
    with pytest.raises(pb.loop.UserFunctionError) as info:
        run([0.0, -1.0])
    assert "plant f raised ZeroDivisionError" in str(info.value) and "at t = 0" in str(info.value)
    assert str(info.value) == python_start_error([0.0, -1.0])[1]


def test_start_check_stop_with_a_finite_python_field_runs_again(compiled, monkeypatch):
    """Where the compiled check at t = 0 stops the run but Python finds every signal finite, the run is redone
    without the check and gives the numbers of an unchecked run."""
    reference = run([0.0, 0.0])
    real = driver._driver()
    calls = []

    def fake_driver():
        def fake(y0, b0, P, W, dims, opts, tab, out, model, ch_src):
            calls.append(opts.check_start)
            if opts.check_start:
                out.counters[:] = 0
                out.counters[layout.STATUS] = _START_NONFINITE
                return _START_NONFINITE
            return real(y0, b0, P, W, dims, opts, tab, out, model, ch_src)
        return fake

    monkeypatch.setattr(api, "_driver", fake_driver)
    res = run([0.0, 0.0])
    assert calls == [True, False]
    assert res.status == 0 and res.nsteps == reference.nsteps
    for name in ("t", "x", "u", "theta_hat", "theta_used", "delta", "y", "omega"):
        assert np.array_equal(getattr(res, name), getattr(reference, name)), name


def test_repeated_runs_are_identical_and_do_not_share_outputs(compiled):
    """The work arrays are reused between runs of a layout; the outputs never are."""
    a = run([0.0, 0.0])
    b = run([0.0, 0.0])
    c = run([0.1, 0.2])             # another start, same layout: the reused arrays are reset
    d = run([0.0, 0.0])
    for name in ("t", "x", "u", "theta_hat", "theta_used", "delta", "y", "omega"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert np.array_equal(getattr(a, name), getattr(d, name)), name
        assert not np.shares_memory(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.x, c.x)
    assert a.nsteps == b.nsteps == d.nsteps and a.nfev == b.nfev == d.nfev


def test_work_arrays_are_reset_to_a_fresh_allocation(small_layout):
    dims, opts, tab = small_layout
    P, ch = np.arange(40.0), np.array([0, 1, 2])
    key, ws, fw = layout.take_work_arrays(np.ones(10), np.ones(12), P, dims, opts, tab, ch)
    for group in (*ws, *fw):                     # a run leaves anything in them (but its inputs core, ch_src)
        for name, arr in zip(group._fields, group):
            if name not in ("core", "ch_src"):
                arr.fill(7)
    layout.give_back_work_arrays(key, ws, fw)
    key2, ws2, fw2 = layout.take_work_arrays(np.full(10, 2.0), np.full(12, 3.0), P, dims, opts, tab, ch)
    assert key2 == key and ws2 is ws and fw2 is fw
    fresh_ws, fresh_fw = layout.work_arrays(np.full(10, 2.0), np.full(12, 3.0), P, dims, opts, tab, ch)
    # what work_arrays initialises (zeros, the start, theta_g0) is as fresh; the rest the loop writes first
    initialised = {"a", "J", "Jz", "bd", "bd_s", "bd_t", "pts_all", "pdc_all", "cts", "cdc", "hist_t", "hist_v",
                   "hist_d", "b", "theta_g0", "cvals", "Om0", "Y0", "Om_nodes", "Y_nodes", "Bst", "err_b"}
    seen = set()
    for group, fresh in zip((*ws2, *fw2), (*fresh_ws, *fresh_fw)):
        for name, arr, ref in zip(group._fields, group, fresh):
            if name in initialised:
                seen.add(name)
                assert np.array_equal(arr, ref), name
    assert seen == initialised
    assert ws2.lin.core.tolist() == fresh_ws.lin.core.tolist() and ws2.lin.ch_src.tolist() == [0, 1, 2]
    assert layout.take_work_arrays(np.ones(10), np.ones(12), P, dims, opts, tab, ch)[1] is not ws  # taken out


def test_cached_compile_result_is_numbas(compiled):
    """The model's compile result for its signature comes from the cache; other signatures from numba."""
    funcs = next(iter(api._DRIVER_CACHE.values()))[0]
    model = funcs["model"]
    sig = calls.model_type().signature
    cres = model.get_compile_result(sig)
    assert cres is model.overloads[tuple(sig.args)]
    from numba.experimental.function_type import _get_jit_address
    name = cres.fndesc.llvm_func_name
    assert _get_jit_address(model, sig) == cres.library.get_pointer_to_function(name)
    memo = cres.library._powerbalance_addresses
    assert memo[name] == _get_jit_address(model, sig)   # the symbol's address kept
    # kept from numba's own lookup. (Asked again now, numba may answer with another library's copy of the symbol:
    # a test above builds this model a second time, loading it from the cache, so the engine holds the name twice,
    # the same code -- the name carries its file's digest.)
    memo.clear()
    assert _get_jit_address(model, sig) == memo[name] == cres.library._powerbalance_lookup(name)

    @njit
    def plus(a):
        return a + 1.0

    plus(1.0)
    from numba.core import types
    other = types.float64(types.float64)
    assert cache_compile_result(plus, other)
    assert plus.get_compile_result(other) is plus.overloads[(types.float64,)]
    assert plus.get_compile_result(types.int64(types.int64)) is plus.overloads[(types.int64,)]   # compiled anew
