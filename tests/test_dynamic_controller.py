"""Dynamic certainty-equivalent controllers (remark P1): integral action removes the offset a static law leaves."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.special
from numba import njit

import powerbalance as pb
from powerbalance.control import DynamicController
from powerbalance.examples import integral


@pytest.fixture(scope="module")
def runs():
    with warnings.catch_warnings():
        warnings.simplefilter("error", pb.StalledEstimatorWarning)
        return {kind: integral.simulate(kind) for kind in ("static", "pi")}


def test_integral_action_removes_the_steady_state_error(runs):
    static, pi = runs["static"], runs["pi"]
    assert static.success and pi.success
    e_static = abs(static.x[-1, 0] - integral.X_STAR)
    e_pi = abs(pi.x[-1, 0] - integral.X_STAR)
    # the static law settles at x - x* = E / (theta2 + k) = 0.5 (the load is unknown to it)
    assert e_static > 0.4
    assert e_static == pytest.approx(integral.E_LOAD / (integral.THETA[1] + integral.K_P), rel=1e-6)
    assert e_pi < 1e-3 * e_static
    # both estimators converge (the estimate does not depend on which law runs, only on the excitation)
    for r in (static, pi):
        np.testing.assert_allclose(r.theta_hat[-1], integral.THETA, rtol=1e-6)


def test_controller_state_is_in_the_result(runs):
    pi, static = runs["pi"], runs["static"]
    assert pi.xc.shape == (pi.t.size, 1) and static.xc is None
    assert pi.xc[0, 0] == 0.0
    assert pi.xc[-1, 0] == pytest.approx(integral.E_LOAD / integral.K_I, rel=1e-6)     # xc -> E / ki
    assert pi.settings["names"]["xc"] == ["integral of x - x*"]
    assert pi.settings["names"]["x"] == ["x"]
    np.testing.assert_allclose(pi.x_star, integral.X_STAR)
    # u = h_c along the run
    u = [integral.h_c(t, x, xc, th)[0] for t, x, xc, th in zip(pi.t, pi.x, pi.xc, pi.theta_used)]
    np.testing.assert_allclose(pi.u[:, 0], u, rtol=1e-12, atol=1e-12)


def test_pbep_holds_with_the_dynamic_controller(runs):
    r = runs["pi"]
    res = r.regression_residual(integral.G(integral.THETA))
    assert np.max(np.abs(res)) < 1e-8 * max(1.0, np.max(np.abs(r.y)))


# -- the compiled engine (engine="fast") ------------------------------------------------------------------------
def _estimator(kind):
    if kind == "gd":
        return pb.GDEstimator(G=integral.G, **integral.GD)
    if kind == "gradient":
        return pb.GradientEstimator(gamma=5.0, theta0=integral.GD["theta0"])
    return pb.LSDEstimator(G=integral.G, T=np.eye(2), P=np.eye(2), f0=1e4, gamma=50.0, theta0=integral.GD["theta0"])


def _both_engines(ctrl, kind, scheme="auto", t_final=20.0):
    """The same loop on both engines, each at tight tolerances."""
    args = dict(theta=integral.THETA, x0=[0.0], t_final=t_final, sources=[integral.E_LOAD], n_points=401)
    fast = pb.simulate(integral.plant, integral.pbep(), _estimator(kind), ctrl, engine="fast", rtol=1e-10,
                       atol=1e-12, scheme=scheme, **args)
    ref = pb.simulate(integral.plant, integral.pbep(), _estimator(kind), ctrl, engine="scipy", rtol=1e-11,
                      atol=1e-13, stall=None, **args)
    return fast, ref


@pytest.mark.parametrize("kind, scheme", [("gd", "auto"), ("lsd", "auto"),
                                          pytest.param("lsd", "block", marks=pytest.mark.slow), ("gradient", "auto")])
def test_compiled_engine_equals_scipy_on_the_integral_example(kind, scheme):
    fast, ref = _both_engines(integral.controller("pi"), kind, scheme, t_final=20.0 if kind != "gradient" else 5.0)
    assert fast.success and ref.success and fast.engine == "fast"
    assert fast.settings["scheme"].startswith("block" if kind == "gradient" or scheme == "block" else "partitioned")
    np.testing.assert_allclose(fast.t, ref.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.theta_hat, ref.theta_hat, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.xc, ref.xc, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.u, ref.u, rtol=0, atol=1e-5)
    if kind != "gradient":      # and the integral action did its job on the compiled engine too
        assert abs(fast.x[-1, 0] - integral.X_STAR) < 1e-6
        assert fast.xc[-1, 0] == pytest.approx(integral.E_LOAD / integral.K_I, rel=1e-6)


def test_compiled_result_carries_the_controller_state_and_names():
    fast, ref = _both_engines(integral.controller("pi"), "gd", t_final=2.0)
    assert fast.xc.shape == (fast.t.size, 1) and fast.x.shape == (fast.t.size, 1)
    assert fast.xc[0, 0] == 0.0
    assert fast.settings["names"] == ref.settings["names"]
    assert fast.settings["names"]["xc"] == ["integral of x - x*"]
    np.testing.assert_allclose(fast.x_star, integral.X_STAR)
    u = [integral.h_c(t, x, xc, th)[0] for t, x, xc, th in zip(fast.t, fast.x, fast.xc, fast.theta_used)]
    np.testing.assert_allclose(fast.u[:, 0], u, rtol=1e-12, atol=1e-12)
    # a static controller's compiled result has no controller state, and the same names as scipy's
    static, ref_static = _both_engines(integral.controller("static"), "gd", t_final=2.0)
    assert static.xc is None and static.x.shape == (static.t.size, 1)
    assert static.settings["names"] == ref_static.settings["names"]


@njit
def _xs(t):
    """A time-varying set point (compiled: the controller's functions call it)."""
    return integral.X_STAR + 0.5 * np.sin(2.0 * t)


def f_c2(t, x, xc, theta):
    """Integral of the tracking error, and a first-order filter of x (two controller states)."""
    return np.array([x[0] - _xs(t), 5.0 * (x[0] - xc[1])])


def h_c2(t, x, xc, theta):
    return np.array([theta[1] * _xs(t) - integral.K_P * (xc[1] - _xs(t)) - integral.K_I * xc[0]])


@pytest.mark.slow       # ~17 s: two new models compiled
def test_compiled_engine_runs_time_varying_multi_state_controllers_with_recover():
    ctrl = DynamicController(f_c2, h_c2, n_c=2, xc0=[0.1, -0.2], recover=lambda th: np.array([th[0], th[1]]),
                             x_star=lambda t: np.array([_xs(t)]), names=["int e", "x filtered"])
    for kind in ("gd", "lsd"):
        fast, ref = _both_engines(ctrl, kind, t_final=10.0)
        assert fast.success and fast.xc.shape == (fast.t.size, 2)
        np.testing.assert_allclose(fast.xc[0], [0.1, -0.2])
        np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast.xc, ref.xc, rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast.theta_hat, ref.theta_hat, rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast.x_star[:, 0], _xs(fast.t), rtol=0, atol=1e-12)
        assert fast.settings["names"]["xc"] == ["int e", "x filtered"]


