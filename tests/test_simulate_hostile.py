"""Hostile input to the closed-loop simulation (scipy and fast engines) and to the controller.

Every case ends in a clear exception or a failed run (``success`` False) whose message names the argument
or signal at fault; a failed run keeps finite outputs up to the failure. Small runs of the paper's circuit
(t_final = 1 s, 101 output points).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from numba import njit

import powerbalance as pb
from powerbalance.examples import circuit
from powerbalance.fast import simulate_fast

THETA = circuit.THETA
KW = dict(theta=THETA, x0=np.zeros(2), t_final=1.0, sources=[15.0], n_points=101)


def parts():
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("gd")
    return reg, est, ctrl


def run(engine="scipy", *, plant=None, reg=None, est=None, ctrl=None, **kw):
    r0, e0, c0 = parts()
    args = dict(KW, **kw)
    sim = pb.simulate if engine == "scipy" else simulate_fast
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pb.StalledEstimatorWarning)
        return sim(plant or circuit.plant, reg or r0, est or e0, ctrl or c0, **args)


def ce(beta, **kw):
    return pb.CertaintyEquivalentController(beta, m=1, **kw)


# -- hostile user functions (plain Python: scipy engine) --------------------------------------------------
def beta_nan_after(t0, value=np.nan):
    def beta(x, theta, t):
        u = circuit.beta(x, theta, t)
        return u * value if t > t0 else u
    return beta


def beta_nan_at_start(x, theta, t):
    return np.array([np.nan])


def beta_wrong_shape_later(x, theta, t):
    return np.zeros(2) if t > 0.2 else circuit.beta(x, theta, t)


def f_nan_above(x, theta):                       # the circuit's drift, NaN once the capacitor voltage passes 3
    out = np.array([0.0, -theta[1] * x[1] / theta[0] ** 2])
    return out * np.nan if x[1] > 3.0 else out


def f_changing_shape(x, theta):
    return np.zeros(3) if x[1] > 1.0 else np.array([0.0, -theta[1] * x[1] / theta[0] ** 2])


def g_changing_shape(x, theta):
    return np.zeros((2, 1)) if x[1] > 1.0 else circuit.g(x, theta)


def plant_with(f=circuit.f, g=circuit.g):
    return pb.Plant(f, g, h=circuit.h, n=2, m=1, n_p=2, q=2, theta=THETA)


def phi_d_nan_above(x):
    return np.array([x[1] ** 2 if x[1] <= 3.0 else np.nan])


def phi_S_nan_above(x):
    out = np.array([0.5 * x[0] ** 2, 0.5 * x[1] ** 2])
    return out * np.nan if x[1] > 3.0 else out


def regression_nan(phi_S=circuit.phi_S, phi_d=circuit.phi_d):
    pb_ = pb.PowerBalance(q=2, n=2, n_p=2, b_s=circuit.b_s, phi_S=phi_S, G_S=circuit.G_S,
                          phi_d=phi_d, G_d=circuit.G_d, theta=THETA)
    return pb.PBEP(pb_, 10.0)


def G_nan_above(theta):
    G = np.array([theta[0], theta[0] ** 2, theta[1]])
    return G * np.nan if theta[1] > 0.8 else G


def estimator_nan():
    cfg = dict(circuit.EXAMPLE.gd)
    return pb.GDEstimator(G=G_nan_above, **cfg)


def sources_nan_after(t):
    return np.array([15.0 if t <= 0.3 else np.inf])


def noise_wrong_shape_later(t):
    return np.zeros(3) if t > 0.2 else np.zeros(2)


# -- compiled functions (fast engine) ---------------------------------------------------------------------
@njit
def beta_nan_fast(x, theta, t):
    u = circuit.beta(x, theta, t)
    if t > 0.3:
        u[0] = np.nan
    return u


# (case id, action, expected: an exception type or "failed", regex the message must match)
CASES = [
    # --- simulate: integrator options, checked before integrating
    ("atol NaN", lambda: run(atol=np.nan), ValueError, r"atol: expected finite"),
    ("atol zero", lambda: run(atol=0.0), ValueError, r"atol: expected a positive scalar, got 0\.0"),
    ("rtol -1", lambda: run(rtol=-1.0), ValueError, r"rtol: expected a positive scalar, got -1\.0"),
    ("rtol below scipy's floor", lambda: run(rtol=1e-20), ValueError, r"rtol: expected a value >= 2\.22e-14"),
    ("rtol inf", lambda: run(rtol=np.inf), ValueError, r"rtol: expected finite"),
    ("max_step zero", lambda: run(max_step=0.0), ValueError, r"max_step: expected a positive scalar, got 0\.0"),
    ("max_step NaN", lambda: run(max_step=np.nan), ValueError, r"max_step: expected finite"),
    ("n_points 0", lambda: run(n_points=0), ValueError, r"n_points: expected an integer >= 2, got 0"),
    ("n_points 1", lambda: run(n_points=1), ValueError, r"n_points: expected an integer >= 2, got 1"),
    ("n_points 10.5", lambda: run(n_points=10.5), ValueError, r"n_points: expected an integer >= 2, got 10\.5"),
    ("n_points True", lambda: run(n_points=True), TypeError, r"n_points: expected an integer"),
    ("t_eval decreasing", lambda: run(t_eval=[0.0, 0.5, 0.2]), ValueError,
     r"t_eval: expected strictly increasing output times, got t_eval\[1\] = 0\.5 followed by t_eval\[2\] = 0\.2"),
    ("t_eval past t_final", lambda: run(t_eval=[0.0, 0.5, 2.0]), ValueError,
     r"t_eval: expected output times inside \[0, t_final = 1\]"),
    ("t_eval negative", lambda: run(t_eval=[-0.1, 0.5]), ValueError, r"t_eval: expected output times inside"),
    ("t_eval NaN", lambda: run(t_eval=[0.0, np.nan, 0.5]), ValueError, r"t_eval: expected finite output times"),
    ("t_eval 2-D", lambda: run(t_eval=np.zeros((2, 2))), ValueError, r"t_eval: expected a non-empty vector"),
    ("method lower case", lambda: run(method="lsoda"), ValueError,
     r"method: expected one of 'LSODA', 'Radau', 'BDF'.*got 'lsoda'"),
    ("method not a name", lambda: run(method=42), TypeError, r"method: expected one of .*got int"),
    ("x0 beyond x_bound", lambda: run(x0=[5.0, 0.0], x_bound=1.0), ValueError,
     r"x0: max \|x0_i\| = 5 already exceeds x_bound = 1"),
    ("x_bound negative", lambda: run(x_bound=-1.0), ValueError, r"x_bound: expected a positive scalar"),
    # --- simulate: user functions returning the wrong shape (at t = 0 or during the run)
    ("sources wrong shape", lambda: run(sources=lambda t: np.array([15.0, 1.0])), ValueError,
     r"sources: expected shape \(1,\) .*got shape \(2,\) at t = 0"),
    ("sources shape changes", lambda: run(sources=lambda t: np.full(1 if t < 0.2 else 2, 15.0)), ValueError,
     r"sources: expected shape \(1,\) .*got shape \(2,\) at t = 0\.2"),
    ("plant f changes shape", lambda: run(plant=plant_with(f=f_changing_shape)), ValueError,
     r"plant f: expected f\(x, theta\) to return shape \(2,\), got shape \(3,\) at t = 0\.\d+"),
    ("plant g changes shape", lambda: run(plant=plant_with(g=g_changing_shape)), ValueError,
     r"plant g: expected g\(x, theta\) to return shape \(2, 2\), got shape \(2, 1\) at t = 0\.\d+"),
    ("beta changes shape", lambda: run(ctrl=ce(beta_wrong_shape_later)), ValueError,
     r"beta \(controller\): expected it to return shape \(1,\), got shape \(2,\) at t = 0\.2"),
    ("noise changes shape", lambda: run(measurement_noise=noise_wrong_shape_later), ValueError,
     r"measurement_noise: expected it to return shape \(2,\), got shape \(3,\) at t = 0\.2"),
    ("x_star wrong length", lambda: run(ctrl=ce(circuit.beta, x_star=[1.0, 2.0, 3.0])), ValueError,
     r"x_star: expected shape \(2,\) \(the plant state\), got shape \(3,\)"),
    ("NaN u at t = 0", lambda: run(ctrl=ce(beta_nan_at_start)), ValueError,
     r"u \(controller output\): expected finite values at t = 0"),
    # --- simulate: signals going non-finite during the run -> failed status naming the signal and the time
    ("NaN u after 0.3", lambda: run(ctrl=ce(beta_nan_after(0.3))), "failed",
     r"u \(controller output\) became non-finite \(NaN or inf\) at t = 0\.3\b"),
    ("inf u after 0.3 (Radau)", lambda: run(ctrl=ce(beta_nan_after(0.3, np.inf)), method="Radau"), "failed",
     r"u \(controller output\) became non-finite \(NaN or inf\) at t = 0\.3\b"),
    ("NaN u after 0.3 (BDF, no stall check)", lambda: run(ctrl=ce(beta_nan_after(0.3)), method="BDF", stall=None),
     "failed", r"u \(controller output\) became non-finite .* at t = 0\.3\b"),
    ("NaN plant f", lambda: run(plant=plant_with(f=f_nan_above)), "failed",
     r"plant f\(x, theta\) .*became non-finite .* at t = 0\.66"),
    ("inf sources after 0.3", lambda: run(sources=sources_nan_after), "failed",
     r"sources \(E\) became non-finite .* at t = 0\.3\b"),
    ("NaN filter input (phi_d)", lambda: run(reg=regression_nan(phi_d=phi_d_nan_above)), "failed",
     r"regression filter inputs \(dz/dt\) became non-finite .* at t = 0\.66"),
    ("NaN regressor (phi_S)", lambda: run(reg=regression_nan(phi_S=phi_S_nan_above)), "failed",
     r"(Y \(regression output\)|Omega \(regressor\)) became non-finite .* at t = 0\.66"),
    ("NaN in G (estimator rhs)", lambda: run(est=estimator_nan()), "failed",
     r"estimator rhs .*became non-finite"),
    ("NaN u inside x_bound run", lambda: run(ctrl=ce(beta_nan_after(0.3)), x_bound=1e3), "failed",
     r"u \(controller output\) became non-finite"),
    # --- the controller's own arguments
    ("m 1.7", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1.7), ValueError,
     r"m: expected an integer >= 0, got 1\.7"),
    ("m True", lambda: pb.CertaintyEquivalentController(circuit.beta, m=True), TypeError,
     r"m: expected an integer >= 0, got True"),
    ("m string", lambda: pb.CertaintyEquivalentController(circuit.beta, m="1"), TypeError,
     r"m: expected an integer >= 0, got '1'"),
    ("m negative", lambda: pb.CertaintyEquivalentController(circuit.beta, m=-1), ValueError,
     r"m: expected an integer >= 0, got -1"),
    ("m NaN", lambda: pb.CertaintyEquivalentController(circuit.beta, m=np.nan), ValueError, r"m: expected an integer"),
    ("beta not callable", lambda: pb.CertaintyEquivalentController(np.ones(1), m=1), TypeError,
     r"beta: expected a callable"),
    ("recover not callable", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1, recover=3.0), TypeError,
     r"recover: expected a callable"),
    ("x_star NaN", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=[np.nan, 1.0]), ValueError,
     r"x_star: expected finite"),
    ("x_star string", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1, x_star="origin"), TypeError,
     r"x_star: expected a callable"),
    ("controller m mismatch", lambda: run(ctrl=pb.CertaintyEquivalentController(circuit.beta, m=2)), ValueError,
     r"controller: expected m = 1 controls, got m = 2"),
    # --- the fast engine: the same checks before compiling, and a named non-finite signal
    ("fast atol NaN", lambda: run("fast", atol=np.nan), ValueError, r"atol: expected finite"),
    ("fast rtol -1", lambda: run("fast", rtol=-1.0), ValueError, r"rtol: expected a positive scalar"),
    ("fast max_step NaN", lambda: run("fast", max_step=np.nan), ValueError, r"max_step: expected finite"),
    ("fast n_points 0", lambda: run("fast", n_points=0), ValueError, r"n_points: expected an integer >= 2, got 0"),
    ("fast t_eval past t_final", lambda: run("fast", t_eval=[0.0, 0.5, 2.0]), ValueError,
     r"t_eval: expected output times inside \[0, t_final = 1\]"),
    ("fast t_eval not from 0", lambda: run("fast", t_eval=[0.1, 0.5]), ValueError,
     r"t_eval: expected the output times to start at 0"),
    ("fast max_steps 2.5", lambda: run("fast", max_steps=2.5), ValueError, r"max_steps: expected an integer >= 1"),
    ("fast sources wrong shape", lambda: run("fast", sources=[15.0, 1.0]), ValueError,
     r"sources: expected shape \(1,\), got shape \(2,\)"),
    ("fast NaN u after 0.3", lambda: run("fast", ctrl=ce(beta_nan_fast)), "failed",
     r"u \(controller output\) became non-finite \(NaN or inf\) at t = 0\.3\b"),
]


@pytest.mark.parametrize("action, expected, match", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_hostile_case(action, expected, match):
    if expected != "failed":
        with pytest.raises(expected, match=match):
            action()
        return
    res = action()
    assert res.status < 0 and not res.success, res.message
    assert res.status == pb.results.STATUS_NONFINITE
    assert __import__("re").search(match, res.message), res.message
    assert res.nonfinite is not None and res.nonfinite["signal"] in res.message
    # kept up to the failure, finite, shapes consistent
    assert 2 <= res.t.size < KW["n_points"]
    assert res.t[-1] <= res.nonfinite["t"]
    for arr in (res.x, res.u, res.theta_hat, res.theta_used, res.y, res.omega):
        assert arr.shape[0] == res.t.size
        assert np.all(np.isfinite(arr))
    assert res.delta is not None and np.all(np.isfinite(res.delta))


def test_nan_after_03_keeps_the_run_up_to_there():
    """The samples before the failure are those of the undisturbed run (same integrator path)."""
    ref = run()
    res = run(ctrl=ce(beta_nan_after(0.3)))
    k = res.t.size
    assert res.t[-1] == pytest.approx(0.29) and 0.3 <= res.nonfinite["t"] < 0.3 + 1e-6
    np.testing.assert_array_equal(res.t, ref.t[:k])
    np.testing.assert_allclose(res.x, ref.x[:k], rtol=0, atol=1e-12)
    assert res.stall is not None          # the stall check ran on the kept part instead of crashing


def test_nan_in_trial_stages_only_does_not_fail_the_run():
    """A non-finite evaluation off the trajectory (here: the first three after t = 0.2) is stepped around."""
    calls = [0]

    def beta(x, theta, t):
        u = circuit.beta(x, theta, t)
        if t > 0.2 and calls[0] < 3:
            calls[0] += 1
            return u * np.nan
        return u

    ref = run()
    res = run(ctrl=ce(beta))
    assert res.status == 0 and res.success, res.message
    assert res.settings["nonfinite_restarts"] == 3
    np.testing.assert_allclose(res.x, ref.x, rtol=0, atol=1e-6)


def test_fast_nan_from_the_plant_names_f_or_the_state():
    @njit
    def f_nan(x, theta):
        out = np.array([0.0, -theta[1] * x[1] / theta[0] ** 2])
        if x[1] > 3.0:
            out[0] = np.nan
        return out

    res = run("fast", plant=plant_with(f=f_nan))
    assert res.status == pb.results.STATUS_NONFINITE and not res.success
    assert "non-finite" in res.message and "t = 0.66" in res.message
    assert "plant f(x, theta)" in res.message or "state or estimate" in res.message
    assert 0.6 < res.t[-1] < 0.67 and np.all(np.isfinite(res.x))


def test_controller_accepts_integral_floats_and_numpy_ints():
    assert pb.CertaintyEquivalentController(circuit.beta, m=1.0).m == 1
    assert pb.CertaintyEquivalentController(circuit.beta, m=np.int64(1)).m == 1
    assert pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=circuit.X_STAR).x_star(0.0).shape == (2,)


def test_settings_record_the_validated_tolerances():
    res = run(rtol=1e-8, atol=1e-10, n_points=11)
    assert res.success and res.settings["rtol"] == 1e-8 and res.settings["atol"] == 1e-10
    assert res.t.size == 11
