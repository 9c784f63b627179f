"""Hostile but realistic input across every layer: each case a clear error naming the culprit, or a correct result.

Each row: (label, call, exception type, regex the message must match). The regex names
the argument (or column, key, signal) at fault; a bare numpy/numba message fails the row.
Cases of ``simulate`` and the fast engine: ``tests/test_simulate_hostile.py``; user text
reaching sympy: ``tests/test_no_eval.py``.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import sympy as sp
from numba import njit

import powerbalance as pb
from powerbalance import _validation as V
from powerbalance.examples import circuit

T = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def G3(th):
    return np.array([th[0], th[0] ** 2, th[1]])


@njit(cache=True)
def G3_jit(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def gd(**kw):
    args = dict(G=G3, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3), theta0=np.ones(2))
    args.update(kw)
    return pb.GDEstimator(**args)


def lsd(**kw):
    args = dict(G=G3, T=T, P=np.eye(2), f0=1e3, gamma=50.0, theta0=np.ones(2))
    args.update(kw)
    return pb.LSDEstimator(**args)


def drem(**kw):
    args = dict(G=G3, T=T, P=np.eye(2), a=0.0, gamma=50.0, theta0=np.ones(2))
    args.update(kw)
    return pb.DREMEstimator(**args)


def ngd(**kw):
    args = dict(G=G3, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, mu=1e-2, theta_g0=np.zeros(3), theta0=np.ones(2))
    args.update(kw)
    return pb.NormalizedGDEstimator(**args)


class NaNSet(pb.ConvexSet):
    q = 2

    def contains(self, theta):
        return True

    def project(self, z, W):
        return np.full(2, np.nan)


def _log(n=200, **cols):
    t = np.linspace(0.0, 2.0, n)
    df = pd.DataFrame({"t": t, "q": np.sin(3 * t), "w": 3 * np.cos(3 * t), "u": np.sin(5 * t)})
    for k, v in cols.items():
        df[k] = v
    return df


def _cli(*args):
    r = subprocess.run([sys.executable, "-m", "powerbalance", *args], capture_output=True, text=True, timeout=300)
    if r.returncode == 0:
        return "exit 0"
    if r.returncode != 2 or "Traceback" in r.stderr:
        raise AssertionError(f"CLI: expected exit 2 with a message, got {r.returncode}: {r.stderr[-800:]}")
    raise SystemExit(r.stderr.strip())


def _reg():
    return circuit.pbep(10.0)


def _from_data(x=None, u_p=None, t=None, reg=None):
    reg = reg or _reg()
    t = np.linspace(0, 1, 50) if t is None else t
    x = np.ones((50, 2)) if x is None else x
    u_p = np.ones((50, 2)) if u_p is None else u_p
    return reg.from_data(t, x, u_p)


def _sampled_step(dt):
    s = _reg().sampled()
    s.start(np.ones(2), np.ones(2), np.ones(2))
    return s.step(dt, np.ones(2), np.ones(2), np.ones(2))


x1, x2, u, k, c = sp.symbols("x1 x2 u k c")


def _dm(**over):
    kw = dict(states=[x1, x2], controls=[u], params=[k, c], storage=k * x1 ** 2 / 2 + x2 ** 2 / 2,
              dissipation=c * x2 ** 2, supply=x2 * u, dynamics=[x2, -k * x1 - c * x2 + u], numba=False)
    kw.update(over)
    return pb.DissipativeModel(**kw)


CASES = [
    # -- the validation layer itself
    ("vector complex", lambda: V.as_vector("theta0", [1 + 2j, 0.0]), TypeError, r"theta0: .*complex"),
    ("vector text", lambda: V.as_vector("theta0", "1.0"), TypeError, r"theta0: .*string"),
    ("vector text entries", lambda: V.as_vector("theta0", ["1.0", "2"]), TypeError, r"theta0: .*text"),
    ("vector bools", lambda: V.as_vector("theta0", [True, False]), TypeError, r"theta0: .*boolean"),
    ("vector ragged", lambda: V.as_vector("theta0", [[1.0], [1.0, 2.0]]), TypeError, r"theta0: .*rectangular"),
    ("vector None", lambda: V.as_vector("x0", None), TypeError, r"x0: .*None"),
    ("vector object mix", lambda: V.as_vector("x0", np.array([1.0, "a"], dtype=object)), TypeError, r"x0: .*string"),
    ("scalar text", lambda: V.positive_scalar("gamma", "3"), TypeError, r"gamma: .*string"),
    ("scalar bool", lambda: V.positive_scalar("gamma", True), TypeError, r"gamma: .*boolean"),
    ("scalar complex", lambda: V.positive_scalar("gamma", 2 + 0j), TypeError, r"gamma: .*complex"),
    ("scalar inf", lambda: V.positive_scalar("gamma", np.inf), ValueError, r"gamma: expected finite"),
    ("matrix object", lambda: V.as_matrix("P", [[1.0, None], [0.0, 1.0]], (2, 2)), TypeError, r"P: .*None"),
    ("call returns complex", lambda: V.call_checked("G", lambda th: np.array([1j]), (np.ones(1),), (1,)), TypeError,
     r"G: .*complex"),
    ("call returns text", lambda: V.call_checked("G", lambda th: "1", (np.ones(1),), (1,)), TypeError, r"G: .*string"),
    # -- estimators: construction
    ("theta0 wrong length vs T", lambda: gd(theta0=np.ones(3)), ValueError, r"theta0, T: theta0 has length 3 but T has 2 rows"),
    ("theta_g0 wrong length", lambda: gd(theta_g0=np.zeros(4)), ValueError, r"theta_g0, G: .*theta_g0 of shape \(3,\)"),
    ("lsd theta_g0 wrong length", lambda: lsd(theta_g0=np.zeros(2)), ValueError, r"theta_g0, G: .*theta_g0 of shape \(3,\)"),
    ("empty theta0 gradient", lambda: pb.GradientEstimator(gamma=1.0, theta0=[]), ValueError, r"theta0: .*at least one"),
    ("empty theta0 gd", lambda: gd(theta0=[]), ValueError, r"theta0: .*at least one"),
    ("gamma text", lambda: gd(gamma="50"), TypeError, r"gamma: .*string"),
    ("gamma bool", lambda: gd(gamma=True), TypeError, r"gamma: .*boolean"),
    ("gamma complex", lambda: lsd(gamma=50 + 1j), TypeError, r"gamma: .*complex"),
    ("P complex", lambda: gd(P=np.eye(2) * (1 + 1j)), TypeError, r"P: .*complex"),
    ("T text", lambda: gd(T="identity"), TypeError, r"T: .*string"),
    ("theta0 complex", lambda: gd(theta0=[1 + 1j, 1.0]), TypeError, r"theta0: .*complex"),
    ("G returns NaN at theta0", lambda: gd(G=lambda th: np.array([np.nan, 1.0, 1.0])), ValueError, r"G: .*finite"),
    ("G returns complex", lambda: gd(G=lambda th: np.array([1j, 1.0, 1.0])), TypeError, r"G: .*complex"),
    ("G returns None", lambda: gd(G=lambda th: None), TypeError, r"G: .*None"),
    ("G_jacobian NaN", lambda: gd(G_jacobian=lambda th: np.full((3, 2), np.nan)), ValueError, r"G_jacobian: .*finite"),
    ("lsd f0 negative", lambda: lsd(f0=-1.0), ValueError, r"f0: expected a positive"),
    ("lsd f0 NaN", lambda: lsd(f0=np.nan), ValueError, r"f0: expected finite"),
    ("lsd beta negative", lambda: lsd(beta=-0.1), ValueError, r"beta: expected a non-negative"),
    ("drem a negative", lambda: drem(a=-1.0), ValueError, r"a: expected a non-negative"),
    ("drem mu negative", lambda: drem(mu=-1.0), ValueError, r"mu: expected a non-negative"),
    ("ngd mu negative", lambda: ngd(mu=-1.0), ValueError, r"mu: expected a non-negative"),
    ("projection wrong dimension", lambda: gd(projection=pb.Box([0.0], [1.0])), ValueError, r"projection: .*R\^2"),
    ("projection wrong type", lambda: gd(projection="box"), TypeError, r"projection: expected"),
    ("theta0 outside the box", lambda: gd(projection=pb.Box([2.0, 2.0], [3.0, 3.0])), ValueError,
     r"theta0: expected a point of the projection set"),
    ("box lower >= upper", lambda: pb.Box([1.0], [0.0]), ValueError, r"lower, upper: expected lower < upper"),
    ("box NaN", lambda: pb.Box([np.nan], [1.0]), ValueError, r"lower, upper: .*NaN"),
    ("box text", lambda: pb.Box("0", "1"), TypeError, r"lower: .*string"),
    ("box layer negative", lambda: pb.Box([0.0], [1.0], layer=-1.0), ValueError, r"layer: expected positive"),
    # -- estimators: update
    ("y None", lambda: gd().update(None, np.ones(3), 0.01), TypeError, r"y: .*None"),
    ("y text", lambda: gd().update("1.0", np.ones(3), 0.01), TypeError, r"y: .*string"),
    ("y complex", lambda: gd().update(1 + 1j, np.ones(3), 0.01), TypeError, r"y: .*complex"),
    ("omega complex", lambda: lsd().update(1.0, np.ones(3) * 1j, 0.01), TypeError, r"omega: .*complex"),
    ("omega (3, 0)", lambda: gd().update(np.ones(0), np.ones((3, 0)), 0.01), ValueError, r"omega: .*\(3, 0\)"),
    ("omega square overflows", lambda: lsd().update(1.0, np.full(3, 1e200), 0.01), ValueError,
     r"omega: .*overflow"),
    ("y square overflows", lambda: gd().update(1e300, np.ones(3), 0.01), ValueError, r"y: .*overflow"),
    ("dt inf", lambda: gd().update(1.0, np.ones(3), np.inf), ValueError, r"dt: expected a finite step"),
    ("dt bool", lambda: gd().update(1.0, np.ones(3), True), TypeError, r"dt: .*bool"),
    ("projection returns NaN", lambda: gd(projection=NaNSet()).update(1.0, np.ones(3), 0.01), ValueError,
     r"projection: .*NaN"),
    ("batch decreasing t", lambda: gd().batch([0.0, 0.2, 0.1], np.ones(3), np.ones((3, 3))), ValueError, r"t: .*increasing"),
    ("batch Y rows", lambda: gd().batch([0.0, 0.1, 0.2], np.ones(2), np.ones((3, 3))), ValueError, r"Y, Omega: expected 3 rows"),
    ("batch Omega complex", lambda: gd().batch([0.0, 0.1, 0.2], np.ones(3), np.ones((3, 3)) * 1j), TypeError,
     r"Omega: .*complex"),
    # -- regressions
    ("from_data x extra column", lambda: _from_data(x=np.ones((50, 3))), ValueError, r"x: .*2 column"),
    ("from_data x too few columns", lambda: _from_data(x=np.ones((50, 1))), ValueError, r"x: .*2 column"),
    ("from_data u_p rows", lambda: _from_data(u_p=np.ones((49, 2))), ValueError, r"u_p: .*50"),
    ("from_data NaN x", lambda: _from_data(x=np.where(np.arange(100).reshape(50, 2) == 7, np.nan, 1.0)), ValueError,
     r"x: .*NaN|x: .*finite"),
    ("from_data decreasing t", lambda: _from_data(t=np.linspace(1, 0, 50)), ValueError, r"t: .*increasing"),
    ("from_data complex x", lambda: _from_data(x=np.ones((50, 2)) * 1j), TypeError, r"x: .*complex"),
    ("lre from_data columns", lambda: _from_data(x=np.ones((50, 3)), reg=circuit.standard_lre(10.0)), ValueError,
     r"x: .*2 column"),
    ("sampled dt inf", lambda: _sampled_step(np.inf), ValueError, r"dt: expected a finite step"),
    ("sampled dt text", lambda: _sampled_step("0.1"), TypeError, r"dt: "),
    ("sampled start NaN", lambda: _reg().sampled().start(np.array([np.nan, 1.0]), np.ones(2), np.ones(2)), ValueError,
     r"x0: expected finite"),
    ("sampled start complex", lambda: _reg().sampled().start(np.ones(2) * 1j, np.ones(2), np.ones(2)), TypeError,
     r"x0: .*complex"),
    ("sampled step before start", lambda: _reg().sampled().step(0.1, np.ones(2), np.ones(2), np.ones(2)),
     RuntimeError, r"step: call start"),
    ("filter lam text", lambda: pb.PBEP(circuit.power_balance, "10"), TypeError, r"filter: expected"),
    ("filter lam complex", lambda: pb.PBEP(circuit.power_balance, 10 + 1j), TypeError, r"filter|lam"),
    ("filter den NaN", lambda: pb.PBEP(circuit.power_balance, ([1.0], [1.0, np.nan])), ValueError, r"den: "),
    # -- plant and power balance
    ("plant n bool", lambda: pb.Plant(circuit.f, circuit.g, n=True, m=1, q=2, n_p=2), ValueError, r"n: expected a positive integer"),
    ("plant m float", lambda: pb.Plant(circuit.f, circuit.g, n=2, m=1.5, q=2, n_p=2), ValueError, r"m: expected"),
    ("plant f complex", lambda: pb.Plant(lambda x, th: np.zeros(2) * 1j, circuit.g, n=2, m=1, q=2, n_p=2), TypeError,
     r"f: .*complex"),
    ("power balance theta NaN", lambda: pb.PowerBalance(q=1, n=2, n_p=1, phi_d=lambda x: x[:1], G_d=lambda th: th,
                                                       theta=[np.nan]), ValueError, r"theta: expected finite"),
    ("power balance phi_d text", lambda: pb.PowerBalance(q=1, n=2, n_p=1, phi_d=lambda x: "x", G_d=lambda th: th),
     TypeError, r"phi_d: .*string"),
    # -- symbolic front-end
    ("undefined function", lambda: _dm(storage=sp.Function("h")(x1) * k + x2 ** 2 / 2), ValueError,
     r"storage: uses undefined function.*h"),
    ("complex constant in storage", lambda: _dm(storage=sp.I * k * x1 ** 2), ValueError, r"storage: .*real"),
    ("state listed as param", lambda: _dm(params=[k, x1]), ValueError, r"params: symbol x1 is also listed"),
    ("dynamics wrong length", lambda: _dm(dynamics=[x2]), ValueError, r"dynamics: expected 2"),
    ("check_monotone bad box", lambda: pb.check_monotone(G3, [(1.0, 0.0)]), ValueError, r"box: "),
    # -- identification
    ("identify missing column", lambda: pb.identify("friction", _log().drop(columns="w")), Exception,
     r"'w'"),
    ("identify NaN row", lambda: pb.identify("friction", _log(w=np.where(np.arange(200) == 17, np.nan, 1.0))),
     Exception, r"w.*row 17|row 17.*w"),
    ("identify unknown method", lambda: pb.identify("friction", _log(), method="magic"), ValueError, r"method: "),
    ("identify data list", lambda: pb.identify("friction", [1, 2, 3]), TypeError, r"data: "),
    ("identify missing file", lambda: pb.identify("friction", "/nonexistent/log.csv"), Exception, r"log.csv"),
    ("identify bad columns", lambda: pb.identify("friction", _log(), columns={"nope": "q"}), Exception, r"columns: .*nope"),
    ("load_model missing", lambda: pb.load_model("/nonexistent/m.toml"), Exception, r"m.toml"),
    ("load_model unknown name", lambda: pb.load_model("nosuchmodel"), Exception, r"nosuchmodel"),
    # -- inputs and noise
    ("OpenLoop table decreasing", lambda: pb.OpenLoop(pd.DataFrame({"t": [0.0, 2.0, 1.0], "u": [0.0, 1.0, 2.0]})
                                                       .set_index("t")), ValueError, r"t|increasing"),
    ("OpenLoop wrong type", lambda: pb.OpenLoop("sin(t)"), TypeError, r"u: "),
    ("multisine negative band", lambda: pb.multisine(10.0, band=(-1.0, 5.0), amplitude=1.0), ValueError, r"band"),
    ("multisine band reversed", lambda: pb.multisine(10.0, band=(5.0, 1.0), amplitude=1.0), ValueError, r"band"),
    ("noise sigma negative", lambda: pb.BandLimitedNoise([-0.1], t_final=1.0, seed=0), ValueError, r"sigma"),
    ("noise rate zero", lambda: pb.BandLimitedNoise([0.1], t_final=1.0, rate=0.0, seed=0), ValueError, r"rate"),
    # -- examples
    ("example t_final negative", lambda: circuit.simulate("lsd", t_final=-1.0), ValueError, r"t_final: "),
    ("example theta0 length", lambda: circuit.simulate("lsd", theta0=[1.0, 2.0, 3.0], t_final=0.1), ValueError,
     r"theta0, T: theta0 has length 3"),
    ("example lam zero", lambda: circuit.simulate("lsd", lam=0.0, t_final=0.1), ValueError, r"lam: "),
    # -- CLI
    ("cli identify missing model", lambda: _cli("identify", "--model", "/nonexistent.toml", "--data", "/x.csv"),
     SystemExit, r"nonexistent"),
    ("cli make-log unknown rig", lambda: _cli("make-log", "nosuchrig", "--out", "/tmp/never.csv"), SystemExit,
     r"nosuchrig"),
]


@pytest.mark.parametrize("label,call,exc,match", CASES, ids=[c[0] for c in CASES])
def test_hostile_input(label, call, exc, match):
    with pytest.raises(exc, match=match) as info:
        call()
    msg = str(info.value)
    assert len(msg) < 2000, f"{label}: message too long ({len(msg)} chars)"


def test_table_size():
    assert len(CASES) >= 80


def test_update_failure_keeps_state():
    est = lsd()
    before = est.state
    for y, om in ((1e300, np.ones(3)), (1.0, np.full(3, 1e200)), (None, np.ones(3))):
        with pytest.raises((TypeError, ValueError)):
            est.update(y, om, 0.01)
        assert np.array_equal(est.state, before)


def test_singular_plant_stops_on_the_evaluation_budget():
    """A finite-time blow-up is not integrated for ever: status -2 and a message once max_nfev is spent."""
    def f(x, th):
        return np.array([1.0 / (1.0 - x[0]), 0.0])

    plant = pb.Plant(f, circuit.g, n=2, m=1, q=2, n_p=2)
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1)
    with pytest.warns(pb.PowerBalanceMismatchWarning):          # the circuit's power balance on another plant
        r = pb.simulate(plant, circuit.pbep(10.0), gd(), ctrl, theta=circuit.THETA, x0=[0.0, 0.0], t_final=2.0,
                        sources=[15.0], stall=None, max_nfev=20000)
    assert r.status == -2 and not r.success and "max_nfev" in r.message


@pytest.mark.parametrize("label,bad,exc,match", [
    ("controller raises", lambda x, th, t: 1.0 / 0.0 if t > 0.05 else np.array([0.0]), ArithmeticError,
     r"beta \(controller\) raised ZeroDivisionError"),
    ("controller returns complex", lambda x, th, t: np.array([1.0 + 1.0j]), TypeError, r"beta \(controller\): .*complex"),
    ("controller returns text", lambda x, th, t: "1.0", TypeError, r"beta \(controller\): .*string"),
    ("controller returns None", lambda x, th, t: None, TypeError, r"beta \(controller\): .*None"),
])
def test_controller_values_checked_at_run_time(label, bad, exc, match):
    ctrl = pb.CertaintyEquivalentController(bad, m=1)
    with pytest.raises(exc, match=match):
        pb.simulate(circuit.plant, circuit.pbep(10.0), gd(), ctrl, theta=circuit.THETA, x0=[0.0, 0.0],
                    t_final=0.2, sources=[15.0], stall=None)


def test_recover_of_the_wrong_shape_is_named():
    ctrl = pb.CertaintyEquivalentController(circuit.beta, m=1, recover=lambda est: est[:1])
    with pytest.raises(ValueError, match=r"recover: the controller needs theta of shape \(2,\)"):
        pb.simulate(circuit.plant, circuit.pbep(10.0), gd(), ctrl, theta=circuit.THETA, x0=[0.0, 0.0],
                    t_final=0.2, sources=[15.0], stall=None)
