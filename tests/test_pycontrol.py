"""python-control interop: the circuit as a NonlinearIOSystem, the loop as one, results as TimeResponseData."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

ct = pytest.importorskip("control")

import powerbalance as pb  # noqa: E402
from powerbalance import pycontrol as pc  # noqa: E402
from powerbalance.examples import circuit  # noqa: E402
from powerbalance.examples import integral  # noqa: E402

IVP = dict(solve_ivp_method="LSODA", solve_ivp_kwargs=dict(rtol=1e-9, atol=1e-11))


def circuit_update(t, x, u, p):
    """Eq. (circuit): ``L x1' = -x2 u + E``, ``L^alpha x2' = -R x2 + x1 u``."""
    L, R, a = p["L"], p["R"], p["alpha"]
    return np.array([(-x[1] * u[0] + u[1]) / L, (-R * x[1] + x[0] * u[0]) / L ** a])


def circuit_ports(t, x, u, p):
    return np.array([0.0, x[0]])


def circuit_sys(update=circuit_update, **params):
    return ct.nlsys(update, circuit_ports, inputs=["u", "E"], outputs=["y_u", "y_E"], states=["i_L", "v_C"],
                    params=dict(dict(L=1.0, R=1.5, alpha=2.0), **params), name="circuit")


def quiet(func, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pb.StalledEstimatorWarning)
        return func(*args, **kwargs)


@pytest.fixture(scope="module")
def reference():
    return quiet(circuit.simulate, "gd")


@pytest.fixture(scope="module")
def io_plant():
    return pc.plant_from_iosys(circuit_sys(), ["L", "R"], m=1, port_outputs=True)


def test_plant_maps_equal_the_circuit(io_plant):
    np.testing.assert_array_equal(io_plant.theta, circuit.THETA)
    assert (io_plant.n, io_plant.m, io_plant.n_p, io_plant.q) == (2, 1, 2, 2)
    assert io_plant.state_names == ["i_L", "v_C"] and io_plant.param_names == ["L", "R"]
    rng = np.random.default_rng(1)
    for _ in range(4):
        x, th, up = rng.standard_normal(2), rng.uniform(0.5, 2.0, 2), rng.standard_normal(2)
        np.testing.assert_allclose(io_plant.f(x, th), circuit.f(x, th), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(io_plant.g(x, th), circuit.g(x, th), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(io_plant.dynamics(0.0, x, up, th), circuit.f(x, th) + circuit.g(x, th) @ up,
                                   rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(io_plant.output(0.0, x, up, th), circuit.h(x, th), atol=1e-15)


def test_iosys_plant_gives_the_circuit_trajectory(io_plant, reference):
    reg, est, ctrl, truth, _ = circuit.EXAMPLE.build("gd")
    r = quiet(pb.simulate, io_plant, reg, est, ctrl, theta=io_plant.theta, x0=np.zeros(2), t_final=20.0,
              sources=[circuit.E_SOURCE], theta_true_estimate=truth)
    assert r.success
    for a, b in ((r.x, reference.x), (r.theta_hat, reference.theta_hat), (r.u, reference.u)):
        assert np.max(np.abs(a - b)) <= 1e-6 * np.max(np.abs(b))
    assert r.settings["names"] == dict(x=["i_L", "v_C"], theta=["L", "R"], u_p=["u", "E"], u=["u"])
    tr = pc.to_time_response(r)
    assert isinstance(tr, ct.TimeResponseData)
    assert tr.output_labels == ["i_L", "v_C", "L_hat", "R_hat", "u"]
    assert tr.state_labels == ["i_L", "v_C"] and tr.input_labels == ["u"]
    np.testing.assert_array_equal(tr.outputs[2:4], r.theta_hat.T)
    np.testing.assert_array_equal(tr.time, r.t)
    assert tr.params == {"L_hat_true": 1.0, "R_hat_true": 1.5}


def test_closed_loop_iosys_matches_simulate(io_plant, reference):
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("gd")
    cl = pc.closed_loop(io_plant, reg, est, ctrl, theta=io_plant.theta, x0=np.zeros(2), sources=[circuit.E_SOURCE])
    assert isinstance(cl, ct.NonlinearIOSystem)
    assert cl.output_labels == ["i_L", "v_C", "L_hat", "R_hat", "u"]
    assert cl.state_labels[:2] == ["i_L", "v_C"] and cl.nstates == cl.x0.size and cl.ninputs == 0
    resp = quiet(ct.input_output_response, cl, reference.t, initial_state=cl.x0, **IVP)
    assert resp.success
    y = resp.outputs
    assert np.max(np.abs(y[:2].T - reference.x)) <= 1e-6 * np.max(np.abs(reference.x))
    assert np.max(np.abs(y[2:4].T - reference.theta_hat)) <= 1e-6 * np.max(np.abs(reference.theta_hat))
    assert np.max(np.abs(y[4] - reference.u[:, 0])) <= 1e-6 * np.max(np.abs(reference.u))
    assert resp.output_labels == cl.output_labels
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cp = resp.plot(plot_inputs=False)            # the loop has no inputs (sources as for pb.simulate)
    assert cp.axes.shape == (5, 1)
    cp2 = pc.to_time_response(reference).plot()
    assert cp2.axes.size >= 5
    plt.close("all")


def test_closed_loop_with_a_dynamic_controller():
    est = pb.GDEstimator(G=integral.G, G_jacobian=integral.G_jacobian, **integral.GD)
    cl = pc.closed_loop(integral.plant, integral.pbep(), est, integral.controller("pi"), theta=integral.THETA,
                        x0=[0.0], sources=[integral.E_LOAD])
    assert cl.state_labels[-1] == "integral of x - x*"
    ref = integral.simulate("pi", t_final=5.0, n_points=501)
    resp = ct.input_output_response(cl, ref.t, initial_state=cl.x0, **IVP)
    np.testing.assert_allclose(resp.outputs[0], ref.x[:, 0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(resp.states[-1], ref.xc[:, 0], rtol=1e-6, atol=1e-7)
    tr = pc.to_time_response(ref)
    assert tr.state_labels == ["x", "integral of x - x*"]
    np.testing.assert_array_equal(tr.states[1], ref.xc[:, 0])


def test_unknown_parameter_name_is_named():
    with pytest.raises(ValueError, match=r"unknown: 'C' is not a parameter of sys \(its params are \['L', 'R', "
                                         r"'alpha'\]\)"):
        pc.plant_from_iosys(circuit_sys(), ["L", "C"], m=1)


def test_non_affine_system_is_refused():
    def update(t, x, u, p):
        return circuit_update(t, x, u, p) + np.array([0.0, 0.1 * u[0] ** 2])

    with pytest.raises(ValueError, match=r"sys: its updfcn is not input affine"):
        pc.plant_from_iosys(circuit_sys(update), ["L", "R"], m=1)


def test_time_varying_system_is_refused():
    def update(t, x, u, p):
        return circuit_update(t, x, u, p) * (1.0 + t)

    with pytest.raises(ValueError, match=r"sys: its updfcn depends on time"):
        pc.plant_from_iosys(circuit_sys(update), ["L", "R"], m=1)


def test_other_bad_arguments():
    with pytest.raises(TypeError, match="sys: expected a control.NonlinearIOSystem"):
        pc.plant_from_iosys(ct.tf([1], [1, 1]), ["a"])
    with pytest.raises(TypeError, match="unknown: expected a non-empty sequence"):
        pc.plant_from_iosys(circuit_sys(), [])
    with pytest.raises(ValueError, match="m: expected at most the 2 inputs"):
        pc.plant_from_iosys(circuit_sys(), ["L"], m=3)
    with pytest.raises(ValueError, match="port_outputs: expected sys to have an output function"):
        pc.plant_from_iosys(ct.nlsys(circuit_update, None, inputs=2, states=2, params=dict(L=1.0, R=1.5,
                                                                                             alpha=2.0)),
                            ["L"], port_outputs=True)
    with pytest.raises(ValueError, match="unknown: parameter 'L' of sys has the non-numeric value"):
        pc.plant_from_iosys(circuit_sys(L="one"), ["L"])
