"""Independent hostile-input table for powerbalance.

Usage:
    python hostile.py run            # run every case (grouped in child processes with a watchdog)
    python hostile.py child G I OUT  # internal: run group G from case index I, append JSON lines to OUT
    python hostile.py table          # rebuild table.md from results.jsonl
    python hostile.py one ID         # run a single case in-process and print the record

Each case is a function returning a value (checked by its `check`) or raising.
Auto-classification (reviewed by hand afterwards, see OVERRIDES):
  * exception of an "unexpected" type (IndexError, KeyError, AttributeError, LinAlgError, numba errors,
    ZeroDivisionError, OverflowError, MemoryError, ...) -> CRASH
  * other exception: CLEAR when the message contains every keyword of `expect`, else MISLEADING
  * returned value: the case's `check(value)` returns (class, summary)
  * marker file of a payload present afterwards -> EXECUTED
  * no progress for HANG_S seconds -> CRASH (hang)
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

REVIEW = Path("/tmp/review")
DATA = REVIEW / "data"
OUT = REVIEW / "results.jsonl"
PY = sys.executable
HANG_S = 75

CASES = []


def case(layer, desc, expect=(), check=None, marker=None):
    def deco(fn):
        CASES.append(dict(id=f"{len(CASES) + 1:03d}", layer=layer, desc=desc, fn=fn, expect=tuple(expect),
                          check=check, marker=marker))
        return fn
    return deco


def marker_path(name):
    return REVIEW / f"PWNED_{name}"


def payload_os(name):
    return f"__import__('os').system('touch {marker_path(name)}')"


def payload_open(name):
    return f"open('{marker_path(name)}', 'w')"


# ----------------------------------------------------------------------------------------------- fixtures
_cache = {}


def pb():
    import powerbalance
    return powerbalance


def circuit():
    from powerbalance.examples import circuit as c
    return c


def ph():
    from powerbalance.examples import ph_lti as p
    return p


T_C = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]


def gd_kw(**kw):
    c = circuit()
    base = dict(G=c.G, T=T_C, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3), theta0=[0.5, 0.5])
    base.update(kw)
    return base


def lsd_kw(**kw):
    c = circuit()
    base = dict(G=c.G, T=T_C, P=np.eye(2), f0=1e4, gamma=50.0, theta0=[0.5, 0.5])
    base.update(kw)
    return base


def G_py(th):
    return np.array([th[0], th[0] ** 2, th[1]])


def exact_data(N=2000, seed=0, theta=(1.0, 1.5)):
    rng = np.random.default_rng(seed)
    om = rng.uniform(0.2, 2.0, size=(N, 3))
    y = om @ G_py(np.array(theta))
    return om, y


# --- a small 1-state plant written in plain Python: theta1 x' = -theta2 x + u; S = theta1 x^2/2, d = theta2 x^2,
#     s = u x.  G = (theta1, theta2), T = I, P = I.
def mini_parts(f=None, beta=None):
    P = pb()
    f = f or (lambda x, th: np.array([-th[1] * x[0] / th[0]]))
    g = lambda x, th: np.array([[1.0 / th[0]]])
    plant = P.Plant(f, g, n=1, m=1, q=2, h=lambda x, th: np.array([x[0]]), theta=[1.0, 2.0])
    pbal = P.PowerBalance(q=2, n=1, n_p=1, b_s=lambda x, u, y: u[0] * y[0], phi_S=lambda x: np.array([0.5 * x[0] ** 2]),
                          G_S=lambda th: np.array([th[0]]), phi_d=lambda x: np.array([x[0] ** 2]),
                          G_d=lambda th: np.array([th[1]]), theta=[1.0, 2.0])
    reg = P.PBEP(pbal, 10.0)
    est = P.LSDEstimator(G=lambda th: np.array([th[0], th[1]]), T=np.eye(2), P=np.eye(2), f0=1e4, gamma=20.0,
                         theta0=[0.5, 0.5])
    beta = beta or (lambda x, th, t: np.array([2.0 * np.sin(3.0 * t) - x[0]]))
    ctrl = P.CertaintyEquivalentController(beta, m=1)
    return plant, reg, est, ctrl


def mini_sim(plant=None, reg=None, est=None, ctrl=None, **kw):
    p, r, e, c = mini_parts()
    opts = dict(theta=[1.0, 2.0], x0=[0.1], t_final=2.0, n_points=201)
    opts.update(kw)
    return pb().simulate(plant or p, reg or r, est or e, ctrl or c, **opts)


def circuit_sim(**kw):
    c = circuit()
    P = pb()
    reg = c.pbep(10.0)
    est = P.LSDEstimator(**lsd_kw())
    ctrl = P.CertaintyEquivalentController(c.beta, m=1, x_star=c.X_STAR)
    opts = dict(theta=c.THETA, x0=[0.0, 0.0], t_final=1.0, sources=[15.0], n_points=101)
    opts.update(kw)
    return P.simulate(kw.pop("plant", c.plant), reg, est, ctrl, **opts)


def duffing_model():
    if "duff" not in _cache:
        _cache["duff"] = pb().load_model("duffing", numba=False)
    return _cache["duff"]


def duffing_log():
    if "log" not in _cache:
        from powerbalance.examples import rigs
        _cache["log"] = rigs.make_log("duffing", t_final=20.0, rate=100.0)
    return _cache["log"].copy()


def write(name, text, mode="w"):
    DATA.mkdir(parents=True, exist_ok=True)
    p = DATA / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(textwrap.dedent(text))
    return p


DUFF_TOML = """\
states = ["q", "v"]
inputs = ["u"]
params = ["m", "k", "k3", "c"]
storage = "m*v**2/2 + k*q**2/2 + k3*q**4/4"
dissipation = "c*v**2"
supply = "u*v"
dynamics = ["v", "(u - c*v - k*q - k3*q**3)/m"]
[bounds]
m = [0.0, inf]
"""


def toml_with(**repl):
    """The Duffing model file with some lines replaced (key -> full line, or None to drop)."""
    lines = DUFF_TOML.splitlines()
    out = []
    for ln in lines:
        key = ln.split("=")[0].strip()
        if key in repl:
            if repl[key] is not None:
                out.append(repl[key])
            continue
        out.append(ln)
    return "\n".join(out) + "\n"


def load_toml(name, text, **kw):
    return pb().load_model(write(name, text), numba=False, **kw)


def cli(*args, timeout=120):
    r = subprocess.run([PY, "-m", "powerbalance", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, cwd=str(REVIEW))
    return r


# ----------------------------------------------------------------------------------------------- checks
def finite(a):
    return bool(np.all(np.isfinite(np.asarray(a, dtype=float))))


def chk_sim_ok(theta=None, tol=None):
    """A run that should succeed: status 0, finite outputs (and close to theta if given)."""
    def check(r):
        s = f"status={r.status} msg={r.message[:80]!r} theta_hat[-1]={np.round(r.theta_hat[-1], 4).tolist()}"
        if r.status < 0 or not finite(r.x) or not finite(r.theta_hat):
            return "SILENT" if r.status >= 0 else "CLEAR", s
        if theta is not None and np.max(np.abs(r.theta_hat[-1] - np.asarray(theta))) > tol:
            return "SILENT", s + f" (expected ~{theta})"
        return "CORRECT", s
    return check


def chk_sim_fail(*words):
    """A run that must fail: status < 0 with a message naming the signal."""
    def check(r):
        s = (f"status={r.status} success={r.success} msg={r.message[:150]!r} t_end={r.t[-1] if r.t.size else None}"
             f" finite_x={finite(r.x)}")
        if r.status >= 0:
            return "SILENT", "success reported: " + s
        if all(w.lower() in r.message.lower() for w in words):
            return "CLEAR", s
        return "MISLEADING", s
    return check


def chk_value(pred, describe=repr):
    def check(v):
        try:
            ok = pred(v)
        except Exception as exc:  # noqa: BLE001
            return "SILENT", f"check failed: {type(exc).__name__}: {exc}"
        return ("CORRECT" if ok else "SILENT"), describe(v)[:200]
    return check


def chk_cli(*words, rc_nonzero=True):
    def check(r):
        err = (r.stderr or "").strip()
        last = err.splitlines()[-1] if err else (r.stdout.strip().splitlines() or [""])[-1]
        s = f"rc={r.returncode} last line: {last[:150]!r}"
        if "Traceback" in err:
            exc_line = last
            return ("CRASH" if any(k in exc_line for k in ("IndexError", "KeyError", "AttributeError",
                                                              "UnboundLocalError", "LinAlgError")) else
                    "MISLEADING"), s + " (Python traceback printed)"
        if rc_nonzero and r.returncode == 0:
            return "SILENT", s + " (exit code 0)"
        if all(w.lower() in (err + r.stdout).lower() for w in words):
            return "CLEAR", s
        return "MISLEADING", s
    return check


# ================================================================================================ CASES
# ------------------------------------------------------------------ estimators: construction
@case("estimator-ctor", "GDEstimator gamma_g=0", ["gamma_g", "positive"])
def _():
    return pb().GDEstimator(**gd_kw(gamma_g=0.0))


@case("estimator-ctor", "GDEstimator gamma='50' (string)", ["gamma", "string"])
def _():
    return pb().GDEstimator(**gd_kw(gamma="50"))


@case("estimator-ctor", "GDEstimator gamma=True (bool)", ["gamma", "bool"])
def _():
    return pb().GDEstimator(**gd_kw(gamma=True))


@case("estimator-ctor", "GDEstimator theta0=[0.5+1j, 0.5] (complex)", ["theta0", "complex"])
def _():
    return pb().GDEstimator(**gd_kw(theta0=[0.5 + 1j, 0.5]))


@case("estimator-ctor", "GDEstimator theta0=[nan, 0.5]", ["theta0", "finite"])
def _():
    return pb().GDEstimator(**gd_kw(theta0=[np.nan, 0.5]))


@case("estimator-ctor", "GDEstimator T transposed (3, 2)", ["T", "(2, 3)"])
def _():
    return pb().GDEstimator(**gd_kw(T=np.array(T_C).T))


@case("estimator-ctor", "GDEstimator P = diag(1, -1) (indefinite)", ["P", "positive definite"])
def _():
    return pb().GDEstimator(**gd_kw(P=np.diag([1.0, -1.0])))


@case("estimator-ctor", "GDEstimator P non-symmetric [[1, 1], [0, 1]]", ["P", "symmetric"])
def _():
    return pb().GDEstimator(**gd_kw(P=[[1.0, 1.0], [0.0, 1.0]]))


@case("estimator-ctor", "GDEstimator theta_g0 of length 2 for p = 3", ["theta_g0", "3"])
def _():
    return pb().GDEstimator(**gd_kw(theta_g0=np.zeros(2)))


@case("estimator-ctor", "GDEstimator G = log(theta) with theta0 = (0, 0.5) -> -inf at theta0", ["G", "finite"])
def _():
    return pb().GDEstimator(**gd_kw(G=lambda th: np.array([np.log(th[0]), th[0], th[1]]), theta0=[0.0, 0.5]))


@case("estimator-ctor", "GDEstimator G given as a list (not callable)", ["G", "callable"])
def _():
    return pb().GDEstimator(**gd_kw(G=[1.0, 1.0, 1.5]))


@case("estimator-ctor", "GDEstimator misspelt keyword gama=50", ["gama"])
def _():
    kw = gd_kw()
    kw["gama"] = kw.pop("gamma")
    return pb().GDEstimator(**kw)


@case("estimator-ctor", "LSDEstimator f0=inf", ["f0", "finite"])
def _():
    return pb().LSDEstimator(**lsd_kw(f0=np.inf))


@case("estimator-ctor", "LSDEstimator forgetting beta=-0.1", ["beta", "non-negative"])
def _():
    return pb().LSDEstimator(**lsd_kw(beta=-0.1))


@case("estimator-ctor", "DREMEstimator a=-1", ["a", "non-negative"])
def _():
    c = circuit()
    return pb().DREMEstimator(G=c.G, T=T_C, P=np.eye(2), a=-1.0, gamma=50.0, theta0=[0.5, 0.5])


@case("estimator-ctor", "NormalizedGDEstimator mu='1' (string)", ["mu", "string"])
def _():
    c = circuit()
    return pb().NormalizedGDEstimator(G=c.G, T=T_C, P=np.eye(2), gamma_g=1e4, mu="1", gamma=50.0,
                                      theta_g0=np.zeros(3), theta0=[0.5, 0.5])


@case("estimator-ctor", "GradientEstimator theta0=[] (empty)", ["theta0", "empty"])
def _():
    return pb().GradientEstimator(gamma=30.0, theta0=[])


@case("estimator-ctor", "GDEstimator theta0 2-D [[0.5, 0.5]]", ["theta0", "shape"])
def _():
    return pb().GDEstimator(**gd_kw(theta0=[[0.5, 0.5]]))


@case("estimator-ctor", "GDEstimator G_jacobian returning (2, 3) instead of (3, 2)", ["G_jacobian", "(3, 2)"])
def _():
    return pb().GDEstimator(**gd_kw(G_jacobian=lambda th: np.zeros((2, 3))))


@case("estimator-ctor", "LSDEstimator projection Box of dimension 3 for q = 2", ["projection", "R^2"])
def _():
    P = pb()
    return P.LSDEstimator(**lsd_kw(projection=P.Box([0, 0, 0], [1, 1, 1])))


@case("estimator-ctor", "LSDEstimator theta0 outside its projection box", ["theta0", "projection"])
def _():
    P = pb()
    return P.LSDEstimator(**lsd_kw(theta0=[20.0, 0.5], projection=P.Box([0.1, 0.1], [10.0, 10.0])))


@case("estimator-ctor", "Box(lower=[1, 0], upper=[0, 1]) lower > upper", ["lower", "upper"])
def _():
    return pb().Box([1.0, 0.0], [0.0, 1.0])


@case("estimator-ctor", "Box(lower=['0', '0'], upper=[1, 1]) strings", ["lower", "text"])
def _():
    return pb().Box(["0", "0"], [1.0, 1.0])


@case("estimator-ctor", "GDEstimator gamma_g=gamma=1e300 then 5 exact updates (huge gains)",
      check=chk_value(lambda v: finite(v) and np.allclose(v[-1], [1.0, 1.5], atol=1e-6),
                      lambda v: f"estimates {np.round(v, 4).tolist()}"))
def _():
    est = pb().GDEstimator(**gd_kw(gamma_g=1e300, gamma=1e300))
    om, y = exact_data(5)
    out = [est.update(y[k], om[k], 1e-3) for k in range(5)]
    return np.array(out)


# ------------------------------------------------------------------ estimators: update / batch
def fresh_lsd():
    return pb().LSDEstimator(**lsd_kw())


@case("estimator-update", "update dt=0", ["dt", "> 0"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0, 1.0], 0.0)


@case("estimator-update", "update dt=-1e-3 (negative step)", ["dt", "> 0"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0, 1.0], -1e-3)


@case("estimator-update", "update dt='0.001' (string)", ["dt", "str"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0, 1.0], "0.001")


@case("estimator-update", "update dt=True (bool)", ["dt", "bool"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0, 1.0], True)


@case("estimator-update", "update dt=np.array([1e-3, 1e-3]) (array step)", ["dt"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0, 1.0], np.array([1e-3, 1e-3]))


@case("estimator-update", "update omega of length 2 for p = 3", ["omega", "(3,)"])
def _():
    return fresh_lsd().update(1.0, [1.0, 1.0], 1e-3)


@case("estimator-update", "update omega transposed (1, 3) instead of (3,) / (3, 1)", ["omega", "(3, m)"])
def _():
    return fresh_lsd().update(1.0, np.ones((1, 3)), 1e-3)


@case("estimator-update", "update y complex 1+2j", ["y", "complex"])
def _():
    return fresh_lsd().update(1 + 2j, [1.0, 1.0, 1.0], 1e-3)


@case("estimator-update", "update y='3.5' (string)", ["y", "string"])
def _():
    return fresh_lsd().update("3.5", [1.0, 1.0, 1.0], 1e-3)


@case("estimator-update", "update omega with inf, state unchanged afterwards", ["omega", "finite"])
def _():
    est = fresh_lsd()
    s0 = est.state
    try:
        est.update(1.0, [1.0, np.inf, 1.0], 1e-3)
    except Exception:
        if not np.array_equal(s0, est.state):
            raise AssertionError("state changed by a refused update") from None
        raise
    return est.theta_hat


@case("estimator-update", "update omega entries 1e300 (overflow of |Omega|^2)", ["omega", "overflow"])
def _():
    return fresh_lsd().update(1.0, [1e300, 1.0, 1.0], 1e-3)


@case("estimator-update", "update y of 2 values with omega (3,)", ["y", "omega"])
def _():
    return fresh_lsd().update([1.0, 2.0], [1.0, 1.0, 1.0], 1e-3)


@case("estimator-update", "update y=None", ["y", "None"])
def _():
    return fresh_lsd().update(None, [1.0, 1.0, 1.0], 1e-3)


@case("estimator-update", "update G+D omega=[] (empty)", ["omega", "(3,)"])
def _():
    return pb().GDEstimator(**gd_kw()).update(0.0, [], 1e-3)


@case("estimator-update", "LS+D 2000 exact updates (dt=1e-3) on y = Omega^T G(1, 1.5): converges",
      check=chk_value(lambda v: np.allclose(v, [1.0, 1.5], atol=1e-3), lambda v: f"theta_hat={np.round(v, 6).tolist()}"))
def _():
    est = fresh_lsd()
    om, y = exact_data()
    for k in range(len(y)):
        th = est.update(float(y[k]), om[k], 1e-3)
    return th


@case("estimator-update", "G+D update with G = sqrt(theta) driven to theta < 0 by an inconsistent y",
      ["G"])
def _():
    G = lambda th: np.array([np.sqrt(th[0]), th[0], th[1]])
    est = pb().GDEstimator(**gd_kw(G=G, theta0=[0.01, 0.5], gamma=1e4))
    rng = np.random.default_rng(1)
    for k in range(3000):
        om = rng.uniform(0.2, 2.0, 3)
        est.update(-50.0, om, 1e-2)
    return est.theta_hat


@case("estimator-update", "Gradient update with gamma=1e300 (huge gain): exact step = projection on y = omega^T Theta",
      check=chk_value(lambda v: abs(v[0] - v[1]) < 1e-9 * abs(v[1]) and finite(v[2]),
                      lambda v: f"omega^T Theta = {v[0]:.12g}, y = {v[1]:.12g}, Theta = {np.round(v[2], 4).tolist()}"))
def _():
    est = pb().GradientEstimator(gamma=1e300, theta0=np.zeros(3))
    om, y = exact_data(3)
    for k in range(3):
        th = est.update(y[k], om[k], 1e-3)
    return (float(om[2] @ th), float(y[2]), th)


@case("estimator-update", "batch t decreasing", ["t", "increasing"])
def _():
    om, y = exact_data(5)
    return fresh_lsd().batch([0, 0.2, 0.1, 0.3, 0.4], y, om)


@case("estimator-update", "batch t contains NaN", ["t"])
def _():
    om, y = exact_data(5)
    return fresh_lsd().batch([0, 0.1, np.nan, 0.3, 0.4], y, om)


@case("estimator-update", "batch Y of 4 rows with t of 5", ["Y", "5"])
def _():
    om, y = exact_data(5)
    return fresh_lsd().batch(np.arange(5) * 0.1, y[:4], om)


@case("estimator-update", "batch Omega transposed (3, N) instead of (N, 3)", ["Omega"])
def _():
    om, y = exact_data(5)
    return fresh_lsd().batch(np.arange(5) * 0.1, y, om.T)


@case("estimator-update", "state setter with a complex vector", ["state", "complex"],
      check=chk_value(lambda v: False, lambda v: f"accepted; imaginary part dropped, state now real: {v[-2:].tolist()}"))
def _():
    est = fresh_lsd()
    est.state = est.state + 1j
    return est.state


# ------------------------------------------------------------------ regressions
@case("regression", "PBEP filter=0", ["lam", "positive"])
def _():
    return circuit().pbep(0.0)


@case("regression", "PBEP filter=-10 (unstable)", ["lam"])
def _():
    return circuit().pbep(-10.0)


@case("regression", "PBEP filter='10' (string)", ["filter", "str"])
def _():
    return circuit().pbep("10")


@case("regression", "PBEP filter=True (bool)", ["filter", "bool"])
def _():
    return circuit().pbep(True)


@case("regression", "PBEP filter=([1, 0], [1, 1]) improper (deg num = deg den)", ["strictly proper"])
def _():
    return circuit().pbep(([1.0, 0.0], [1.0, 1.0]))


@case("regression", "PBEP filter=([1], [1, -1]) unstable denominator", ["den", "stable"])
def _():
    return circuit().pbep(([1.0], [1.0, -1.0]))


@case("regression", "PBEP filter=([1], [0, 0]) zero denominator", ["den"])
def _():
    return circuit().pbep(([1.0], [0.0, 0.0]))


@case("regression", "PBEP(power_balance=Plant)", ["power_balance", "PowerBalance"])
def _():
    c = circuit()
    return pb().PBEP(c.plant, 10.0)


@case("regression", "StandardLRE n=2.7 (float state dimension)", ["n", "integer"],
      check=chk_value(lambda v: False, lambda v: f"accepted; n silently truncated to {v.n}"))
def _():
    c = circuit()
    return pb().StandardLRE(w_f=c.w_f, phi_g=c.phi_g, C=c.C, n=2.7, n_p=2, n_w=3, q=2, filter=10.0, theta=c.THETA)


@case("regression", "StandardLRE n='2' (string state dimension)", ["n"],
      check=chk_value(lambda v: False, lambda v: f"accepted; string converted to n = {v.n!r}"))
def _():
    c = circuit()
    return pb().StandardLRE(w_f=c.w_f, phi_g=c.phi_g, C=c.C, n="2", n_p=2, n_w=3, q=2, filter=10.0, theta=c.THETA)


def circ_log(N=200, tf=2.0):
    r = circuit_sim(t_final=tf, n_points=N)
    u_p = np.column_stack([r.u[:, 0], np.full(len(r.t), 15.0)])
    y_p = np.column_stack([np.zeros(len(r.t)), r.x[:, 0]])
    return r.t, r.x, u_p, y_p


@case("regression", "from_data on a simulated circuit log: Y = Omega^T G(theta)",
      check=chk_value(lambda v: v < 1e-3, lambda v: f"max |Y - Omega^T G| / max|Y| = {v:.3g}"))
def _():
    c = circuit()
    t, x, u, y = circ_log()
    Y, Om = c.pbep(10.0).from_data(t, x, u, y)
    res = Y[:, 0] - Om[:, :, 0] @ c.G(c.THETA)
    return float(np.max(np.abs(res)) / np.max(np.abs(Y)))


@case("regression", "from_data t decreasing", ["t", "increasing"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data(t[::-1], x, u, y)


@case("regression", "from_data duplicated time stamp", ["t"])
def _():
    t, x, u, y = circ_log(50)
    t = t.copy()
    t[10] = t[9]
    return circuit().pbep(10.0).from_data(t, x, u, y)


@case("regression", "from_data x transposed (2, N)", ["x"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data(t, x.T, u, y)


@case("regression", "from_data u_p 1-D for n_p = 2", ["u_p", "2"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data(t, x, u[:, 0], y)


@case("regression", "from_data x with a NaN row", ["x", "row"])
def _():
    t, x, u, y = circ_log(50)
    x = x.copy()
    x[17] = np.nan
    return circuit().pbep(10.0).from_data(t, x, u, y)


@case("regression", "from_data complex x", ["x", "complex"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data(t, x + 0j, u, y)


@case("regression", "from_data x = 1e300 at one row (squares overflow)", ["row"])
def _():
    t, x, u, y = circ_log(50)
    x = x.copy()
    x[20, 1] = 1e300
    return circuit().pbep(10.0).from_data(t, x, u, y)


@case("regression", "from_data with a single sample", ["t"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data(t[:1], x[:1], u[:1], y[:1])


@case("regression", "from_data empty arrays", ["t"])
def _():
    return circuit().pbep(10.0).from_data([], np.zeros((0, 2)), np.zeros((0, 2)))


@case("regression", "from_data t given as strings", ["t"])
def _():
    t, x, u, y = circ_log(50)
    return circuit().pbep(10.0).from_data([str(v) for v in t], x, u, y)


@case("regression", "sampled().step before start", ["start"])
def _():
    return circuit().pbep(10.0).sampled().step(1e-3, [0, 0], [1, 15], [0, 0])


@case("regression", "sampled().start with x0 of 3 values", ["x", "2"])
def _():
    return circuit().pbep(10.0).sampled().start([0, 0, 0], [1, 15], [0, 0])


@case("regression", "sampled().step dt=-1e-3", ["dt", "> 0"])
def _():
    s = circuit().pbep(10.0).sampled()
    s.start([0, 0], [1, 15], [0, 0])
    return s.step(-1e-3, [0, 0], [1, 15], [0, 0])


@case("regression", "sampled().step with NaN in u_p (port unused by the circuit's PBEP)", ["u_p", "finite"],
      check=chk_value(lambda v: False, lambda v: f"accepted (start() refuses NaN, step() does not): Y={v[0].tolist()}"))
def _():
    s = circuit().pbep(10.0).sampled()
    s.start([0, 0], [1, 15], [0, 0])
    return s.step(1e-3, [0, 0], [np.nan, 15], [0, 0])


@case("regression", "sampled().step dt=True (bool)", ["dt", "bool"],
      check=chk_value(lambda v: False, lambda v: f"accepted as dt = 1.0 (estimator.update refuses bools): Y={v[0].tolist()}"))
def _():
    s = circuit().pbep(10.0).sampled()
    s.start([0, 0], [1, 15], [0, 0])
    return s.step(True, [0.1, 0.1], [1, 15], [0, 0.1])


@case("regression", "sampled() start/step matches from_data on a log",
      check=chk_value(lambda v: v < 1e-9, lambda v: f"max |Omega_sampled - Omega_from_data| = {v:.3g}"))
def _():
    c = circuit()
    t, x, u, y = circ_log(60)
    reg = c.pbep(10.0)
    Y, Om = reg.from_data(t, x, u, y)
    s = reg.sampled()
    out = [s.start(x[0], u[0], y[0])[1]]
    for k in range(1, len(t)):
        out.append(s.step(t[k] - t[k - 1], x[k], u[k], y[k])[1])
    return float(np.max(np.abs(np.array(out) - Om)))


# ------------------------------------------------------------------ plant and power balance
def _f2(x, th):
    return np.array([0.0, -x[1]])


def _g2(x, th):
    return np.eye(2)[:, :1]


@case("plant", "Plant n=0", ["n", "positive integer"])
def _():
    return pb().Plant(_f2, _g2, n=0, m=1, q=1)


@case("plant", "Plant n=2.0 (float)", ["n", "integer"])
def _():
    return pb().Plant(_f2, _g2, n=2.0, m=1, q=1)


@case("plant", "Plant f returns shape (3,) for n = 2", ["f", "(2,)"])
def _():
    return pb().Plant(lambda x, th: np.zeros(3), _g2, n=2, m=1, q=1)


@case("plant", "Plant g returns (2,) instead of (2, 1)", ["g", "(2, 1)"])
def _():
    return pb().Plant(_f2, lambda x, th: np.zeros(2), n=2, m=1, q=1)


@case("plant", "Plant f is a numpy array, not a function", ["f", "callable"])
def _():
    return pb().Plant(np.zeros(2), _g2, n=2, m=1, q=1)


@case("plant", "Plant f raises KeyError inside (user bug)", ["f"])
def _():
    return pb().Plant(lambda x, th: {}["a"], _g2, n=2, m=1, q=1)


@case("plant", "Plant n_p=1 < m=2", ["n_p", "m"])
def _():
    return pb().Plant(_f2, lambda x, th: np.zeros((2, 2)), n=2, m=2, q=1, n_p=1)


@case("plant", "Plant probe theta of length 3 for q = 1", ["theta", "(1,)"])
def _():
    return pb().Plant(_f2, _g2, n=2, m=1, q=1, theta=[1, 2, 3])


@case("plant", "Plant f returns strings", ["f"])
def _():
    return pb().Plant(lambda x, th: np.array(["a", "b"]), _g2, n=2, m=1, q=1)


@case("plant", "Plant g(x) singular at x = 0 (1/x): allowed at the probe (finite=False)",
      check=chk_value(lambda v: v is not None, lambda v: f"constructed {type(v).__name__}"))
def _():
    with np.errstate(all="ignore"):
        return pb().Plant(_f2, lambda x, th: np.array([[1.0 / x[0]], [0.0]]), n=2, m=1, q=1)


@case("powerbalance", "PowerBalance phi_S without G_S", ["G_S"])
def _():
    return pb().PowerBalance(q=1, n=2, n_p=1, phi_S=lambda x: x)


@case("powerbalance", "PowerBalance with no parameterised term", ["at least one"])
def _():
    return pb().PowerBalance(q=1, n=2, n_p=1, b_S=lambda x: 0.0)


@case("powerbalance", "PowerBalance p=1 < q=2", ["p", "q"])
def _():
    return pb().PowerBalance(q=2, n=2, n_p=1, phi_d=lambda x: np.array([x[1] ** 2]), G_d=lambda th: np.array([th[0]]))


@case("powerbalance", "PowerBalance phi_d returns 2 values but G_d 1", ["phi_d", "(1,)"])
def _():
    return pb().PowerBalance(q=1, n=2, n_p=1, phi_d=lambda x: x ** 2, G_d=lambda th: np.array([th[0]]))


@case("powerbalance", "PowerBalance b_s returns a vector instead of a scalar", ["b_s"])
def _():
    return pb().PowerBalance(q=1, n=2, n_p=1, b_s=lambda x, u, y: np.zeros(3), phi_d=lambda x: np.array([x[1] ** 2]),
                             G_d=lambda th: np.array([th[0]]))


@case("powerbalance", "PowerBalance G_d returns a complex value", ["G_d", "complex"])
def _():
    return pb().PowerBalance(q=1, n=2, n_p=1, phi_d=lambda x: np.array([x[1] ** 2]),
                             G_d=lambda th: np.array([th[0] + 1j]))


@case("powerbalance", "PowerBalance q='1' (string)", ["q"])
def _():
    return pb().PowerBalance(q="1", n=2, n_p=1, phi_d=lambda x: np.array([x[1] ** 2]), G_d=lambda th: np.array([th[0]]))


# ------------------------------------------------------------------ simulate (scipy)
@case("simulate", "pb.simulate circuit LS+D t_final=1: converges",
      check=chk_sim_ok(theta=[1.0, 1.5], tol=2e-2))
def _():
    return circuit_sim(t_final=1.0)


@case("simulate", "t_final=0", ["t_final", "positive"])
def _():
    return circuit_sim(t_final=0.0)


@case("simulate", "t_final=nan", ["t_final", "finite"])
def _():
    return circuit_sim(t_final=np.nan)


@case("simulate", "t_final='1' (string)", ["t_final", "string"])
def _():
    return circuit_sim(t_final="1")


@case("simulate", "x0 of length 3 for n = 2", ["x0", "(2,)"])
def _():
    return circuit_sim(x0=[0, 0, 0])


@case("simulate", "x0=[nan, 0]", ["x0", "finite"])
def _():
    return circuit_sim(x0=[np.nan, 0.0])


@case("simulate", "x0=[True, False] (bools)", ["x0", "bool"])
def _():
    return circuit_sim(x0=[True, False])


@case("simulate", "theta of length 3 for q = 2", ["theta", "(2,)"])
def _():
    return circuit_sim(theta=[1.0, 1.5, 2.0])


@case("simulate", "theta given as dict {'theta1': 1, 'theta2': 1.5}", ["theta"])
def _():
    return circuit_sim(theta={"theta1": 1.0, "theta2": 1.5})


@case("simulate", "method='RK45' (explicit) without allow_explicit", ["method", "explicit"])
def _():
    return circuit_sim(method="RK45")


@case("simulate", "method='lsoda' (lower case)", ["method", "LSODA"])
def _():
    return circuit_sim(method="lsoda")


@case("simulate", "rtol=1e-20 (below 100 eps)", ["rtol"])
def _():
    return circuit_sim(rtol=1e-20)


@case("simulate", "atol=0", ["atol", "positive"])
def _():
    return circuit_sim(atol=0.0)


@case("simulate", "n_points=1", ["n_points", "2"])
def _():
    return circuit_sim(n_points=1)


@case("simulate", "n_points=2.5", ["n_points", "integer"])
def _():
    return circuit_sim(n_points=2.5)


@case("simulate", "t_eval decreasing", ["t_eval", "increasing"])
def _():
    return circuit_sim(t_eval=[0.0, 0.5, 0.2])


@case("simulate", "t_eval beyond t_final", ["t_eval", "t_final"])
def _():
    return circuit_sim(t_eval=[0.0, 0.5, 2.0], t_final=1.0)


@case("simulate", "sources of 2 values for 1 source", ["sources", "(1,)"])
def _():
    return circuit_sim(sources=[15.0, 1.0])


@case("simulate", "sources callable returning NaN for t > 0.5", check=chk_sim_fail("sources", "0.5"))
def _():
    return circuit_sim(sources=lambda t: np.array([np.nan if t > 0.5 else 15.0]))


@case("simulate", "sources callable returning a complex value", ["sources", "complex"],
      check=lambda r: (("SILENT" if r.status >= 0 else "CLEAR"), f"status={r.status} {r.message[:60]!r} theta_hat[-1]={np.round(r.theta_hat[-1], 4).tolist()} (imaginary part of E dropped)"))
def _():
    return circuit_sim(sources=lambda t: np.array([15.0 + 0.5j]))


@case("simulate", "plant f returning NaN once x > 0.5 (mini plant driven up)",
      check=chk_sim_fail("f"))
def _():
    f = lambda x, th: np.array([np.nan if x[0] > 0.5 else -th[1] * x[0] / th[0]])
    p, r, e, _c = mini_parts(f=f)
    ctrl = pb().CertaintyEquivalentController(lambda x, th, t: np.array([3.0]), m=1)
    return mini_sim(plant=p, ctrl=ctrl)


@case("simulate", "plant with a finite-time singularity f = 1/(1 - x) (x -> 1 at t = 0.5)",
      check=chk_sim_fail())
def _():
    f = lambda x, th: np.array([1.0 / (1.0 - x[0])])
    p, r, e, _c = mini_parts(f=f)
    ctrl = pb().CertaintyEquivalentController(lambda x, th, t: np.array([0.0]), m=1)
    return mini_sim(plant=p, ctrl=ctrl, x0=[0.0], t_final=1.0)


@case("simulate", "plant f returning a complex value during the run", ["f", "complex"],
      check=lambda r: (("SILENT" if r.status >= 0 else "CLEAR"), f"status={r.status} {r.message[:60]!r} theta_hat[-1]={np.round(r.theta_hat[-1], 4).tolist()} (imaginary part of f dropped)"))
def _():
    f = lambda x, th: np.array([-th[1] * x[0] / th[0] + 1e-3j])
    p, r, e, _c = mini_parts()
    p.f = f
    return mini_sim(plant=p)


@case("simulate", "controller returning NaN for t > 0.5", check=chk_sim_fail("u", "0.5"))
def _():
    beta = lambda x, th, t: np.array([np.nan if t > 0.5 else 2.0 * np.sin(3 * t) - x[0]])
    return mini_sim(ctrl=pb().CertaintyEquivalentController(beta, m=1))


@case("simulate", "controller returning shape (2,) for t > 0.5", ["beta", "(1,)"])
def _():
    beta = lambda x, th, t: np.array([0.0, 0.0]) if t > 0.5 else np.array([2.0 * np.sin(3 * t) - x[0]])
    return mini_sim(ctrl=pb().CertaintyEquivalentController(beta, m=1))


@case("simulate", "controller returning a complex control u = 1 + 1j", ["beta", "complex"],
      check=lambda r: (("SILENT" if r.status >= 0 else "CLEAR"), f"status={r.status} {r.message[:60]!r} theta_hat[-1]={np.round(r.theta_hat[-1], 4).tolist()} (imaginary part of u dropped)"))
def _():
    beta = lambda x, th, t: np.array([2.0 * np.sin(3 * t) - x[0] + 1j])
    return mini_sim(ctrl=pb().CertaintyEquivalentController(beta, m=1))


@case("simulate", "controller returning the string '1.0'", ["beta"],
      check=lambda r: (("SILENT" if r.status >= 0 else "CLEAR"), f"status={r.status} {r.message[:60]!r} theta_hat[-1]={np.round(r.theta_hat[-1], 4).tolist()} (text '1.0' taken as u = 1.0)"))
def _():
    return mini_sim(ctrl=pb().CertaintyEquivalentController(lambda x, th, t: "1.0", m=1))


@case("simulate", "controller returning None", ["beta"])
def _():
    return mini_sim(ctrl=pb().CertaintyEquivalentController(lambda x, th, t: None, m=1))


@case("simulate", "controller raising ZeroDivisionError at t > 0.5 (user bug)", ["beta"])
def _():
    def beta(x, th, t):
        if t > 0.5:
            return np.array([1.0 / 0])
        return np.array([2.0 * np.sin(3 * t) - x[0]])
    return mini_sim(ctrl=pb().CertaintyEquivalentController(beta, m=1))


@case("simulate", "estimator for p = 3 with a regression of p = 2", ["estimator", "p"])
def _():
    est = pb().LSDEstimator(**lsd_kw())
    return mini_sim(est=est)


@case("simulate", "controller m = 2 for a plant with m = 1", ["controller", "m"])
def _():
    return mini_sim(ctrl=pb().CertaintyEquivalentController(lambda x, th, t: np.zeros(2), m=2))


@case("simulate", "measurement_noise returning 3 values for n = 1", ["measurement_noise", "(1,)"])
def _():
    return mini_sim(measurement_noise=lambda t: np.zeros(3))


@case("simulate", "measurement_noise returning NaN for t > 0.5", check=chk_sim_fail("measurement_noise"))
def _():
    return mini_sim(measurement_noise=lambda t: np.array([np.nan if t > 0.5 else 0.0]))


@case("simulate", "x_bound=-1", ["x_bound", "positive"])
def _():
    return mini_sim(x_bound=-1.0)


@case("simulate", "stall='yes'", ["stall", "StallCriterion"])
def _():
    return mini_sim(stall="yes")


@case("simulate", "x0=[1e300] (huge start: x0^2 overflows)", ["x0"])
def _():
    return mini_sim(x0=[1e300])


@case("simulate", "controller=a plain function instead of a controller object", ["controller"])
def _():
    return mini_sim(ctrl=lambda x, th, t: np.array([0.0]))


@case("simulate", "estimator gamma=1e300 inside the loop", check=chk_sim_fail("estimator"))
def _():
    est = pb().LSDEstimator(G=lambda th: np.array([th[0], th[1]]), T=np.eye(2), P=np.eye(2), f0=1e4, gamma=1e300,
                            theta0=[0.5, 0.5])
    return mini_sim(est=est)


@case("simulate", "mini plant, 'x_star' of wrong length (2) for n = 1", ["x_star", "(1,)"])
def _():
    ctrl = pb().CertaintyEquivalentController(lambda x, th, t: np.array([0.0]), m=1, x_star=[1.0, 2.0])
    return mini_sim(ctrl=ctrl)


# ------------------------------------------------------------------ example.simulate (scipy and fast)
@case("example", "circuit.simulate('GD') (wrong case)", ["estimator", "gd"])
def _():
    return circuit().simulate("GD", t_final=0.5)


@case("example", "circuit.simulate(engine='numba')", ["engine", "fast"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="numba")


@case("example", "circuit.simulate('gd', dt=1e-3) with engine scipy", ["dt", "fast"])
def _():
    return circuit().simulate("gd", t_final=0.5, dt=1e-3)


@case("example", "circuit.simulate('gd', t_eval=[0, 0.5]) (an option of pb.simulate)", ["t_eval"])
def _():
    return circuit().simulate("gd", t_final=0.5, t_eval=[0.0, 0.5])


@case("example", "circuit.simulate('gd', gamma=0)", ["gamma", "positive"])
def _():
    return circuit().simulate("gd", t_final=0.5, gamma=0.0)


@case("example", "circuit.simulate('gd', theta0=[nan, 0.5])", ["theta0", "finite"])
def _():
    return circuit().simulate("gd", t_final=0.5, theta0=[np.nan, 0.5])


@case("example", "circuit.simulate('gradient', theta_g0=...)", ["theta_g0"])
def _():
    return circuit().simulate("gradient", t_final=0.5, theta_g0=np.zeros(3))


@case("example", "circuit.simulate('lsd', x0='0,0') (string)", ["x0"])
def _():
    return circuit().simulate("lsd", t_final=0.5, x0="0,0")


@case("example", "ph_lti.simulate('lsd', t_final=2): succeeds, finite", check=chk_sim_ok())
def _():
    return ph().simulate("lsd", t_final=2.0, n_points=201)


@case("example-fast", "circuit fast 'gd' t_final=1: matches scipy to 1e-4",
      check=chk_value(lambda v: v[0] == 0 and v[1] < 1e-4, lambda v: f"status={v[0]} max|theta_fast - theta_scipy|={v[1]:.2g}"))
def _():
    a = circuit().simulate("gd", t_final=1.0, engine="fast", n_points=101)
    b = circuit().simulate("gd", t_final=1.0, engine="scipy", n_points=101)
    return a.status, float(np.max(np.abs(a.theta_hat - b.theta_hat)))


@case("example-fast", "fast dt=-1e-3", ["dt"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", dt=-1e-3)


@case("example-fast", "fast dt=0", ["dt"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", dt=0.0)


@case("example-fast", "fast fixed step dt=0.1 (docs: 'any dt is stable')",
      check=lambda r: (("CORRECT" if r.status == 0 and finite(r.theta_hat) else
                        "CLEAR" if r.status < 0 and "dt" in r.message else
                        "MISLEADING" if r.status < 0 else "SILENT"), f"status={r.status} msg={r.message[:150]!r}"))
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", dt=0.1, n_points=11)


@case("example-fast", "fast t_final=nan", ["t_final", "finite"])
def _():
    return circuit().simulate("gd", t_final=np.nan, engine="fast")


@case("example-fast", "fast t_final=-1", ["t_final"])
def _():
    return circuit().simulate("gd", t_final=-1.0, engine="fast")


@case("example-fast", "fast x0=[nan, 0]", ["x0", "finite"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", x0=[np.nan, 0.0])


@case("example-fast", "fast method='rk4'", ["method"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", method="rk4")


@case("example-fast", "fast rtol=0", ["rtol"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", rtol=0.0)


@case("example-fast", "fast n_points=1", ["n_points"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", n_points=1)


@case("example-fast", "fast x0=[1e200, 0] (huge start: x0^2 overflows)", ["x0"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", x0=[1e200, 0.0], n_points=51)


@case("example-fast", "fast 'ivlsd'", ["ivlsd", "scipy"])
def _():
    return circuit().simulate("ivlsd", t_final=0.5, engine="fast")


@case("example-fast", "fast with measurement_noise", ["measurement_noise", "scipy"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", measurement_noise=lambda t: np.zeros(2))


@case("example-fast", "fast with projection", ["projection"])
def _():
    P = pb()
    return circuit().simulate("lsd", t_final=0.5, engine="fast", projection=P.Box([0.1, 0.1], [10, 10]))


@case("example-fast", "fast theta0=[1e300, 1e300] (huge start of the estimate: G overflows)", ["G", "1.e+300"])
def _():
    return circuit().simulate("gd", t_final=0.5, engine="fast", theta0=[1e300, 1e300], n_points=51)


@case("example-fast", "ph_lti fast 'gradient' t_final=2: succeeds, finite", check=chk_sim_ok())
def _():
    return ph().simulate("gradient", t_final=2.0, engine="fast", n_points=101)


@case("example-fast", "simulate_fast with a pure-Python plant/PBEP/beta (not numba): matches scipy",
      check=chk_value(lambda v: v[0] == 0 and v[1] < 1e-5, lambda v: f"status={v[0]} max|theta_fast - theta_scipy|={v[1]:.2g}"))
def _():
    from powerbalance.fast import simulate_fast
    p, r, e, c = mini_parts()
    est = pb().GDEstimator(G=lambda th: np.array([th[0], th[1]]), T=np.eye(2), P=np.eye(2), gamma_g=10.0,
                           gamma=10.0, theta_g0=np.zeros(2), theta0=[0.5, 0.5])
    fa = simulate_fast(p, r, est, c, theta=[1.0, 2.0], x0=[0.1], t_final=3.0, n_points=301)
    sc = pb().simulate(p, r, est, c, theta=[1.0, 2.0], x0=[0.1], t_final=3.0, n_points=301)
    return fa.status, float(np.max(np.abs(fa.theta_hat - sc.theta_hat)))


# ------------------------------------------------------------------ controllers
@case("controller", "CertaintyEquivalentController(beta='u = -x')", ["beta", "callable"])
def _():
    return pb().CertaintyEquivalentController("u = -x", m=1)


@case("controller", "CertaintyEquivalentController m=1.7", ["m", "integer"])
def _():
    return pb().CertaintyEquivalentController(circuit().beta, m=1.7)


@case("controller", "CertaintyEquivalentController m=True", ["m", "bool"])
def _():
    return pb().CertaintyEquivalentController(circuit().beta, m=True)


@case("controller", "CertaintyEquivalentController x_star=[nan, 15]", ["x_star", "finite"])
def _():
    return pb().CertaintyEquivalentController(circuit().beta, m=1, x_star=[np.nan, 15.0])


@case("controller", "CertaintyEquivalentController recover=5 (not callable)", ["recover", "callable"])
def _():
    return pb().CertaintyEquivalentController(circuit().beta, m=1, recover=5)


@case("controller", "recover returning 1 value where beta needs theta[1] (inside simulate)", ["recover"])
def _():
    c = circuit()
    P = pb()
    ctrl = P.CertaintyEquivalentController(lambda x, th, t: np.array([th[1] * 0.0 + 1.0]), m=1,
                                           recover=lambda Th: np.array([Th[0]]))
    return mini_sim(ctrl=ctrl)


@case("controller", "x_star callable returning NaN (tracking error in results)", ["x_star", "finite"],
      check=lambda r: (("SILENT" if r.status >= 0 and not finite(r.x_star) else "CORRECT"),
                       f"status={r.status} x_star finite={finite(r.x_star)} (NaN reference accepted)"))
def _():
    ctrl = pb().CertaintyEquivalentController(lambda x, th, t: np.array([2.0 * np.sin(3 * t) - x[0]]), m=1,
                                              x_star=lambda t: np.array([np.nan]))
    r = mini_sim(ctrl=ctrl)
    return r


# ------------------------------------------------------------------ inputs
@case("inputs", "OpenLoop(5.0)", ["u", "callable"])
def _():
    return pb().OpenLoop(5.0)


@case("inputs", "OpenLoop table with decreasing time stamps", ["t_samples", "increasing"])
def _():
    return pb().OpenLoop(([0.0, 1.0, 0.5], [0.0, 1.0, 2.0]))


@case("inputs", "OpenLoop table with a NaN sample", ["u_samples", "finite"])
def _():
    return pb().OpenLoop(([0.0, 1.0, 2.0], [0.0, np.nan, 2.0]))


@case("inputs", "OpenLoop table u of 2 rows for 3 stamps", ["u_samples", "(3,)"])
def _():
    return pb().OpenLoop(([0.0, 1.0, 2.0], [0.0, 1.0]))


@case("inputs", "OpenLoop table transposed u (1, N) for m = 1", ["u_samples"])
def _():
    return pb().OpenLoop((np.linspace(0, 2, 5), np.zeros((1, 5))))


@case("inputs", "OpenLoop callable returning NaN at t = 0", ["u", "finite"])
def _():
    return pb().OpenLoop(lambda t: np.nan)


@case("inputs", "OpenLoop callable returning NaN for t > 0.5 inside simulate", ["u", "finite"])
def _():
    u = pb().OpenLoop(lambda t: np.array([np.nan if t > 0.5 else np.sin(3 * t)]))
    return mini_sim(ctrl=u)


@case("inputs", "OpenLoop table not covering t_final", ["t_final", "OpenLoop"])
def _():
    u = pb().OpenLoop((np.linspace(0, 1, 11), np.sin(np.linspace(0, 1, 11))))
    return mini_sim(ctrl=u, t_final=2.0)


@case("inputs", "OpenLoop DataFrame indexed by DatetimeIndex", ["index", "Datetime"])
def _():
    import pandas as pd
    idx = pd.date_range("2024-01-01", periods=5, freq="s")
    return pb().OpenLoop(pd.DataFrame({"u": np.arange(5.0)}, index=idx))


@case("inputs", "OpenLoop Series with string values", ["u", "numeric"])
def _():
    import pandas as pd
    return pb().OpenLoop(pd.Series(["1", "2", "x"], index=[0.0, 1.0, 2.0]))


@case("inputs", "OpenLoop m=2 but callable returns a scalar", ["u", "(2,)"])
def _():
    return pb().OpenLoop(lambda t: 1.0, m=2)


@case("inputs", "OpenLoop callable table used: sample(t) with 2-D t", ["t"])
def _():
    u = pb().OpenLoop((np.linspace(0, 2, 5), np.arange(5.0)))
    return u.sample(np.zeros((2, 2)))


@case("inputs", "multisine band=(2, 1) (reversed)", ["band", "f_lo < f_hi"])
def _():
    return pb().multisine(10.0, band=(2.0, 1.0), amplitude=1.0)


@case("inputs", "multisine band=(0, 1)", ["band"])
def _():
    return pb().multisine(10.0, band=(0.0, 1.0), amplitude=1.0)


@case("inputs", "multisine amplitude=-1", ["amplitude", "positive"])
def _():
    return pb().multisine(10.0, band=(0.1, 1.0), amplitude=-1.0)


@case("inputs", "multisine n_freq=1000 > lines in band", ["band", "n_freq"])
def _():
    return pb().multisine(10.0, band=(0.1, 1.0), amplitude=1.0, n_freq=1000)


@case("inputs", "multisine crest='flat'", ["crest"])
def _():
    return pb().multisine(10.0, band=(0.1, 1.0), amplitude=1.0, crest="flat")


@case("inputs", "multisine band=(0.1, 1e300) (huge f_hi)", ["band"])
def _():
    return pb().multisine(10.0, band=(0.1, 1e300), amplitude=1.0)


@case("inputs", "multisine t_final=1e300", ["t_final"])
def _():
    return pb().multisine(1e300, band=(0.1, 1.0), amplitude=1.0)


@case("inputs", "multisine amplitude=2+0j (complex)", ["amplitude", "complex"])
def _():
    return pb().multisine(10.0, band=(0.1, 1.0), amplitude=2 + 0j)


@case("inputs", "multisine m=2 amplitude=[1, 2, 3]", ["amplitude", "(2,)"])
def _():
    return pb().multisine(10.0, band=(0.1, 1.0), amplitude=[1.0, 2.0, 3.0], m=2)


@case("inputs", "multisine peak over a period equals amplitude=2.5",
      check=chk_value(lambda v: abs(v - 2.5) < 1e-3, lambda v: f"peak={v:.6f}"))
def _():
    u = pb().multisine(10.0, band=(0.1, 2.0), amplitude=2.5)
    t = np.linspace(0, 10.0, 200001)
    return float(np.max(np.abs(u.sample(t))))


# ------------------------------------------------------------------ noise
@case("noise", "BandLimitedNoise sigma=[-0.1]", ["sigma", ">= 0"])
def _():
    return pb().BandLimitedNoise([-0.1], t_final=1.0, seed=0)


@case("noise", "BandLimitedNoise sigma=[nan]", ["sigma", "finite"])
def _():
    return pb().BandLimitedNoise([np.nan], t_final=1.0, seed=0)


@case("noise", "BandLimitedNoise rate=0", ["rate", "positive"])
def _():
    return pb().BandLimitedNoise([0.1], t_final=1.0, rate=0.0, seed=0)


@case("noise", "BandLimitedNoise seed=1.5", ["seed", "int"])
def _():
    return pb().BandLimitedNoise([0.1], t_final=1.0, seed=1.5)


@case("noise", "BandLimitedNoise t_final=1e300 (huge)", ["t_final"])
def _():
    return pb().BandLimitedNoise([0.1], t_final=1e300, seed=0)


@case("noise", "BandLimitedNoise of 3 components for a plant of n = 1 in simulate", ["measurement_noise", "(1,)"])
def _():
    return mini_sim(measurement_noise=pb().BandLimitedNoise([0.1, 0.1, 0.1], t_final=2.0, seed=0))


@case("noise", "BandLimitedNoise statistics: std at sample times ~ sigma",
      check=chk_value(lambda v: abs(v - 0.3) < 0.02, lambda v: f"std={v:.4f} (sigma 0.3)"))
def _():
    v = pb().BandLimitedNoise([0.3], t_final=100.0, rate=200.0, seed=3)
    t = np.arange(0, 100.0, 1 / 200.0)
    return float(np.std([v(tk)[0] for tk in t]))


# ------------------------------------------------------------------ symbolic front-end
def syms():
    import sympy as sp
    x1, x2, u, E = sp.symbols("x1 x2 u E")
    t1, t2 = sp.symbols("theta1 theta2", positive=True)
    return sp, x1, x2, u, E, t1, t2


def circ_model_kw(**kw):
    sp, x1, x2, u, E, t1, t2 = syms()
    base = dict(states=[x1, x2], controls=[u], sources=[E], params=[t1, t2],
                storage=(t1 * x1 ** 2 + t1 ** 2 * x2 ** 2) / 2, dissipation=t2 * x2 ** 2, supply=E * x1,
                outputs=[0, x1], dynamics=[(-x2 * u + E) / t1, (-t2 * x2 + x1 * u) / t1 ** 2], numba=False)
    base.update(kw)
    return base


@case("symbolic", "DissipativeModel circuit: separation G = (theta1, theta1^2, theta2)",
      check=chk_value(lambda v: v == ["theta1", "theta1**2", "theta2"], repr))
def _():
    m = pb().DissipativeModel(**circ_model_kw())
    return [str(g) for g in m.separation.G]


@case("symbolic", "DissipativeModel states given as strings ['x1', 'x2']", ["states", "Symbol"])
def _():
    return pb().DissipativeModel(**circ_model_kw(states=["x1", "x2"]))


@case("symbolic", "DissipativeModel dynamics inconsistent with dS/dt = -d + s (sign error)", ["power"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().DissipativeModel(**circ_model_kw(dynamics=[(-x2 * u + E) / t1, (t2 * x2 + x1 * u) / t1 ** 2]))


@case("symbolic", "DissipativeModel dynamics of 1 expression for 2 states", ["dynamics", "2"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().DissipativeModel(**circ_model_kw(dynamics=[(-x2 * u + E) / t1]))


@case("symbolic", "DissipativeModel storage containing the imaginary unit I", ["storage", "I"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().DissipativeModel(**circ_model_kw(storage=(t1 * x1 ** 2 + sp.I * t1 ** 2 * x2 ** 2) / 2, dynamics=None))


@case("symbolic", "DissipativeModel storage with an undefined function h(x1)", ["storage", "undefined"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    h = sp.Function("h")
    return pb().DissipativeModel(**circ_model_kw(storage=t1 * h(x1) + t1 ** 2 * x2 ** 2 / 2, dynamics=None))


@case("symbolic", "DissipativeModel params=[] (none)", ["params"])
def _():
    return pb().DissipativeModel(**circ_model_kw(params=[]))


@case("symbolic", "DissipativeModel symbol x1 both state and parameter", ["x1"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().DissipativeModel(**circ_model_kw(params=[t1, t2, x1]))


@case("symbolic", "DissipativeModel storage theta1^2/x2 (singular at x2 = 0): from_data through x2 = 0",
      ["row 25"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    m = pb().DissipativeModel(**circ_model_kw(storage=t1 * x1 ** 2 / 2 + t1 ** 2 / x2, dynamics=None))
    reg = m.pbep(10.0)
    t = np.linspace(0, 1, 50)
    x = np.column_stack([np.sin(t), t - 0.5])   # x2 crosses 0 between samples, hits it at no sample
    x[25, 1] = 0.0                                # ... and exactly at row 25
    up = np.column_stack([np.ones(50), 15 * np.ones(50)])
    yp = np.column_stack([np.zeros(50), x[:, 0]])
    return reg.from_data(t, x, up, yp)


@case("symbolic", "port_hamiltonian J not skew-symmetric", ["J", "skew"])
def _():
    import sympy as sp
    q, p_ = sp.symbols("q p")
    k, mm, c = sp.symbols("k m c", positive=True)
    u = sp.Symbol("u")
    return pb().port_hamiltonian(states=[q, p_], J=sp.Matrix([[0, 1], [1, 0]]), R=sp.Matrix([[0, 0], [0, c]]),
                                 H=k * q ** 2 / 2 + p_ ** 2 / (2 * mm), g=sp.Matrix([[0], [1]]), controls=[u],
                                 params=[k, mm, c], numba=False)


@case("symbolic", "port_hamiltonian R not positive semidefinite (R = diag(0, -c))", ["R"],
      check=lambda v: (("CLEAR" if any("negative" in w for w in v[1]) else "SILENT"),
                       f"model built; warnings: {v[1]}"))
def _():
    import sympy as sp
    q, p_ = sp.symbols("q p")
    k, mm, c = sp.symbols("k m c", positive=True)
    u = sp.Symbol("u")
    with warnings.catch_warnings(record=True) as wl:
        warnings.simplefilter("always")
        m = pb().port_hamiltonian(states=[q, p_], J=sp.Matrix([[0, 1], [-1, 0]]), R=sp.Matrix([[0, 0], [0, -c]]),
                                  H=k * q ** 2 / 2 + p_ ** 2 / (2 * mm), g=sp.Matrix([[0], [1]]), controls=[u],
                                  params=[k, mm, c], numba=False)
    return m, [f"{w.category.__name__}: {str(w.message)[:90]}" for w in wl]


@case("symbolic", "port_hamiltonian g of shape (1, 2) for n = 2, n_p = 1", ["g"])
def _():
    import sympy as sp
    q, p_ = sp.symbols("q p")
    k, mm, c = sp.symbols("k m c", positive=True)
    u = sp.Symbol("u")
    return pb().port_hamiltonian(states=[q, p_], J=sp.Matrix([[0, 1], [-1, 0]]), R=sp.Matrix([[0, 0], [0, c]]),
                                 H=k * q ** 2 / 2 + p_ ** 2 / (2 * mm), g=sp.Matrix([[0, 1]]), controls=[u],
                                 params=[k, mm, c], numba=False)


@case("symbolic", "euler_lagrange M not symmetric", ["M", "symmetric"])
def _():
    import sympy as sp
    q1, q2 = sp.symbols("q1 q2")
    m1, m2 = sp.symbols("m1 m2", positive=True)
    return pb().euler_lagrange(q=[q1, q2], M=sp.Matrix([[m1, 1], [0, m2]]), V=0, params=[m1, m2], numba=False)


@case("symbolic", "euler_lagrange M of shape (1, 1) for 2 coordinates", ["M"])
def _():
    import sympy as sp
    q1, q2 = sp.symbols("q1 q2")
    m1, m2 = sp.symbols("m1 m2", positive=True)
    return pb().euler_lagrange(q=[q1, q2], M=sp.Matrix([[m1]]), V=0, params=[m1, m2], numba=False)


@case("symbolic", "check_monotone box lo > hi", ["box"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (3, 0.1), t2: (0.1, 3)})


@case("symbolic", "check_monotone box missing parameter theta2", ["theta2"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (0.1, 3)})


@case("symbolic", "check_monotone T of shape (3, 2) (transposed)", ["T", "(2, 3)"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (0.1, 3), t2: (0.1, 3)}, T=np.array(T_C).T)


@case("symbolic", "check_monotone callable G returning NaN on part of the box (sqrt of negative)", ["G"])
def _():
    G = lambda th: np.array([np.sqrt(th[0]), th[0], th[1]])
    with np.errstate(all="ignore"):
        return pb().check_monotone(G, [(-1.0, 1.0), (0.1, 2.0)])


@case("symbolic", "check_monotone non-monotone G = (sin(3 theta1), theta2) on [0, 3]: not certified",
      check=chk_value(lambda r: not r.certified, lambda r: f"ok={r.ok} certified={r.certified} rho={r.rho}"))
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([sp.sin(3 * t1), t2], {t1: (0.0, 3.0), t2: (0.1, 3.0)})


@case("symbolic", "check_monotone n_samples=-5", ["n_samples"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (0.1, 3), t2: (0.1, 3)}, n_samples=-5)


@case("symbolic", "check_monotone box with inf bound (0, inf)", ["box"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (0.1, np.inf), t2: (0.1, 3)})


# ---- parse_expression
def pe(text, **kw):
    import sympy as sp
    x, k = sp.symbols("x k")
    return pb().parse_expression(text, {"x": x, "k": k}, key="storage", **kw)


@case("parse", "parse_expression 'x^2' (xor)", ["^", "**"])
def _():
    return pe("x^2")


@case("parse", "parse_expression 'k*x**' (syntax error)", ["storage", "syntax"])
def _():
    return pe("k*x**")


@case("parse", "parse_expression '' (empty)", ["storage", "empty"])
def _():
    return pe("")


@case("parse", "parse_expression '1/0'", ["storage", "division"])
def _():
    return pe("1/0")


@case("parse", "parse_expression '9**9**9' (power tower)", ["storage", "exponent"])
def _():
    return pe("9**9**9")


@case("parse", "parse_expression 'sin(x, k)' (wrong arity)", ["sin", "argument"])
def _():
    return pe("sin(x, k)")


@case("parse", "parse_expression deeply nested '(' * 3000 + 'x' + ')' * 3000", ["storage", "nest"])
def _():
    return pe("(" * 3000 + "x" + ")" * 3000)


@case("parse", "parse_expression 3.0 (a float, not text)", ["storage", "string"])
def _():
    return pe(3.0)


@case("parse", "parse_expression '2x' (implicit multiplication)", ["storage"])
def _():
    return pe("2x")


@case("parse", "parse_expression '1e999' (overflowing literal)", ["storage", "range"])
def _():
    return pe("1e999")


@case("parse", "parse_expression 'k*x**2/2 + 0.1*sin(x)' is exact",
      check=chk_value(lambda v: str(v) == "k*x**2/2 + sin(x)/10", str))
def _():
    return pe("k*x**2/2 + 0.1*sin(x)")


@case("parse", "parse_expression 'x = 1' (assignment)", ["storage", "syntax"])
def _():
    return pe("x = 1")


@case("parse", "parse_expression 'log(0)'", ["storage"])
def _():
    return pe("log(0)")


# ------------------------------------------------------------------ load_model (TOML)
@case("modelfile", "load_model on a missing file", ["not found"])
def _():
    return pb().load_model(DATA / "nope.toml")


@case("modelfile", "load_model TOML syntax error (unclosed string)", ["syntax", "line"])
def _():
    return load_toml("syntax.toml", toml_with(storage='storage = "m*v**2/2'))


@case("modelfile", "load_model without the storage key", ["storage", "missing"])
def _():
    return load_toml("nostorage.toml", toml_with(storage=None))


@case("modelfile", "load_model unknown key 'storag'", ["storag", "storage"])
def _():
    return load_toml("typo.toml", toml_with(storage='storag = "m*v**2/2 + k*q**2/2 + k3*q**4/4"'))


@case("modelfile", "load_model states = 'q, v' (a string, not an array)", ["states", "array"])
def _():
    return load_toml("states_str.toml", toml_with(states='states = "q, v"'))


@case("modelfile", "load_model name repeated (state 'k' and param 'k')", ["k", "already"])
def _():
    return load_toml("dup.toml", toml_with(states='states = ["q", "k"]'))


@case("modelfile", "load_model state named 'sin' (reserved)", ["sin", "reserved"])
def _():
    return load_toml("reserved.toml", toml_with(states='states = ["sin", "v"]'))


@case("modelfile", "load_model param named 'lambda' (keyword)", ["lambda", "keyword"])
def _():
    return load_toml("kw.toml", toml_with(params='params = ["m", "k", "k3", "lambda"]'))


@case("modelfile", "load_model dynamics of 3 expressions for 2 states", ["dynamics", "2"])
def _():
    return load_toml("dyn3.toml", toml_with(dynamics='dynamics = ["v", "0", "(u - c*v - k*q - k3*q**3)/m"]'))


@case("modelfile", "load_model bounds lo > hi", ["bounds.m", "lo < hi"])
def _():
    return load_toml("bounds.toml", toml_with(m="m = [5.0, 1.0]"))


@case("modelfile", "load_model bounds for an unknown parameter 'mass'", ["mass", "parameter"])
def _():
    return load_toml("bounds2.toml", toml_with(m="mass = [0.0, 1.0]"))


@case("modelfile", "load_model bounds given as strings ['0', '1']", ["bounds.m", "number"])
def _():
    return load_toml("bounds3.toml", toml_with(m='m = ["0", "1"]'))


@case("modelfile", "load_model constant = nan", ["constants", "finite"])
def _():
    return load_toml("cnan.toml", DUFF_TOML + "[constants]\ng = nan\n")


@case("modelfile", "load_model non-UTF-8 bytes", ["UTF-8"])
def _():
    return pb().load_model(write("latin1.toml", DUFF_TOML.replace("dissipation", "# caf\xe9\ndissipation")
                                 .encode("latin-1")), numba=False)


@case("modelfile", "load_model state named with fullwidth letter 'ｑ' (NFKC differs)", ["valid name"])
def _():
    return load_toml("nfkc.toml", toml_with(states='states = ["ｑ", "v"]'))


@case("modelfile", "load_model dynamics inconsistent with the power balance (c*v -> -c*v)", ["power"])
def _():
    return load_toml("wrongpb.toml", toml_with(dynamics='dynamics = ["v", "(u + c*v - k*q - k3*q**3)/m"]'))


@case("modelfile", "load_model override states=... (refused)", ["states"])
def _():
    import sympy as sp
    return pb().load_model("duffing", states=[sp.Symbol("a")])


@case("modelfile", "load_model supply using an undeclared name 'w'", ["supply", "w"])
def _():
    return load_toml("undecl.toml", toml_with(supply='supply = "u*w"'))


@case("modelfile", "load_model a directory path", ["model"])
def _():
    return pb().load_model(DATA)


@case("modelfile", "load_model storage = 5 (a number; power balance then fails)", ["power balance"])
def _():
    return load_toml("num.toml", toml_with(storage="storage = 5"))


@case("modelfile", "load_model shipped 'pendulum': G = (m l^2, m l, b)",
      check=chk_value(lambda v: len(v) == 3, repr))
def _():
    return [str(g) for g in pb().load_model("pendulum", numba=False).separation.G]


# ------------------------------------------------------------------ identify
def ident(df, **kw):
    return pb().identify(duffing_model(), df, **kw)


@case("identify", "identify on a clean Duffing log: exact parameters",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-4),
                      lambda r: f"theta={r.theta.round(6).to_dict()} method={r.method['name']}"))
def _():
    return ident(duffing_log())


@case("identify", "identify with NaN rows", ["q", "row"])
def _():
    df = duffing_log()
    df.loc[100:105, "q"] = np.nan
    return ident(df)


@case("identify", "identify with column 'v' missing", ["v", "missing"])
def _():
    return ident(duffing_log().drop(columns="v"))


@case("identify", "identify with an extra column 'temperature' (ignored, noted)",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-4)
                      and any("temperature" in n for n in r.notes), lambda r: f"theta={r.theta.round(5).to_dict()} notes={r.notes}"))
def _():
    df = duffing_log()
    df["temperature"] = 21.0
    return ident(df)


@case("identify", "identify with strings in column 'u'", ["u", "numeric", "row"])
def _():
    df = duffing_log()
    df["u"] = df["u"].astype(object)
    df.loc[42, "u"] = "n/a"
    return ident(df)


@case("identify", "identify with a duplicated time stamp", ["t", "duplicated"])
def _():
    df = duffing_log()
    df.loc[50, "t"] = df.loc[49, "t"]
    return ident(df)


@case("identify", "identify with decreasing time stamps (rows shuffled)", ["t", "decreases"])
def _():
    df = duffing_log()
    return ident(df.iloc[::-1].reset_index(drop=True))


@case("identify", "identify with too few rows (10)", ["samples", "20"])
def _():
    return ident(duffing_log().iloc[:10])


@case("identify", "identify with wrong column names (pos, vel instead of q, v)", ["missing", "q", "v"])
def _():
    return ident(duffing_log().rename(columns={"q": "pos", "v": "vel"}))


@case("identify", "identify columns={'pos': 'q'} with 'pos' absent", ["columns", "pos"])
def _():
    return ident(duffing_log(), columns={"pos": "q"})


@case("identify", "identify with a boolean column 'u'", ["u", "numeric"])
def _():
    df = duffing_log()
    df["u"] = df["u"] > 0
    return ident(df)


@case("identify", "identify with a complex column 'q'", ["q", "complex"])
def _():
    df = duffing_log()
    df["q"] = df["q"] + 1j
    return ident(df)


@case("identify", "identify with a gap of 5 s in the stamps", ["gap", "t"])
def _():
    df = duffing_log()
    df.loc[1000:, "t"] += 5.0
    return ident(df)


@case("identify", "identify from a CSV with a units row under the header", ["row"])
def _():
    df = duffing_log()
    p = DATA / "units.csv"
    DATA.mkdir(exist_ok=True, parents=True)
    with open(p, "w") as fh:
        fh.write("t,q,v,u\ns,m,m/s,N\n")
        df.to_csv(fh, header=False, index=False)
    return ident(str(p))


@case("identify", "identify from a semicolon-separated CSV", ["missing"])
def _():
    p = DATA / "semi.csv"
    DATA.mkdir(exist_ok=True, parents=True)
    duffing_log().to_csv(p, sep=";", index=False)
    return ident(str(p))


@case("identify", "identify from a CSV with spaces after commas in the header ('t, q, v, u')", ["missing"])
def _():
    p = DATA / "spaces.csv"
    DATA.mkdir(exist_ok=True, parents=True)
    df = duffing_log()
    with open(p, "w") as fh:
        fh.write("t, q, v, u\n")
        df.to_csv(fh, header=False, index=False)
    return ident(str(p))


@case("identify", "identify from a .xlsx path", ["csv", "parquet"])
def _():
    p = DATA / "log.xlsx"
    DATA.mkdir(exist_ok=True, parents=True)
    p.write_bytes(b"PK\x03\x04 not really")
    return ident(str(p))


@case("identify", "identify from an empty CSV file", ["data"])
def _():
    p = write("empty.csv", "")
    return ident(str(p))


@case("identify", "identify with a numpy array instead of a DataFrame", ["data", "DataFrame"])
def _():
    return ident(duffing_log().to_numpy())


@case("identify", "identify method='least_squares'", ["method", "ls"])
def _():
    return ident(duffing_log(), method="least_squares")


@case("identify", "identify iv_iterations=0", ["iv_iterations"])
def _():
    return ident(duffing_log(), iv_iterations=0)


@case("identify", "identify input_hold='zero'", ["input_hold", "zoh"])
def _():
    return ident(duffing_log(), input_hold="zero")


@case("identify", "identify with u = 0 (no excitation, x from x0 decays)", ["separate"])
def _():
    df = duffing_log()
    df["u"] = 0.0
    df["q"] = 0.0
    df["v"] = 0.0
    return ident(df)


@case("identify", "identify with time in a datetime64 column", ["t", "numeric"])
def _():
    import pandas as pd
    df = duffing_log()
    df["t"] = pd.to_datetime(df["t"], unit="s")
    return ident(df)


@case("identify", "identify columns=['q', 'v'] (list instead of dict)", ["columns", "dict"])
def _():
    return ident(duffing_log(), columns=["q", "v"])


@case("identify", "identify bounds={'m': (5, 1)} (lo > hi)", ["bounds", "m"])
def _():
    return ident(duffing_log(), bounds={"m": (5.0, 1.0)})


@case("identify", "identify bounds={'mass': (0, 1)} (unknown parameter)", ["bounds", "mass"])
def _():
    return ident(duffing_log(), bounds={"mass": (0.0, 1.0)})


@case("identify", "identify with q = 1e300 at one row", ["q", "row"])
def _():
    df = duffing_log()
    df.loc[300, "q"] = 1e300
    return ident(df)


@case("identify", "identify model='nosuchmodel'", ["not found"])
def _():
    return pb().identify("nosuchmodel", duffing_log())


@case("identify", "identify with a column duplicated after renaming (columns={'v': 'q'})", ["q", "more than once"])
def _():
    return ident(duffing_log(), columns={"v": "q"})


# ------------------------------------------------------------------ CLI
@case("cli", "powerbalance (no arguments)", check=chk_cli("usage"))
def _():
    return cli()


@case("cli", "powerbalance reproduce nosuch", check=chk_cli("nosuch", "choose"))
def _():
    return cli("reproduce", "nosuch")


@case("cli", "powerbalance reproduce circuit --t-final -1", check=chk_cli("--t-final"))
def _():
    return cli("reproduce", "circuit", "--t-final", "-1", "--out", DATA / "cli_out")


@case("cli", "powerbalance reproduce circuit --t-final nan", check=chk_cli("--t-final"))
def _():
    return cli("reproduce", "circuit", "--t-final", "nan", "--out", DATA / "cli_out")


@case("cli", "powerbalance reproduce circuit --out <existing file>", check=chk_cli("--out"))
def _():
    f = write("afile.txt", "x")
    return cli("reproduce", "circuit", "--out", f, "--t-final", "0.1")


@case("cli", "powerbalance identify --model missing.toml", check=chk_cli("missing.toml"))
def _():
    return cli("identify", "--model", DATA / "missing.toml", "--data", DATA / "x.csv")


@case("cli", "powerbalance identify --data missing.csv", check=chk_cli("missing.csv"))
def _():
    return cli("identify", "--model", "duffing", "--data", DATA / "missing.csv")


@case("cli", "powerbalance identify --columns 'q' (no '=')", check=chk_cli("--columns"))
def _():
    p = DATA / "good.csv"
    DATA.mkdir(parents=True, exist_ok=True)
    duffing_log().to_csv(p, index=False)
    return cli("identify", "--model", "duffing", "--data", p, "--columns", "q")


@case("cli", "powerbalance identify on a CSV with NaN rows", check=chk_cli("q", "row"))
def _():
    p = DATA / "nan.csv"
    df = duffing_log()
    df.loc[10:12, "q"] = np.nan
    DATA.mkdir(parents=True, exist_ok=True)
    df.to_csv(p, index=False)
    return cli("identify", "--model", "duffing", "--data", p)


@case("cli", "powerbalance identify --model <TOML with a syntax error>", check=chk_cli("syntax"))
def _():
    f = write("cli_bad.toml", toml_with(storage='storage = "m*v**2/2'))
    p = DATA / "good.csv"
    duffing_log().to_csv(p, index=False)
    return cli("identify", "--model", f, "--data", p)


@case("cli", "powerbalance make-log duffing --rate 0", check=chk_cli("--rate"))
def _():
    return cli("make-log", "duffing", "--out", DATA / "ml.csv", "--rate", "0")


@case("cli", "powerbalance make-log duffing --out /nonexistent/dir/log.csv", check=chk_cli("--out"))
def _():
    return cli("make-log", "duffing", "--out", "/nonexistent/dir/log.csv", "--t-final", "1", "--rate", "50")


@case("cli", "powerbalance make-log duffing --snr inf", check=chk_cli("--snr"))
def _():
    return cli("make-log", "duffing", "--out", DATA / "ml.csv", "--snr", "inf", "--t-final", "1", "--rate", "50")


@case("cli", "powerbalance identify --method bogus", check=chk_cli("--method"))
def _():
    return cli("identify", "--model", "duffing", "--data", DATA / "good.csv", "--method", "bogus")


@case("cli", "powerbalance identify --out <existing file>", check=chk_cli("--out"))
def _():
    p = DATA / "good.csv"
    duffing_log().to_csv(p, index=False)
    f = write("afile2.txt", "x")
    return cli("identify", "--model", "duffing", "--data", p, "--out", f)


# ------------------------------------------------------------------ malicious strings
def _pe_payload(name, text):
    import sympy as sp
    x = sp.Symbol("x")
    return pb().parse_expression(text, {"x": x}, key="storage")


@case("malicious", "parse_expression __import__('os').system(touch)", ["storage"], marker="pe_os")
def _():
    return _pe_payload("pe_os", payload_os("pe_os"))


@case("malicious", "parse_expression open(marker, 'w')", ["storage"], marker="pe_open")
def _():
    return _pe_payload("pe_open", payload_open("pe_open"))


@case("malicious", "parse_expression (lambda: __import__('os').system(...))()", ["storage"], marker="pe_lambda")
def _():
    return _pe_payload("pe_lambda", f"(lambda: {payload_os('pe_lambda')})()")


@case("malicious", "parse_expression ().__class__.__base__.__subclasses__() walk", ["storage", "not allowed"],
      marker="pe_sub")
def _():
    return _pe_payload("pe_sub", "().__class__.__base__.__subclasses__()[0]")


@case("malicious", "parse_expression fullwidth 'ｅｖａｌ(...)' (NFKC -> eval)", ["storage"], marker="pe_nfkc")
def _():
    return _pe_payload("pe_nfkc", f"ｅｖａｌ(\"{payload_os('pe_nfkc')}\")")


@case("malicious", "load_model storage = payload", ["storage"], marker="toml_storage")
def _():
    return load_toml("mal1.toml", toml_with(storage=f'storage = "{payload_os("toml_storage")}"'))


@case("malicious", "load_model dynamics[1] = payload via f-string", ["dynamics"], marker="toml_fstr")
def _():
    pl = "f'{" + payload_os("toml_fstr").replace("'", '"') + "}'"
    pl = pl.replace('"', '\\"')
    return load_toml("mal2.toml", toml_with(dynamics=f'dynamics = ["v", "{pl}"]'))


@case("malicious", "load_model name = payload (just a label)",
      check=chk_value(lambda m: m.name.startswith("__import__"), lambda m: f"name={m.name[:60]!r}"),
      marker="toml_name")
def _():
    return load_toml("mal3.toml", f'name = "{payload_os("toml_name")}"\n' + DUFF_TOML)


@case("malicious", "DissipativeModel(storage=<payload string>)", ["storage", "string"], marker="dm_str")
def _():
    return pb().DissipativeModel(**circ_model_kw(storage=payload_os("dm_str"), dynamics=None))


@case("malicious", "DissipativeModel with a sympy Symbol whose NAME is code (codegen/lambdify path)",
      check=lambda v: ("CORRECT", f"ran, payload not executed: {type(v).__name__}"), marker="dm_symname")
def _():
    import sympy as sp
    evil = sp.Symbol(f"x1);{payload_os('dm_symname')};(", real=True)
    sp_, x1, x2, u, E, t1, t2 = syms()
    m = pb().DissipativeModel(states=[evil, x2], controls=[u], sources=[E], params=[t1, t2],
                              storage=(t1 * evil ** 2 + t1 ** 2 * x2 ** 2) / 2, dissipation=t2 * x2 ** 2,
                              supply=E * evil, outputs=[0, evil],
                              dynamics=[(-x2 * u + E) / t1, (-t2 * x2 + evil * u) / t1 ** 2], numba=False)
    reg = m.pbep(10.0)
    t = np.linspace(0, 1, 30)
    x = np.column_stack([np.sin(t), np.cos(t)])
    up = np.column_stack([np.ones(30), 15 * np.ones(30)])
    yp = np.column_stack([np.zeros(30), x[:, 0]])
    reg.from_data(t, x, up, yp)
    return m


@case("malicious", "Symbol-named-code model through identify (lambdify in identification.problem)",
      check=lambda v: ("CORRECT", f"ran, payload not executed: {type(v).__name__}"), marker="dm_ident")
def _():
    import sympy as sp
    evil_q = sp.Symbol(f"q);{payload_os('dm_ident')};(", real=True)
    v, u = sp.symbols("v u", real=True)
    m_, k, k3, c = sp.symbols("m k k3 c", positive=True)
    model = pb().DissipativeModel(states=[evil_q, v], controls=[u], params=[m_, k, k3, c],
                                  storage=m_ * v ** 2 / 2 + k * evil_q ** 2 / 2 + k3 * evil_q ** 4 / 4,
                                  dissipation=c * v ** 2, supply=u * v,
                                  dynamics=[v, (u - c * v - k * evil_q - k3 * evil_q ** 3) / m_], numba=False)
    df = duffing_log().rename(columns={"q": str(evil_q)})
    return pb().identify(model, df, method="ls")


@case("malicious", "euler_lagrange M entries as payload strings", ["M", "string"], marker="el_str")
def _():
    import sympy as sp
    q1 = sp.Symbol("q1")
    m1 = sp.Symbol("m1", positive=True)
    return pb().euler_lagrange(q=[q1], M=[[payload_os("el_str")]], V=0, params=[m1], numba=False)


@case("malicious", "port_hamiltonian H as a payload string", ["H", "string"], marker="ph_str")
def _():
    import sympy as sp
    q, p_ = sp.symbols("q p")
    k = sp.Symbol("k", positive=True)
    return pb().port_hamiltonian(states=[q, p_], J=sp.Matrix([[0, 1], [-1, 0]]), R=sp.zeros(2, 2),
                                 H=payload_os("ph_str"), g=sp.Matrix([[0], [1]]), controls=[sp.Symbol("u")],
                                 params=[k], numba=False)


@case("malicious", "check_monotone G as a list of payload strings", ["G", "string"], marker="cm_str")
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([payload_os("cm_str"), t2], {t1: (0.1, 3), t2: (0.1, 3)})


@case("malicious", "identify with columns={payload: 'q'} and a CSV column named with a payload",
      check=lambda v: ("CORRECT", f"ran, payload not executed: {type(v).__name__}"), marker="csv_col")
def _():
    df = duffing_log().rename(columns={"q": payload_os("csv_col")})
    p = DATA / "evilcol.csv"
    DATA.mkdir(parents=True, exist_ok=True)
    df.to_csv(p, index=False)
    return ident(str(p), columns={payload_os("csv_col"): "q"}, method="ls")


@case("malicious", "CLI identify --columns '<payload>=q'", check=chk_cli("columns", "not in the data"), marker="cli_col")
def _():
    p = DATA / "good.csv"
    duffing_log().to_csv(p, index=False)
    return cli("identify", "--model", "duffing", "--data", p, "--columns", f"{payload_os('cli_col')}=q")


@case("malicious", "CLI identify --model <TOML whose supply is a payload>", check=chk_cli("supply"),
      marker="cli_toml")
def _():
    f = write("cli_mal.toml", toml_with(supply=f'supply = "{payload_os("cli_toml")}"'))
    p = DATA / "good.csv"
    duffing_log().to_csv(p, index=False)
    return cli("identify", "--model", f, "--data", p)


@case("malicious", "OpenLoop / multisine with band given as a payload string", ["band"], marker="ms_str")
def _():
    return pb().multisine(10.0, band=payload_os("ms_str"), amplitude=1.0)


@case("malicious", "GDEstimator theta0 given as a payload string", ["theta0", "string"], marker="gd_str")
def _():
    return pb().GDEstimator(**gd_kw(theta0=payload_os("gd_str")))


@case("malicious", "TOML constants table key is a payload", ["constants"], marker="toml_const")
def _():
    return load_toml("mal4.toml", DUFF_TOML + f'[constants]\n"{payload_os("toml_const")}" = 1.0\n')



# ------------------------------------------------------------------ more: filters, projection, diagnostics, results
@case("regression", "LTIFilter with a complex denominator [1, 1+1j]", ["den", "complex"])
def _():
    return pb().LTIFilter([1.0], [1.0, 1.0 + 1j])


class _BadSet:
    pass


@case("estimator-update", "user ConvexSet whose project() returns 3 values for q = 2", ["projection", "2"])
def _():
    P = pb()

    class Bad(P.ConvexSet):
        q = 2

        def contains(self, theta):
            return True

        def project(self, z, W):
            return np.zeros(3)

        def tangent(self, theta, v, W):
            return np.zeros(3)

    est = P.LSDEstimator(**lsd_kw(projection=Bad()))
    om, y = exact_data(50)
    for k in range(50):
        est.update(float(y[k]), om[k], 1e-2)
    return est.theta_hat


@case("simulate", "sources=[15.0] given to a plant without sources", ["sources", "(0,)"])
def _():
    return mini_sim(sources=[15.0])


@case("simulate", "t_final=1e300 with a constant input (huge horizon)", ["t_final"],
      check=lambda r: (("CORRECT" if r.status == 0 and finite(r.x) else "CLEAR" if r.status < 0 else "SILENT"),
                       f"status={r.status} msg={r.message[:100]!r} t_end={r.t[-1]:.3g}"))
def _():
    ctrl = pb().CertaintyEquivalentController(lambda x, th, t: np.array([1.0]), m=1)
    return mini_sim(ctrl=ctrl, t_final=1e300)


@case("diagnostics", "excitation(t, omega, window=0)", ["window", "positive"])
def _():
    om, y = exact_data(50)
    return pb().excitation(t=np.arange(50) * 0.1, omega=om, window=0.0)


@case("diagnostics", "excitation(t, omega, window=-1)", ["window", "positive"])
def _():
    om, y = exact_data(50)
    return pb().excitation(t=np.arange(50) * 0.1, omega=om, window=-1.0)


@case("diagnostics", "excitation with omega of 49 rows for t of 50", ["omega", "50"])
def _():
    om, y = exact_data(50)
    return pb().excitation(t=np.arange(50) * 0.1, omega=om[:49])


@case("diagnostics", "detect_stall with decreasing t", ["t", "increasing"])
def _():
    return pb().detect_stall(np.linspace(10, 0, 101), np.zeros(101))


@case("diagnostics", "detect_stall with an all-NaN rate (e.g. from a failed run)", ["rate", "finite"],
      check=lambda r: ("SILENT", f"returned stalled={r.stalled} budget={r.budget}: NaN rate read as 0 (no excitation)"))
def _():
    return pb().detect_stall(np.linspace(0, 10, 101), np.full(101, np.nan))


@case("diagnostics", "StallCriterion(duration=-1)", ["duration", "positive"])
def _():
    return pb().StallCriterion(duration=-1.0)


@case("diagnostics", "check_stall on a result whose settings lack gamma", ["gamma"])
def _():
    r = mini_sim()
    r.settings.pop("gamma", None)
    return pb().check_stall(r)


@case("results", "to_pandas()/excitation() of a run that failed before its first output time",
      check=lambda v: ("CORRECT", f"to_pandas -> {v[0]} rows; {v[1]}"))
def _():
    beta = lambda x, th, t: np.array([np.nan if t > 0.1 else 1.0])
    r = mini_sim(ctrl=pb().CertaintyEquivalentController(beta, m=1), t_eval=[0.5, 1.0])
    df = r.to_pandas()
    try:
        d = pb().excitation(r)
        ex = f"excitation ok (N={d.t.size})"
    except ValueError as exc:
        ex = f"excitation ValueError: {exc}"
    return len(df), f"status={r.status} {ex}"


@case("identify", "identify with t as numeric strings (object dtype '0.01', ...)", ["t", "numeric"])
def _():
    df = duffing_log()
    df["t"] = df["t"].map(lambda v: f"{v:.2f}")
    return ident(df)


@case("identify", "identify with jittered (irregular) stamps: still exact",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-3),
                      lambda r: f"theta={r.theta.round(5).to_dict()} method={r.method['name']}"))
def _():
    from powerbalance.examples import rigs
    return ident(rigs.make_log("duffing", t_final=20.0, rate=100.0, jitter=0.3))


@case("identify", "identify with Unix-epoch stamps (t + 1.7e9 s)",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-3),
                      lambda r: f"theta={r.theta.round(5).to_dict()} method={r.method['name']}"))
def _():
    df = duffing_log()
    df["t"] = df["t"] + 1.7e9
    return ident(df)


@case("identify", "identify with NaN only in an unused extra column (ignored)",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-4),
                      lambda r: f"theta={r.theta.round(5).to_dict()}"))
def _():
    df = duffing_log()
    df["comment"] = np.nan
    return ident(df)


@case("identify", "identify method='oe' with a model file without dynamics", ["dynamics"])
def _():
    m = load_toml("nodyn.toml", toml_with(dynamics=None))
    return pb().identify(m, duffing_log(), method="oe")


@case("identify", "identify from a corrupt .parquet file", ["data", "read"])
def _():
    p = write("bad.parquet", b"PAR1 this is not parquet")
    return ident(str(p))


@case("identify", "identify from a CSV with a UTF-8 BOM (Excel export)",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=1e-4),
                      lambda r: f"theta={r.theta.round(5).to_dict()}"))
def _():
    p = DATA / "bom.csv"
    DATA.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"\xef\xbb\xbf" + duffing_log().to_csv(index=False).encode())
    return ident(str(p))


@case("identify", "identify a core PowerBalance without names=", ["names"])
def _():
    c = circuit()
    return pb().identify(c.power_balance, duffing_log())


@case("identify", "identify on a 30 dB noisy log: output error within 2 %",
      check=chk_value(lambda r: np.allclose(r.theta.to_numpy(), [1.5, 4.0, 2.0, 0.4], rtol=2e-2),
                      lambda r: f"theta={r.theta.round(4).to_dict()} method={r.method['name']}"))
def _():
    from powerbalance.examples import rigs
    return ident(rigs.make_log("duffing", t_final=20.0, rate=100.0, snr_db=30))



@case("regression", "from_data without y_p although the circuit's supply b_s = E*x1 reads y_p (zeros used)",
      ["y_p"], check=chk_value(lambda v: v < 1e-3, lambda v: f"relative residual |Y - Omega^T G| / |Y_true| = {v:.3g}: "
                                                          "Y is identically 0 (y_p defaulted to zeros), no warning"))
def _():
    c = circuit()
    t, x, u, y = circ_log()
    reg = c.pbep(10.0)
    Ytrue, _ = reg.from_data(t, x, u, y)
    Y, Om = reg.from_data(t, x, u)
    return float(np.max(np.abs(Y[:, 0] - Om[:, :, 0] @ c.G(c.THETA))) / np.max(np.abs(Ytrue)))


@case("symbolic", "check_monotone P = diag(1, -1) (indefinite)", ["P", "positive definite"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1, t1 ** 2, t2], {t1: (0.1, 3), t2: (0.1, 3)}, T=T_C, P=np.diag([1.0, -1.0]))


@case("symbolic", "check_monotone G of 1 entry for 2 parameters (p < q)", ["p", "q"])
def _():
    sp, x1, x2, u, E, t1, t2 = syms()
    return pb().check_monotone([t1 + t2], {t1: (0.1, 3), t2: (0.1, 3)})


@case("identify", "identify with the state columns q and v swapped (log inconsistent with the model)",
      ["columns"])
def _():
    return ident(duffing_log().rename(columns={"q": "v", "v": "q"}))


@case("regression", "pb.adjugate of a (2, 3) matrix", ["A", "square"])
def _():
    return pb().adjugate(np.ones((2, 3)))


@case("regression", "pb.adjugate of a complex matrix [[1+1j, 0], [0, 1]]", ["A", "complex"],
      check=chk_value(lambda v: False, lambda v: f"accepted; imaginary part dropped: adj = {v.tolist()}"))
def _():
    return pb().adjugate(np.array([[1.0 + 1j, 0.0], [0.0, 1.0]]))


# ================================================================================================ runner
CRASH_TYPES = {"IndexError", "KeyError", "AttributeError", "LinAlgError", "ZeroDivisionError", "OverflowError",
               "MemoryError", "UnboundLocalError", "NameError", "RecursionError", "AssertionError",
               "NotImplementedError", "SystemError", "TypingError", "NumbaError", "LoweringError",
               "UnsupportedError", "IntCastingNaNError", "ParserError", "EmptyDataError", "UFuncTypeError"}


def classify_exception(exc, tb_frames, expect):
    name = type(exc).__name__
    mod = type(exc).__module__ or ""
    msg = str(exc)
    if name in CRASH_TYPES or mod.split(".")[0] in ("numba", "scipy", "pandas"):
        return "CRASH"
    if isinstance(exc, Warning):
        return "MISLEADING"
    if not expect:
        return "REVIEW"
    if all(w.lower() in msg.lower() for w in expect):
        return "CLEAR"
    return "MISLEADING"


def summarize_value(v):
    try:
        from powerbalance.results import SimulationResult
        if isinstance(v, SimulationResult):
            return (f"SimulationResult status={v.status} msg={v.message[:100]!r} N={v.t.size} "
                    f"t_end={v.t[-1] if v.t.size else None} finite_x={finite(v.x)} finite_theta={finite(v.theta_hat)}"
                    + (f" theta_hat[-1]={np.round(v.theta_hat[-1], 4).tolist()}" if v.t.size else ""))
    except Exception:  # noqa: BLE001
        pass
    if isinstance(v, np.ndarray):
        return f"ndarray shape={v.shape} finite={finite(v) if v.dtype.kind in 'fiu' else '?'} " \
               f"values={np.array2string(v, precision=4, threshold=8)[:120]}"
    if isinstance(v, tuple) and len(v) == 2 and all(isinstance(a, np.ndarray) for a in v):
        return f"(Y, Omega) shapes {v[0].shape}, {v[1].shape} finite={finite(v[0]) and finite(v[1])}"
    return f"{type(v).__name__}: {repr(v)[:150]}"


def run_case(c):
    rec = dict(id=c["id"], layer=c["layer"], desc=c["desc"], expect=list(c["expect"]))
    if c["marker"]:
        marker_path(c["marker"]).unlink(missing_ok=True)
    t0 = time.time()
    with warnings.catch_warnings(record=True) as wl:
        warnings.simplefilter("always")
        try:
            v = c["fn"]()
        except BaseException as exc:  # noqa: BLE001
            tb = traceback.extract_tb(exc.__traceback__)
            rec.update(kind="exc", exc_type=type(exc).__name__, message=str(exc),
                       tb_depth=len(tb), tb_last=f"{tb[-1].filename}:{tb[-1].lineno}" if tb else "",
                       auto=classify_exception(exc, tb, c["expect"]))
        else:
            rec.update(kind="ret", summary=summarize_value(v))
            if c["check"] is not None:
                cls, s = c["check"](v)
                rec.update(auto=cls, summary=s)
            else:
                rec.update(auto="REVIEW")
        rec["warnings"] = sorted({f"{w.category.__name__}: {str(w.message)[:100]}" for w in wl})[:4]
    rec["seconds"] = round(time.time() - t0, 2)
    if c["marker"]:
        rec["marker_exists"] = marker_path(c["marker"]).exists()
        if rec["marker_exists"]:
            rec["auto"] = "EXECUTED"
    return rec


def child(group, start, out):
    os.chdir(REVIEW)
    cases = [c for c in CASES if c["layer"] == group]
    with open(out, "a") as fh:
        for c in cases[start:]:
            fh.write(json.dumps({"start": c["id"]}) + "\n")
            fh.flush()
            rec = run_case(c)
            fh.write(json.dumps(rec, default=str) + "\n")
            fh.flush()


def run_all():
    OUT.unlink(missing_ok=True)
    for p in REVIEW.glob("PWNED_*"):
        p.unlink()
    groups = list(dict.fromkeys(c["layer"] for c in CASES))
    for g in groups:
        cases = [c for c in CASES if c["layer"] == g]
        start = 0
        while start < len(cases):
            proc = subprocess.Popen([PY, __file__, "child", g, str(start), str(OUT)])
            last = time.time()
            seen = _lines()
            while proc.poll() is None:
                time.sleep(0.5)
                now = _lines()
                if now != seen:
                    seen, last = now, time.time()
                elif time.time() - last > HANG_S:
                    proc.kill()      # the child this runner started, by its own handle
                    proc.wait()
                    break
            done = {r["id"] for r in _records() if "kind" in r}
            started = [r["start"] for r in _records() if "start" in r]
            cur = started[-1] if started else None
            if cur and cur not in done:      # hung or killed mid-case
                c = next(c for c in cases if c["id"] == cur)
                with open(OUT, "a") as fh:
                    fh.write(json.dumps(dict(id=cur, layer=g, desc=c["desc"], expect=list(c["expect"]), kind="hang",
                                             exc_type="hang/killed", message=f"no result after {HANG_S} s "
                                             f"(exit code {proc.returncode})", auto="CRASH")) + "\n")
            ids = [c["id"] for c in cases]
            done = {r["id"] for r in _records() if "kind" in r}
            remaining = [i for i, cid in enumerate(ids) if cid not in done]
            if not remaining:
                break
            start = remaining[0]
        print(f"group {g}: done", flush=True)
    for p in REVIEW.glob("PWNED_*"):
        print("MARKER FOUND:", p)


def _lines():
    return OUT.stat().st_size if OUT.exists() else 0


def _records():
    if not OUT.exists():
        return []
    return [json.loads(ln) for ln in OUT.read_text().splitlines() if ln.strip()]


if __name__ == "__main__":
    cmd = sys.argv[1] if len(sys.argv) > 1 else "run"
    if cmd == "child":
        child(sys.argv[2], int(sys.argv[3]), sys.argv[4])
    elif cmd == "one":
        os.chdir(REVIEW)
        for cid in sys.argv[2:]:
            c = next(c for c in CASES if c["id"] == cid)
            print(json.dumps(run_case(c), indent=1, default=str))
    elif cmd == "list":
        for c in CASES:
            print(c["id"], c["layer"], c["desc"])
        print(len(CASES), "cases")
    elif cmd == "rerun":
        os.chdir(REVIEW)
        recs = [json.loads(ln) for ln in OUT.read_text().splitlines() if ln.strip()]
        for cid in sys.argv[2:]:
            c = next(c for c in CASES if c["id"] == cid)
            new = run_case(c)
            recs = [r for r in recs if r.get("id") != cid and r.get("start") != cid] + [new]
            print(cid, new["auto"], new.get("summary") or new.get("message"))
        OUT.write_text("".join(json.dumps(r, default=str) + "\n" for r in recs))
    elif cmd == "run":
        run_all()
    elif cmd == "table":
        import make_table
        make_table.main()
