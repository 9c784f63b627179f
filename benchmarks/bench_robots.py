"""Real robots (issue 13): PBEP vs the standard torque regressor (claim C4 rows), costs, payload identification.

For the library's two-link arm, the UR5 (6 DOF) and the Panda (7 DOF, fingers
locked), built by :func:`powerbalance.robot_model` from Pinocchio:

* **C4 rows** (as ``benchmarks/bench_c4.py``): for the PBEP, ``p`` columns
  (entries of ``G``), ``p`` Omega entries (scalar Y), structurally non-zero
  ones, ``p + 2`` filter channels; for the standard regressor of robotics
  (Pinocchio's ``computeJointTorqueRegressor`` ``Y_tau(q, v, a) pi = tau``,
  filtered as ``pF[W_high] + F[W_low]`` with ``W_high = M(q) v`` regressor),
  ``n_w`` columns, ``nv x n_w`` Omega entries, non-zero ones, channels
  ``nz(W_high) + nz(W_low) + 2 nv``. "Structurally non-zero": non-zero at any
  of 64 random states (|.| > 1e-10 of the largest entry). "Base": the
  numerical rank of the stacked regressor over the random states (for the
  PBEP of ``phi_S(x) - phi_S(x_0)``: constants are removed by ``pF``), i.e.
  the identifiable combinations. Two configurations: every standard parameter
  unknown (``unknown=None``, linear ``G``) and the payload (mass and centre of
  mass, q = 4, ``G`` = 10 monomials; standard: the last body's 10 columns).
* **Costs**: per sample of the online regression (``SampledRegression.step``),
  per row of ``PBEP.from_data``, per ``LSDEstimator.update`` (compiled step),
  medians of 7 blocks.
* **Payload identification** on the UR5 (computed torque, RK4 1 kHz, 5 s):
  offline ``identify`` and online LS+D, errors and the time to 1 %.

Run: ``python benchmarks/bench_robots.py`` (about a minute); writes
``benchmarks/results/robots/{c4_robots,cost_robots,payload_ur5}.{json,md}``.
"""

from __future__ import annotations

import json
import pathlib
import platform
import time

import numpy as np
import pinocchio as pin

import powerbalance as pb
from powerbalance.robots import (
    closed_loop_stiffness,
    computed_torque,
    simulate,
    sinusoid_reference,
)

OUT = pathlib.Path(__file__).parent / "results" / "robots"
ROBOTS = ("two_link", "ur5", "panda")
PAYLOAD = {"mass": 1.5, "com": [0.02, -0.03, 0.08]}
RNG = np.random.default_rng(13)


def _states(robot, K=64):
    q = RNG.uniform(-np.pi, np.pi, (K, robot.nv))
    v = RNG.uniform(-2, 2, (K, robot.nv))
    a = RNG.uniform(-5, 5, (K, robot.nv))
    return q, v, a


def _rank(rows):
    s = np.linalg.svd(np.asarray(rows), compute_uv=False)
    return int(np.sum(s > 1e-9 * s[0]))


def _nz(mats):
    A = np.max(np.abs(np.asarray(mats)), axis=0)
    return int(np.sum(A > 1e-10 * A.max()))


def c4_rows(name, payload: bool):
    unknown = ["payload.mass", "payload.com"] if payload else None
    robot = pb.robot_model(name, unknown, payload=PAYLOAD if payload else None)
    model, data = robot.at(robot.theta_nominal)
    q, v, a = _states(robot)
    K = q.shape[0]
    phi = np.array([robot.A.T @ robot.energy_regressor(np.concatenate([q[k], v[k]])) for k in range(K)])
    cols = slice(10 * (robot.nb - 1), 10 * robot.nb) if payload else slice(0, 10 * robot.nb)
    Y = [np.array(pin.computeJointTorqueRegressor(model, data, q[k], v[k], a[k]))[:, cols] for k in range(K)]

    def W_high(qq, vv):
        return (np.array(pin.computeJointTorqueRegressor(model, data, qq, np.zeros_like(vv), vv))
                - np.array(pin.computeJointTorqueRegressor(model, data, qq, np.zeros_like(vv), np.zeros_like(vv))))[:, cols]

    Wh, Wl = [], []
    for k in range(K):
        Wh.append(W_high(q[k], v[k]))
        eps = 1e-6
        dW = (W_high(q[k] + eps * v[k], v[k]) - W_high(q[k] - eps * v[k], v[k])) / (2 * eps)
        Wl.append(np.array(pin.computeJointTorqueRegressor(model, data, q[k], v[k], np.zeros(robot.nv)))[:, cols] - dW)
    system = f"{name} ({'payload, q = 4' if payload else f'all standard, q = {robot.q}'})"
    n_w = cols.stop - cols.start
    return [
        dict(system=system, regressor="PBEP (energy)", size=robot.p, entries=robot.p, nonzero=_nz(phi),
             channels=robot.p + 2, base=_rank(phi[1:] - phi[0])),
        dict(system=system, regressor="standard (torque, Pinocchio)", size=n_w, entries=robot.nv * n_w,
             nonzero=_nz(Y), channels=_nz(Wh) + _nz(Wl) + 2 * robot.nv, base=_rank(np.vstack(Y))),
    ]


