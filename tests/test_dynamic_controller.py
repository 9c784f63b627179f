"""Dynamic certainty-equivalent controllers (remark P1): integral action removes the offset a static law leaves."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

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


def test_fast_engine_refuses_a_dynamic_controller():
    from powerbalance.fast import FastCompileError, simulate_fast

    est = pb.GDEstimator(G=integral.G, **integral.GD)
    with pytest.raises(FastCompileError, match=r"DynamicController.*engine='scipy'"):
        simulate_fast(integral.plant, integral.pbep(), est, integral.controller("pi"), theta=integral.THETA,
                      x0=[0.0], t_final=1.0, sources=[integral.E_LOAD])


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
        dc(np.array([1.0]), integral.THETA, 0.0)
    assert dc(np.array([1.0]), integral.THETA, 0.0, xc=[0.5])[0] == pytest.approx(
        integral.h_c(0.0, np.array([1.0]), np.array([0.5]), integral.THETA)[0])


def test_top_level_name():
    assert pb.DynamicController is DynamicController
    assert pb.qsr_supply(Q=1.0).names == []
