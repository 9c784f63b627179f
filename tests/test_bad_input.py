"""Malformed input is rejected where it enters, with a message naming the argument."""

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.examples import circuit

T = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def G3(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def gd(**kw):
    args = dict(G=G3, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3), theta0=np.ones(2))
    args.update(kw)
    return pb.GDEstimator(**args)


def plant(**kw):
    args = dict(f=lambda x, th: np.zeros(2), g=lambda x, th: np.zeros((2, 1)), n=2, m=1, q=1)
    args.update(kw)
    return pb.Plant(**args)


def phi_S(x):
    return 0.5 * x ** 2


CONSTRUCTION_CASES = [
    ("P not positive definite", lambda: gd(P=np.diag([1.0, -1.0])), ValueError, r"P: .*positive definite"),
    ("P not symmetric", lambda: gd(P=[[1.0, 2.0], [0.0, 1.0]]), ValueError, r"P: .*symmetric"),
    ("P wrong size", lambda: gd(P=np.eye(3)), ValueError, r"P: expected a matrix of shape \(2, 2\)"),
    ("T wrong size", lambda: gd(T=np.eye(3)), ValueError, r"theta0, T: .*expected a T of shape \(2, 3\)"),
    ("G wrong length", lambda: gd(G=lambda th: np.ones(2)), ValueError, r"theta_g0, G: .*G returning shape \(3,\)"),
    ("G not callable", lambda: gd(G=np.ones(3)), TypeError, r"G: expected a callable"),
    ("negative gamma", lambda: gd(gamma=-1.0), ValueError, r"gamma: expected a positive scalar"),
    ("zero gamma_g", lambda: gd(gamma_g=0.0), ValueError, r"gamma_g: expected a positive scalar"),
    ("NaN theta0", lambda: gd(theta0=[np.nan, 1.0]), ValueError, r"theta0: expected finite"),
    ("p < q", lambda: gd(theta_g0=[0.0], G=lambda th: np.ones(1), T=np.ones((2, 1))), ValueError, r"theta_g0: .*p >= q"),
    ("bad G_jacobian shape", lambda: gd(G_jacobian=lambda th: np.ones((2, 2))), ValueError, r"G_jacobian: expected"),
    ("unknown keyword", lambda: gd(gama=1.0), TypeError, r"unexpected keyword argument\(s\): gama"),
    ("gradient negative gamma", lambda: pb.GradientEstimator(gamma=-3.0, theta0=[0.0]), ValueError, r"gamma:"),
    ("plant f wrong shape", lambda: plant(f=lambda x, th: np.zeros(3)), ValueError, r"f: expected it to return shape \(2,\)"),
    ("plant g wrong shape", lambda: plant(g=lambda x, th: np.zeros((2, 2))), ValueError, r"g: expected it to return shape \(2, 1\)"),
    ("plant n not int", lambda: plant(n=2.5), ValueError, r"n: expected a positive integer"),
    ("plant f raises", lambda: plant(f=lambda x, th: x[5]), ValueError, r"f: calling it at the probe point raised IndexError"),
    ("phi_S without G_S", lambda: pb.PowerBalance(q=1, n=2, n_p=1, phi_S=phi_S), ValueError, r"G_S: expected a callable"),
    ("phi_S length differs from G_S", lambda: pb.PowerBalance(q=1, n=2, n_p=1, phi_S=phi_S, G_S=lambda th: th),
     ValueError, r"phi_S: expected it to return shape \(1,\)"),
    ("power balance p < q", lambda: pb.PowerBalance(q=2, n=2, n_p=1, phi_d=lambda x: x[:1], G_d=lambda th: th[:1]),
     ValueError, r"p >= q"),
    ("no parameterised term", lambda: pb.PowerBalance(q=1, n=2, n_p=1, b_S=lambda x: 0.0), ValueError, r"at least one"),
    ("b_S not scalar", lambda: pb.PowerBalance(q=1, n=2, n_p=1, phi_d=lambda x: x[:1], G_d=lambda th: th, b_S=lambda x: x),
     ValueError, r"b_S: expected it to return shape \(\)"),
    ("improper filter", lambda: pb.PBEP(circuit.power_balance, ([1.0, 0.0], [1.0, 1.0])), ValueError, r"strictly proper"),
    ("unstable filter", lambda: pb.PBEP(circuit.power_balance, ([1.0], [1.0, -2.0])), ValueError, r"den: expected a stable"),
    ("negative lam", lambda: pb.PBEP(circuit.power_balance, -10.0), ValueError, r"lam: expected a positive"),
    ("filter of wrong type", lambda: pb.PBEP(circuit.power_balance, "fast"), TypeError, r"filter: expected"),
    ("PBEP of a non power balance", lambda: pb.PBEP(object(), 10.0), TypeError, r"power_balance: expected a PowerBalance"),
    ("controller beta not callable", lambda: pb.CertaintyEquivalentController(3.0, m=1), TypeError, r"beta: expected a callable"),
    ("controller law not callable", lambda: pb.CertaintyEquivalentController(law=3.0, m=1), TypeError,
     r"law: expected a callable \(t, x, theta\)"),
    ("controller both beta and law", lambda: pb.CertaintyEquivalentController(circuit.beta, law=circuit.beta, m=1),
     TypeError, r"beta / law: expected exactly one.*got both"),
    ("controller neither beta nor law", lambda: pb.CertaintyEquivalentController(m=1), TypeError,
     r"beta / law: expected exactly one.*got neither"),
]