def _median_time(fn, n_calls, blocks=7):
    fn()
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(n_calls):
            fn()
        times.append((time.perf_counter() - t0) / n_calls)
    return float(np.median(times))


def cost_rows(name, payload: bool):
    unknown = ["payload.mass", "payload.com"] if payload else None
    robot = pb.robot_model(name, unknown, payload=PAYLOAD if payload else None)
    q, v, _ = _states(robot, 200)
    X = np.hstack([q, v])
    U = RNG.normal(size=(200, robot.nv))
    reg = robot.pbep(10.0)
    online = reg.sampled()
    online.start(X[0], U[0], X[0, robot.nv:])
    k = [0]

    def step():
        k[0] = (k[0] + 1) % 200
        return online.step(1e-3, X[k[0]], U[k[0]], X[k[0], robot.nv:])

    t_step = _median_time(step, 200)
    t = np.arange(200) * 1e-3
    t_rows = _median_time(lambda: reg.from_data(t, X, U), 1, blocks=5) / 200
    est = robot.lsd_estimator(f0=1e6, gamma=20.0)
    Y, Om = step()
    y, om = float(Y[0]), np.ascontiguousarray(Om[:, 0])
    t_est = _median_time(lambda: est.update(y, om, 1e-3), 200)
    return dict(robot=name, unknowns="payload" if payload else "all standard", nv=robot.nv, q=robot.q, p=robot.p,
                t_sample=t_step, t_from_data_row=t_rows, t_update=t_est, backend=est.backend)


def payload_experiment():
    ur5 = pb.robot_model("ur5", ["payload.mass", "payload.com"], payload=PAYLOAD, friction=0.1)
    truth = ur5.theta_nominal.copy()
    q0 = np.array([0.0, -1.2, 1.4, -1.0, -1.3, 0.3])
    amp = np.array([[0.6, 0.2], [0.4, 0.15], [0.5, 0.2], [0.7, 0.3], [0.8, 0.3], [1.0, 0.4]])
    w = np.array([[1.1, 3.7], [1.7, 4.3], [2.3, 5.9], [2.9, 6.7], [3.1, 7.3], [3.7, 8.9]])
    ref = sinusoid_reference(q0, amp, w)
    theta_hat0 = np.array([0.5, 0.0, 0.0, 0.05])
    ctrl = computed_torque(ur5, ref, theta_hat0, kp=100.0, kd=20.0)
    qd, vd, _ = ref(0.0)
    t0 = time.perf_counter()
    t, X, U = simulate(ur5, ctrl, np.concatenate([qd, vd]), 5.0, dt=1e-3, theta=truth)
    t_sim = time.perf_counter() - t0
    stiff = closed_loop_stiffness(ur5, ctrl, t, X, theta=truth, n_points=10)
    t0 = time.perf_counter()
    res = ur5.identify(ur5.log(t, X, U))
    t_id = time.perf_counter() - t0
    off = (res.theta.values - truth) / truth
    reg = ur5.pbep(10.0).sampled()
    est = ur5.lsd_estimator(theta0=theta_hat0, f0=1e6, gamma=20.0)
    reg.start(X[0], U[0], X[0, 6:])
    hist = [theta_hat0]
    for k in range(1, t.size):
        Y, Om = reg.step(1e-3, X[k], U[k], X[k, 6:])
        hist.append(est.update(float(Y[0]), np.ascontiguousarray(Om[:, 0]), 1e-3))
    hist = np.array(hist)
    ok = np.all(np.abs(hist - truth) <= 0.01 * np.abs(truth), axis=1)
    bad = np.flatnonzero(~ok)
    t1 = round(float(t[bad[-1] + 1]), 6) if bad.size and bad[-1] + 1 < t.size else (0.0 if not bad.size else None)
    return dict(params=list(ur5.params), truth=truth.tolist(), theta_hat0=theta_hat0.tolist(),
                loop="computed torque with the payload-free guess theta_hat0, Kp = 100, Kd = 20; friction 0.1 N m s",
                integrator="RK4, 1 kHz, 5 s", rho=stiff["rho"], rho_dt=stiff["rho_dt"], t_simulate=t_sim,
                offline=dict(theta=res.theta.values.tolist(), relative_error=off.tolist(), method=res.method["name"],
                             t_identify=t_id),
                online=dict(estimator="LSDEstimator f0 = 1e6, gamma = 20, lam = 10 (first-order F)",
                            theta=hist[-1].tolist(), relative_error=((hist[-1] - truth) / truth).tolist(),
                            time_to_1_percent=t1))