def f_c_scipy(t, x, xc, theta):
    return np.array([scipy.special.erf(x[0] - integral.X_STAR)])


def f_c_import(t, x, xc, theta):
    import math

    return np.array([math.erf(x[0] - integral.X_STAR)])


def test_a_non_compilable_controller_is_a_clear_error_and_auto_falls_back_to_scipy(monkeypatch):
    from powerbalance.compiled import warm
    from powerbalance.solvers import auto as auto_solver
    from powerbalance.fast import FastCompileError, simulate_fast

    ctrl = DynamicController(f_c_scipy, integral.h_c, n_c=1)
    kw = dict(theta=integral.THETA, x0=[0.0], t_final=1.0, sources=[integral.E_LOAD])
    with pytest.raises(FastCompileError, match=r"engine='fast': f_c \(.*f_c_scipy\) cannot be compiled with "
                                               r"numba.*engine='scipy'"):
        simulate_fast(integral.plant, integral.pbep(), _estimator("gd"), ctrl, **kw)
    with pytest.raises(FastCompileError, match=r"f_c \(.*f_c_import\) cannot be compiled with numba.*IMPORT_NAME"):
        simulate_fast(integral.plant, integral.pbep(), _estimator("gd"), DynamicController(f_c_import, integral.h_c,
                                                                                           n_c=1), **kw)
    ok = pb.simulate(integral.plant, integral.pbep(), _estimator("gd"), integral.controller("pi"), engine="fast", **kw)
    assert ok.success and warm.driver_ready(1)          # the compiled driver is ready in this process (G+D's kernels)
    auto = pb.simulate(integral.plant, integral.pbep(), _estimator("gd"), integral.controller("pi"), engine="auto",
                       n_points=11, **kw)
    assert auto.settings["engine"] == "fast", auto.settings["engine_reason"]
    first = pb.simulate(integral.plant, integral.pbep(), _estimator("gd"), ctrl, engine="auto", n_points=11, **kw)
    assert first.settings["engine"] == "scipy"      # a loop seen for the first time: scipy, no compilation
    assert "not compiled on this machine yet" in first.settings["engine_reason"]
    monkeypatch.setattr(auto_solver, "_COMPILE_SECONDS", [0.0])   # as if the scipy runs had taken as long as a compilation
    for _ in range(2):                              # then the compiled build is tried once, and remembered
        fell = pb.simulate(integral.plant, integral.pbep(), _estimator("gd"), ctrl, engine="auto", n_points=11, **kw)
        assert fell.settings["engine"] == "scipy" and fell.engine.startswith("scipy") and fell.success
        assert fell.settings["engine_reason"].startswith("the compiled engine cannot run this loop")
        assert "f_c" in fell.settings["engine_reason"] and fell.xc.shape == (11, 1)