_X, _TH = np.array([1.0, 2.0]), np.array([1.0, 1.0])
_OLD = r"t: expected the time \(a real scalar\) first, as in {}; got an array of shape \(2,\) -- the order changed from {}"

#: calls in the order before the (t, x, u, theta) vocabulary: a clear TypeError, never a swapped number
OLD_ORDER_CASES = [
    ("controller(x, theta, t)", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1)(_X, _TH, 0.0),
     _OLD.format(r"controller\(t, x, theta\)", r"\(x, theta, t\)")),
    ("law controller(x, theta, t)", lambda: pb.CertaintyEquivalentController(law=lambda t, x, th: x[:1], m=1)(_X, _TH, 0.0),
     _OLD.format(r"controller\(t, x, theta\)", r"\(x, theta, t\)")),
    ("open_loop(x, theta, t)", lambda: pb.OpenLoop(np.sin)(_X, _TH, 0.4),
     _OLD.format(r"open_loop\(t, x, theta\)", r"\(x, theta, t\)")),
    ("dynamic_controller(x, theta, t, xc)",
     lambda: pb.DynamicController(lambda t, x, xc, th: xc, lambda t, x, xc, th: xc, n_c=1)(_X, _TH, 0.0, xc=[0.0]),
     _OLD.format(r"dynamic_controller\(t, x, theta, xc=\.\.\.\)", r"\(x, theta, t, xc=\.\.\.\)")),
    ("plant.dynamics(x, u_p, theta)", lambda: circuit.plant.dynamics(_X, np.array([1.0, 15.0]), _TH),
     _OLD.format(r"plant\.dynamics\(t, x, u_p, theta\)", r"\(x, u_p, theta\)")),
    ("plant.output(x, u_p, theta)", lambda: circuit.plant.output(_X, np.array([1.0, 15.0]), _TH),
     _OLD.format(r"plant\.output\(t, x, u_p, theta\)", r"\(x, u_p, theta\)")),
    ("controller(t='0')", lambda: pb.CertaintyEquivalentController(circuit.beta, m=1)("0", _X, _TH),
     r"t: expected the time \(a real scalar\) first.*got str '0'"),
    ("plant.dynamics without theta", lambda: circuit.plant.dynamics(0.0, _X, np.array([1.0, 15.0])),
     r"theta: expected the parameters \(q,\) fourth"),
]


@pytest.mark.parametrize("case, call, match", OLD_ORDER_CASES, ids=[c[0] for c in OLD_ORDER_CASES])
def test_old_argument_order_is_a_clear_type_error(case, call, match):
    with pytest.raises(TypeError, match=match):
        call()