def c4_markdown(rows):
    lines = ["## Claim C4 on real robots: PBEP vs the torque regressor (Pinocchio)", "",
             "Measured by `benchmarks/bench_robots.py` (issue 13). *p / n_w*: columns; *Omega entries*: p for "
             "the PBEP (scalar Y), nv x n_w for the torque regressor, structurally non-zero in brackets (non-zero "
             "at any of 64 random states); *channels*: filter states (first-order F; standard: "
             "pF[W_high] + F[W_low] + 2 nv); *base*: numerical rank over the 64 states (identifiable "
             "combinations). Payload rows: standard = the last body's 10 columns.", "",
             "| system | regressor | p / n_w | Omega entries | channels | base |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['system']} | {r['regressor']} | {r['size']} | {r['entries']} ({r['nonzero']}) | "
                     f"{r['channels']} | {r['base']} |")
    return "\n".join(lines) + "\n"


def cost_markdown(rows):
    lines = ["## Robot models: cost per sample and per estimator update", "",
             f"Measured by `benchmarks/bench_robots.py` on {platform.processor() or platform.machine()}, "
             f"Python {platform.python_version()}, Pinocchio {pin.__version__}: medians of 7 blocks of 200 calls "
             "(shared 2-core machine: differences below ~1.5x are noise).", "",
             "| robot | unknowns | nv | q | p | regression sample [us] | from_data per row [us] | "
             "LS+D update [us] |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['unknowns']} | {r['nv']} | {r['q']} | {r['p']} | "
                     f"{r['t_sample'] * 1e6:.1f} | {r['t_from_data_row'] * 1e6:.1f} | {r['t_update'] * 1e6:.1f} |")
    return "\n".join(lines) + "\n"


def payload_markdown(r):
    f = ", ".join
    return ("## UR5 payload identification (simulated, noise free)\n\n"
            f"{r['loop']}; {r['integrator']}; measured spectral radius of the closed loop {r['rho']:.3g} 1/s "
            f"(rho h = {r['rho_dt']:.3g}).\n\n| | " + " | ".join(r["params"]) + " |\n" + "|---" * (len(r["params"]) + 1)
            + "|\n| truth | " + " | ".join(f"{v:.4g}" for v in r["truth"]) + " |\n"
            f"| offline `identify` ({r['offline']['method']}, {r['offline']['t_identify']:.2f} s) rel. error | "
            + " | ".join(f"{v:.2e}" for v in r["offline"]["relative_error"]) + " |\n"
            "| online LS+D at 5 s, rel. error | " + " | ".join(f"{v:.2e}" for v in r["online"]["relative_error"])
            + f" |\n\nOnline: within 1 % of every parameter from t = {r['online']['time_to_1_percent']} s on "
            f"({r['online']['estimator']}; start {f(map(str, r['theta_hat0']))}).\n")


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    c4 = []
    for name in ROBOTS:
        for payload in (False, True):
            c4 += c4_rows(name, payload)
    (OUT / "c4_robots.json").write_text(json.dumps(c4, indent=1))
    (OUT / "c4_robots.md").write_text(c4_markdown(c4))
    print(c4_markdown(c4))
    cost = [cost_rows(name, payload) for name in ROBOTS for payload in (True, False)]
    (OUT / "cost_robots.json").write_text(json.dumps(cost, indent=1))
    (OUT / "cost_robots.md").write_text(cost_markdown(cost))
    print(cost_markdown(cost))
    pay = payload_experiment()
    (OUT / "payload_ur5.json").write_text(json.dumps(pay, indent=1))
    (OUT / "payload_ur5.md").write_text(payload_markdown(pay))
    print(payload_markdown(pay))


if __name__ == "__main__":
    main()