def test_compiled_engine_names_a_nonfinite_controller_field():
    def f_c(t, x, xc, th):
        return np.array([np.nan]) if t > 0.3 else np.array([x[0] - integral.X_STAR])

    r = pb.simulate(integral.plant, integral.pbep(), _estimator("gd"), DynamicController(f_c, integral.h_c, n_c=1),
                    engine="fast", theta=integral.THETA, x0=[0.0], t_final=1.0, sources=[integral.E_LOAD], n_points=51)
    assert not r.success and r.status == -1
    assert "controller dynamics f_c" in r.message, r.message
    assert np.all(np.isfinite(r.xc)) and r.t[-1] <= 0.3 and r.xc.shape == (r.t.size, 1)


def test_compiled_engine_refuses_an_open_loop_input():
    from powerbalance.fast import FastCompileError, simulate_fast

    u = pb.OpenLoop(lambda t: np.array([1.0]), m=1)
    with pytest.raises(FastCompileError, match=r"controller: an input of type OpenLoop.*engine='scipy'"):
        simulate_fast(integral.plant, integral.pbep(), _estimator("gd"), u, theta=integral.THETA, x0=[0.0],
                      t_final=1.0, sources=[integral.E_LOAD])


def parts():
    return integral.pbep(), pb.GDEstimator(G=integral.G, **integral.GD)


def run(ctrl, **kw):
    reg, est = parts()
    args = dict(theta=integral.THETA, x0=[0.0], t_final=1.0, sources=[integral.E_LOAD], n_points=51, stall=None)
    args.update(kw)
    return pb.simulate(integral.plant, reg, est, ctrl, **args)


def test_xc0_is_the_start():
    r = run(DynamicController(integral.f_c, integral.h_c, n_c=1, xc0=[0.2]))
    assert r.xc[0, 0] == 0.2


def test_wrong_shapes_during_the_run_name_the_function():
    with pytest.raises(ValueError, match=r"f_c \(controller dynamics\): expected it to return shape \(1,\), got "
                                         r"shape \(2,\)"):
        run(DynamicController(lambda t, x, xc, th: np.zeros(2) if t > 0.1 else np.zeros(1), integral.h_c, n_c=1))
    with pytest.raises(ValueError, match=r"h_c \(controller output\): expected it to return shape \(1,\), got "
                                         r"shape \(3,\)"):
        run(DynamicController(integral.f_c, lambda t, x, xc, th: np.zeros(3), n_c=1))


def test_nonfinite_controller_field_fails_the_run_naming_it():
    def f_c(t, x, xc, th):
        return np.array([np.nan]) if t > 0.3 else np.array([x[0] - integral.X_STAR])

    r = run(DynamicController(f_c, integral.h_c, n_c=1))
    assert not r.success and r.status == -1
    assert "controller dynamics f_c" in r.message
    assert np.all(np.isfinite(r.xc)) and r.t[-1] <= 0.3


def test_bad_arguments():
    with pytest.raises(TypeError, match=r"f_c: expected a callable \(t, x, xc, theta\)"):
        DynamicController(1.0, integral.h_c, n_c=1)
    with pytest.raises(TypeError, match=r"h_c: expected a callable"):
        DynamicController(integral.f_c, None, n_c=1)
    with pytest.raises(ValueError, match="n_c"):
        DynamicController(integral.f_c, integral.h_c, n_c=0)
    with pytest.raises(ValueError, match="xc0"):
        DynamicController(integral.f_c, integral.h_c, n_c=1, xc0=[0.0, 1.0])
    with pytest.raises(ValueError, match="xc0: expected finite"):
        DynamicController(integral.f_c, integral.h_c, n_c=1, xc0=[np.nan])
    with pytest.raises(ValueError, match="names: expected 1 strings"):
        DynamicController(integral.f_c, integral.h_c, n_c=1, names=["a", "b"])
    with pytest.raises(TypeError, match="unexpected keyword"):
        DynamicController(integral.f_c, integral.h_c, n_c=1, beta=1)
    with pytest.raises(ValueError, match=r"controller: expected m = 1 controls, got m = 2"):
        run(DynamicController(integral.f_c, integral.h_c, n_c=1, m=2))
    dc = DynamicController(integral.f_c, integral.h_c, n_c=1)
    with pytest.raises(TypeError, match="depends on the controller state xc"):
        dc(0.0, np.array([1.0]), integral.THETA)
    assert dc(0.0, np.array([1.0]), integral.THETA, xc=[0.5])[0] == pytest.approx(
        integral.h_c(0.0, np.array([1.0]), np.array([0.5]), integral.THETA)[0])


def test_top_level_name():
    assert pb.DynamicController is DynamicController
    assert pb.qsr_supply(Q=1.0).names == []