@pytest.mark.parametrize("case, build, exc, match", CONSTRUCTION_CASES, ids=[c[0] for c in CONSTRUCTION_CASES])
def test_construction_rejects(case, build, exc, match):
    with pytest.raises(exc, match=match):
        build()


UPDATE_CASES = [
    ("NaN in y", (np.nan, np.ones(3), 0.01), ValueError, r"y: expected finite"),
    ("inf in omega", (1.0, [1.0, np.inf, 0.0], 0.01), ValueError, r"omega: expected finite"),
    ("omega wrong length", (1.0, np.ones(4), 0.01), ValueError, r"omega: expected shape \(3,\)"),
    ("omega 3-D", (1.0, np.ones((3, 1, 1)), 0.01), ValueError, r"omega: expected shape"),
    ("y length differs from omega columns", (np.ones(2), np.ones((3, 3)), 0.01), ValueError, r"y: expected 3 value"),
    ("dt zero", (1.0, np.ones(3), 0.0), ValueError, r"dt: expected a finite step length > 0"),
    ("dt negative", (1.0, np.ones(3), -1e-3), ValueError, r"dt: expected"),
    ("dt NaN", (1.0, np.ones(3), np.nan), ValueError, r"dt: expected"),
    ("dt string", (1.0, np.ones(3), "0.1"), TypeError, r"dt: expected a positive float, got str"),
]


@pytest.mark.parametrize("case, args, exc, match", UPDATE_CASES, ids=[c[0] for c in UPDATE_CASES])
@pytest.mark.parametrize("kind", ["gd", "gradient"])
def test_update_rejects_and_keeps_state(kind, case, args, exc, match):
    est = gd() if kind == "gd" else pb.GradientEstimator(gamma=1.0, theta0=np.zeros(3))
    before = est.state
    with pytest.raises(exc, match=match):
        est.update(*args)
    assert np.array_equal(est.state, before)


def test_simulate_rejects_explicit_method():
    with pytest.raises(ValueError, match=r"method: 'RK45' is explicit"):
        circuit.simulate("gd", method="RK45", t_final=0.1)


def test_simulate_rejects_mismatched_estimator():
    reg = circuit.pbep(10.0)
    est = pb.GradientEstimator(gamma=1.0, theta0=np.zeros(2))
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1)
    with pytest.raises(ValueError, match=r"estimator: expected a regressor of length p = 3"):
        pb.simulate(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=1.0, sources=[15.0])


def test_simulate_requires_sources_for_plant_with_sources():
    reg = circuit.pbep(10.0)
    est = gd()
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1)
    with pytest.raises(ValueError, match=r"sources: the plant has 1 external source"):
        pb.simulate(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=1.0)


def test_example_rejects_unknown_estimator_and_theta_g0_for_gradient():
    with pytest.raises(ValueError, match=r"estimator: expected one of"):
        circuit.simulate("ls")
    with pytest.raises(ValueError, match=r"theta_g0: only the G\+D"):
        circuit.simulate("gradient", theta_g0=np.zeros(3))
    with pytest.raises(ValueError, match=r"x0: expected shape \(2,\)"):
        circuit.simulate("gd", x0=np.zeros(3), t_final=0.1)


@pytest.mark.parametrize("x0", [np.zeros(3), [0.0], [[0.0], [0.0]]])
def test_wrong_x0_on_a_plant_never_run_is_named(x0):
    """The power-balance consistency check runs before the solver's validation on a plant's first run; a
    malformed ``x0`` there is the solver's clear error, not numpy's reshape message."""
    cp = circuit.plant
    fresh = pb.Plant(cp.f, cp.g, h=cp.h, n=cp.n, m=cp.m, q=cp.q, n_p=cp.n_p)
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1)
    with pytest.raises(ValueError, match=r"x0: expected (a vector of )?shape \(2,\)"):
        pb.simulate(fresh, circuit.pbep(10.0), gd(), ctrl, theta=circuit.THETA, x0=x0, t_final=0.1, sources=[15.0],
                    engine="scipy")
