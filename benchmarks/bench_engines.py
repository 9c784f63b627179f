"""Engines side by side on the circuit (issues 11 and 12): warm, cold, batch and accuracy, one run.

For each estimator (``gd``, ``lsd``, ``drem``, the example's settings of ``circuit.simulate(kind)``), 20 s
simulated, 2001 output points:

1. ``plain``: the plain user script of ``bench_closed_loop.py`` (one numpy ``rhs(t, s)`` of the whole loop,
   adjugate by cofactors, ``solve_ivp(method="LSODA", rtol=1e-9)`` with the fastest ``atol`` of a short list
   that meets the accuracy target); for G+D it *is* ``bench_closed_loop.user_script``, for LS+D and DREM the
   same script with the estimator's equations written the same way;
2. ``scipy``: ``circuit.simulate(kind, stall=None)`` (the library's default engine: LSODA rtol 1e-9, atol 1e-11);
3. ``fast``: ``circuit.simulate(kind, engine="fast", stall=None)``; when it raises (not supported) that is
   recorded, and when it runs the engine it reports (``result.engine``, ``settings["method"]``) is recorded;
4. ``casadi``: the same loop as ONE CasADi SX function (``casadi_loop.py``), CVODES (BDF, AD Jacobian),
   tolerances chosen by a scan: the loosest that gives the compiled engine's theta_hat accuracy (where the
   compiled engine runs) or the accuracy target (1e-6 on theta_hat over the grid, where it does not);
   ``casadi-cg``: the same with the field and its Jacobian as C code (CasADi codegen, gcc -O2, cached).

Measured: warm median wall time (interleaved rounds, >= 5 repeats; machine load recorded with each sample),
accuracy against a tight reference (LSODA at rtol = atol = 1e-12 via ``circuit.simulate``; CVODES at
rtol 1e-12 is checked against it), cold time (fresh process: imports + build + first run; numba with its
cache as left by the warm runs and with an empty ``NUMBA_CACHE_DIR``; CasADi codegen with its .so cache and
with an empty one), and a batch over a theta_hat(0) grid on [0, 3]^2 (32 x 32 = 1024 runs; ``--quick``:
6 x 6), for the compiled engine through ``powerbalance.sweeps.sweep`` (as ``bench_sweep.py``, 401 output
points) and for CasADi as a loop over ``F(x0=...)`` and as ``F.map(N, "thread", 2)``, with the outcomes
compared start by start.

Usage::

    python benchmarks/bench_engines.py [--quick] [--repeat 7] [--batch-n 32] [--estimators gd,lsd,drem]
                                       [--no-cold] [--no-empty-cache] [--out DIR]

Writes ``DIR/engines.json`` (``engines_quick.json`` with ``--quick``) and ``DIR/table.md``
(``table_quick.md``), DIR default ``benchmarks/results/engines``; both written atomically.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
from scipy.integrate import solve_ivp

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import bench_closed_loop as BCL  # noqa: E402  (the plain script of G+D, its target and grid)

T_FINAL, N_POINTS = BCL.T_FINAL, BCL.N_POINTS
TARGET_THETA, TARGET_X = BCL.TARGET_THETA, BCL.TARGET_X
ESTIMATORS = ("gd", "lsd", "drem")
THETA = np.array([BCL.TH1, BCL.TH2])

# ----------------------------------------------------------------------------------------------
# (1) the plain script: bench_closed_loop's rhs for G+D; the same script for LS+D and DREM
# ----------------------------------------------------------------------------------------------
F0_LSD = 1e4                      # circuit.LSD
MU_DREM, SCALE_DREM = 1.0, 30.0   # circuit.EXAMPLE.drem (a = 0)


def _plant_filters(s):
    """x, the four filters of bench_closed_loop.rhs, Y and Omega (shared by the three scripts)."""
    x1, x2 = s[0], s[1]
    zy, z1, z2, z3 = s[2], s[3], s[4], s[5]
    th = s[-2:]
    u = -BCL.KP * (th[1] * BCL.KAPPA ** 2 / BCL.E * x2 - BCL.KAPPA * x1) + BCL.E / BCL.KAPPA
    dx1 = (-x2 * u + BCL.E) / BCL.TH1
    dx2 = (-BCL.TH2 * x2 + x1 * u) / BCL.TH1 ** BCL.ALPHA
    L = BCL.LAM
    dzy = L * (BCL.E * x1 - zy)
    dz1 = L * (0.5 * x1 ** 2 - z1)
    dz2 = L * (0.5 * x2 ** 2 - z2)
    dz3 = L * (x2 ** 2 - z3)
    return [dx1, dx2, dzy, dz1, dz2, dz3], zy, np.array([dz1, dz2, z3]), th


def rhs_lsd(t, s):
    """x (2), filters (4), M (9), N (3), theta_hat (2): M' = Omega Omega^T, N' = Omega Y (LSDEstimator, beta = 0)."""
    head, Y, Om, th = _plant_filters(s)
    M = s[6:15].reshape(3, 3)
    N = s[15:18]
    dM = np.outer(Om, Om)
    dN = Om * Y
    den = np.linalg.det(M + np.eye(3) / F0_LSD)
    Delta = np.linalg.det(M) / den
    calY = BCL.adj3(M) @ N / den
    G_hat = np.array([th[0], th[0] ** BCL.ALPHA, th[1]])
    dth = BCL.GAMMA * Delta * BCL.PT @ (calY - Delta * G_hat)
    return np.concatenate([head, dM.ravel(), dN, dth])


def rhs_drem(t, s):
    """x (2), filters (4), Omega_e (9), Y_e (3), theta_hat (2): Kreisselmeier extension, a = 0, mu = 1, s = 30."""
    head, Y, Om, th = _plant_filters(s)
    Oe = s[6:15].reshape(3, 3)
    Ye = s[15:18]
    w = 1.0 / (1.0 + MU_DREM * (Om @ Om))
    dOe = w * np.outer(Om, Om)
    dYe = w * Om * Y
    A = SCALE_DREM * Oe
    Delta = np.linalg.det(A)
    calY = BCL.adj3(A) @ (SCALE_DREM * Ye)
    G_hat = np.array([th[0], th[0] ** BCL.ALPHA, th[1]])
    dth = BCL.GAMMA * Delta * BCL.PT @ (calY - Delta * G_hat)
    return np.concatenate([head, dOe.ravel(), dYe, dth])


def plain_script(kind, atol, t_final=T_FINAL, n_points=N_POINTS):
    """``solve_ivp(LSODA, rtol=1e-9, atol)`` of the plain script; ``(sol, x (N, 2), theta_hat (N, 2))``."""
    if kind == "gd":
        sol = BCL.user_script(atol) if (t_final, n_points) == (T_FINAL, N_POINTS) else None
        if sol is None:
            raise ValueError("the G+D plain script runs bench_closed_loop's grid")
    else:
        s0 = np.zeros(20)
        s0[18:20] = [0.5, 0.5]
        f = rhs_lsd if kind == "lsd" else rhs_drem
        sol = solve_ivp(f, (0.0, t_final), s0, method="LSODA", rtol=1e-9, atol=atol,
                        t_eval=np.linspace(0.0, t_final, n_points))
    return sol, sol.y[:2].T, sol.y[-2:].T


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def load() -> float:
    return float(os.getloadavg()[0]) if hasattr(os, "getloadavg") else float("nan")


def accuracy(x, th, ref) -> dict:
    """theta_hat(20 s) relative error, theta_hat and x max abs error over the grid, against ``ref``."""
    return {"theta_final_rel": float(np.max(np.abs(th[-1] - ref.theta_hat[-1]) / np.abs(ref.theta_hat[-1]))),
            "theta_max_abs": float(np.abs(th - ref.theta_hat).max()),
            "x_max_abs": float(np.abs(x - ref.x).max())}


def meets(acc, target_theta) -> bool:
    return acc["theta_max_abs"] <= target_theta and acc["x_max_abs"] <= TARGET_X


def timed(fn):
    t0, c0, l0 = time.perf_counter(), time.process_time(), load()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0, l0


def summary(samples) -> dict:
    """Medians of ``(wall, cpu, load[, position])`` samples; with positions (the call's index in its round's group
    of calls), also the median of the first calls (right after another contender: cold caches) and of the
    repeats."""
    w = [s[0] for s in samples]
    c = [s[1] for s in samples]
    ld = [s[2] for s in samples]
    out = {"wall_median_s": float(np.median(w)), "wall_min_s": float(np.min(w)), "wall_max_s": float(np.max(w)),
           "cpu_median_s": float(np.median(c)), "n": len(w), "load_median": float(np.median(ld)),
           "load_max": float(np.max(ld))}
    first = [s[0] for s in samples if len(s) > 3 and s[3] == 0]
    repeats = [s[0] for s in samples if len(s) > 3 and s[3] > 0]
    if first and repeats:
        out.update(wall_median_first_s=float(np.median(first)), wall_median_repeat_s=float(np.median(repeats)))
    return out


def atomic_write(path, text):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# cold: fresh processes
# ----------------------------------------------------------------------------------------------
COLD = {
    "plain": ("import time; t0 = time.perf_counter(); import sys; sys.path.insert(0, {here!r}); "
              "import bench_engines as B; sol, x, th = B.plain_script({kind!r}, {atol!r}); "
              "print(time.perf_counter() - t0, sol.status)"),
    "scipy": ("import time; t0 = time.perf_counter(); from powerbalance.examples import circuit; "
              "r = circuit.simulate({kind!r}, stall=None); print(time.perf_counter() - t0, r.status)"),
    "fast": ("import time, warnings; warnings.simplefilter('ignore'); t0 = time.perf_counter(); "
             "from powerbalance.examples import circuit; "
             "r = circuit.simulate({kind!r}, engine='fast', stall=None); print(time.perf_counter() - t0, r.status)"),
    "casadi": ("import time; t0 = time.perf_counter(); import sys; sys.path.insert(0, {here!r}); "
               "import casadi_loop as C; cl = C.CasadiLoop({kind!r}, rtol={rtol!r}, atol={atol!r}, codegen={cg!r}); "
               "t, S = cl.run(); print(time.perf_counter() - t0, 0)"),
}


def cold_time(which, env_extra=None, **fmt) -> dict:
    env = dict(os.environ)
    env.update(env_extra or {})
    code = COLD[which].format(here=HERE, **fmt)
    l0 = load()
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed", "load": l0}
    inner, status = out.stdout.split()[-2:]
    return {"inside_s": float(inner), "process_s": wall, "status": int(float(status)), "load": l0}


# ----------------------------------------------------------------------------------------------
# one estimator
# ----------------------------------------------------------------------------------------------
CASADI_TOLS = ((1e-6, 1e-8), (3e-7, 3e-9), (1e-7, 1e-9), (3e-8, 3e-10), (1e-8, 1e-10), (3e-9, 3e-11),
               (1e-9, 1e-11), (3e-10, 3e-12), (1e-10, 1e-12))
BATCH_MAX_STEPS = 20000
PLAIN_ATOLS = (1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)


def bench_estimator(kind, args) -> dict:
    import casadi_loop as CL
    from powerbalance.examples import circuit

    res = {"estimator": kind, "load_start": load()}
    print(f"\n=== {kind} ===", flush=True)

    # reference
    t0 = time.perf_counter()
    ref = circuit.simulate(kind, rtol=1e-12, atol=1e-12, n_points=N_POINTS, stall=None)
    res["reference"] = {"what": f"circuit.simulate({kind!r}, rtol=1e-12, atol=1e-12) [LSODA]",
                        "seconds": time.perf_counter() - t0, "nfev": int(ref.nfev), "status": int(ref.status),
                        "theta_final": ref.theta_hat[-1].tolist()}
    failed = []
    for rt, at in ((1e-12, 1e-14), (1e-12, 1e-12), (1e-11, 1e-13)):
        try:
            cv_ref = CL.CasadiLoop(kind, rtol=rt, atol=at)
            _, S = cv_ref.run()
        except RuntimeError as exc:
            failed.append({"rtol": rt, "atol": at, "error": str(exc).strip().splitlines()[-1][-200:]})
            continue
        res["reference"]["cvodes_1e-12_vs_reference"] = dict(accuracy(cv_ref.x(S), cv_ref.theta_hat(S), ref),
                                                             rtol=rt, atol=at)
        break
    res["reference"]["cvodes_tight_failed"] = failed
    print(f"reference {res['reference']['seconds']:.1f} s; CVODES 1e-12 against it: "
          f"{res['reference']['cvodes_1e-12_vs_reference']}", flush=True)
    res["rhs_check"] = CL.check_against_library(kind)
    print(f"SX field vs ClosedLoop.rhs: {res['rhs_check']}", flush=True)

    # (3) fast: supported?
    fast = {"supported": False}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r, first, _, _ = timed(lambda: circuit.simulate(kind, engine="fast", n_points=N_POINTS, stall=None))
        fast.update(supported=r.engine == "fast", engine_reported=r.engine, status=int(r.status),
                    method=r.settings.get("method"), rtol=r.settings.get("rtol"), atol=r.settings.get("atol"),
                    nfev=int(r.nfev), nsteps=int(r.nsteps), first_call_in_process_s=first,
                    accuracy=accuracy(r.x, r.theta_hat, ref))
        if r.engine != "fast":
            fast["note"] = f"engine='fast' ran {r.engine!r} (fallback)"
    except Exception as exc:  # noqa: BLE001
        fast["error"] = f"{type(exc).__name__}: {exc}"
    res["fast"] = fast
    print(f"fast: {fast.get('error') or fast}", flush=True)
    target_theta = fast["accuracy"]["theta_max_abs"] if fast.get("supported") else TARGET_THETA
    res["target"] = {"theta_max_abs": target_theta, "x_max_abs": TARGET_X,
                     "why": "compiled engine's default accuracy" if fast.get("supported")
                     else "bench_closed_loop's target (compiled engine not available)"}

    # (1) plain script: fastest atol meeting the bench_closed_loop target
    scan, best = [], None
    for atol in PLAIN_ATOLS:
        (sol, x, th), el, _, _ = timed(lambda: plain_script(kind, atol))
        acc = accuracy(x, th, ref)
        ok = meets(acc, TARGET_THETA)
        scan.append({"atol": atol, "seconds": el, "nfev": int(sol.nfev), "meets": ok, **acc})
        print(f"plain LSODA rtol=1e-9 atol={atol:.0e}: {el * 1e3:7.0f} ms nfev {sol.nfev:6d} "
              f"theta {acc['theta_max_abs']:.1e} x {acc['x_max_abs']:.1e} {'ok' if ok else '-'}", flush=True)
        if ok and (best is None or el < best["seconds"]):
            best = scan[-1]
        if args.quick and best is not None:
            break
    res["plain"] = {"scan": scan, "chosen_atol": None if best is None else best["atol"]}
    if best is None:
        res["plain"]["note"] = "no atol of the list meets the target"
    plain_atol = best["atol"] if best else PLAIN_ATOLS[-1]

    # (4) CasADi tolerance scan: loosest meeting target_theta
    cscan, chosen = [], None
    for rtol, atol in CASADI_TOLS:
        cl = CL.CasadiLoop(kind, rtol=rtol, atol=atol)
        try:
            (_, S), el, _, _ = timed(cl.run)
        except RuntimeError as exc:     # CVODES gives up (measured: LS+D at rtol 1e-9, "CV_TOO_MUCH_WORK")
            cscan.append({"rtol": rtol, "atol": atol, "failed": str(exc).strip().splitlines()[-1][-160:]})
            print(f"CVODES rtol={rtol:.0e} atol={atol:.0e}: failed ({cscan[-1]['failed']})", flush=True)
            continue
        acc = accuracy(cl.x(S), cl.theta_hat(S), ref)
        ok = meets(acc, target_theta)
        cscan.append({"rtol": rtol, "atol": atol, "seconds": el, "meets": ok, **cl.stats(), **acc})
        print(f"CVODES rtol={rtol:.0e} atol={atol:.0e}: {el * 1e3:6.1f} ms steps {cl.stats().get('nsteps')} "
              f"theta {acc['theta_max_abs']:.1e} x {acc['x_max_abs']:.1e} {'ok' if ok else '-'}", flush=True)
        if ok:
            chosen = (rtol, atol)
            break
    res["casadi_scan"] = cscan
    if chosen is None:
        chosen = CASADI_TOLS[-1]
    rtol_c, atol_c = chosen
    cv = CL.CasadiLoop(kind, rtol=rtol_c, atol=atol_c)
    t0 = time.perf_counter()
    cvg = CL.CasadiLoop(kind, rtol=rtol_c, atol=atol_c, codegen=True)
    build_cg = time.perf_counter() - t0

    # warm, interleaved
    contenders = {
        "plain": lambda: plain_script(kind, plain_atol),
        "scipy": lambda: circuit.simulate(kind, n_points=N_POINTS, stall=None),
        "casadi": cv.run,
        "casadi-cg": cvg.run,
    }
    if fast.get("supported"):
        contenders["fast"] = lambda: circuit.simulate(kind, engine="fast", n_points=N_POINTS, stall=None)
    # The default call ("scipy": engine="auto") gets as many samples a round as the compiled row, and the order
    # turns each round: a call right after the plain script pays ~0.3-0.45 ms of cold caches (measured), which
    # the row always placed there used to carry alone.
    inner = {"plain": 1, "scipy": 3, "fast": 3, "casadi": 3, "casadi-cg": 3}
    samples = {k: [] for k in contenders}
    outs = {}
    names = list(contenders)
    for rnd in range(args.repeat):
        turn = rnd % len(names)
        for name in names[turn:] + names[:turn]:
            fn = contenders[name]
            for position in range(inner[name]):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    out, w, c, l0 = timed(fn)
                samples[name].append((w, c, l0, position))
                outs[name] = out
    warm = {k: summary(v) for k, v in samples.items()}
    sol, x, th = outs["plain"]
    warm["plain"].update(atol=plain_atol, rtol=1e-9, nfev=int(sol.nfev), accuracy=accuracy(x, th, ref))
    r = outs["scipy"]
    warm["scipy"].update(engine=r.engine, rtol=r.settings["rtol"], atol=r.settings["atol"], nfev=int(r.nfev),
                         accuracy=accuracy(r.x, r.theta_hat, ref))
    if "fast" in outs:
        r = outs["fast"]
        warm["fast"].update(engine=r.engine, method=r.settings.get("method"), rtol=r.settings.get("rtol"),
                            atol=r.settings.get("atol"), nfev=int(r.nfev), accuracy=accuracy(r.x, r.theta_hat, ref))
    for name, obj in (("casadi", cv), ("casadi-cg", cvg)):
        _, S = outs[name]
        warm[name].update(rtol=rtol_c, atol=atol_c, **obj.stats(), accuracy=accuracy(obj.x(S), obj.theta_hat(S), ref))
    warm["casadi-cg"]["build_first_s"] = build_cg
    base = warm["plain"]["wall_median_s"]
    for k in warm:
        warm[k]["speedup_vs_plain"] = base / warm[k]["wall_median_s"]
    res["warm"] = warm
    for k, v in warm.items():
        print(f"warm {k:10s} {v['wall_median_s'] * 1e3:9.2f} ms (x{v['speedup_vs_plain']:.0f} vs plain) "
              f"theta {v['accuracy']['theta_max_abs']:.1e} load {v['load_median']:.2f}"
              + (f" first {v['wall_median_first_s'] * 1e3:.2f} ms, repeats {v['wall_median_repeat_s'] * 1e3:.2f} ms"
                 if "wall_median_first_s" in v else ""), flush=True)

    # cold
    if not args.no_cold:
        cold = {"plain": cold_time("plain", kind=kind, atol=plain_atol),
                "scipy": cold_time("scipy", kind=kind),
                "casadi": cold_time("casadi", kind=kind, rtol=rtol_c, atol=atol_c, cg=False),
                "casadi-cg (cached .so)": cold_time("casadi", kind=kind, rtol=rtol_c, atol=atol_c, cg=True)}
        with tempfile.TemporaryDirectory(prefix="pb_casadi_cache_") as tmp:
            cold["casadi-cg (empty cache)"] = cold_time("casadi", {"PB_CASADI_CACHE": tmp}, kind=kind, rtol=rtol_c,
                                                        atol=atol_c, cg=True)
        if fast.get("supported"):
            cold["fast (numba cache)"] = cold_time("fast", kind=kind)
            if not args.no_empty_cache:
                with tempfile.TemporaryDirectory(prefix="pb_numba_cache_") as tmp:
                    cold["fast (empty numba cache)"] = cold_time("fast", {"NUMBA_CACHE_DIR": tmp}, kind=kind)
        else:
            cold["fast"] = {"error": fast.get("error", "not supported")}
        res["cold"] = cold
        for k, v in cold.items():
            print(f"cold {k:26s} {v.get('process_s', float('nan')):8.2f} s  {v.get('error', '')}", flush=True)

    # batch
    res["batch"] = (bench_batch(kind, args.batch_n, rtol_c, atol_c, fast.get("supported")) if not args.no_batch
                    else {"note": "not run (--no-batch)"})
    res["load_end"] = load()
    return res


def bench_batch(kind, n, rtol, atol, fast_ok) -> dict:
    import casadi as ca

    import casadi_loop as CL
    from powerbalance.sweeps import SweepSpec, sweep

    spec = {"example": "circuit", "estimator": kind, "t_final": T_FINAL, "engine": "fast",
            "axes": {"theta0": {"grid": [[0.0, 3.0, n], [0.0, 3.0, n]]}}}
    sp = SweepSpec.from_dict(spec)
    starts = np.array([sp.point(i)["theta0"] for i in range(sp.n_runs)], dtype=float)
    N = len(starts)
    out = {"grid": f"{n} x {n} over [0, 3]^2", "n_runs": N, "n_points": sp.n_points}
    print(f"batch: {N} runs", flush=True)

    # max_num_steps 20 000 (the default start needs <= 3 000 at the matched tolerances): a start where CVODES
    # cannot make progress fails in ~1 s instead of ~7 s at the 200 000 of the single runs
    cl = CL.CasadiLoop(kind, rtol=rtol, atol=atol, n_points=sp.n_points, max_num_steps=BATCH_MAX_STEPS)
    out["casadi_max_num_steps"] = BATCH_MAX_STEPS
    X0 = np.stack([cl.initial_state(th0) for th0 in starts], axis=1)     # (ns, N)
    q = cl.layout["q"]
    # loop
    l0 = load()
    t0 = time.perf_counter()
    finals = np.empty((N, q))
    failed = 0
    for k in range(N):
        try:
            S = np.asarray(cl.F(x0=X0[:, k])["xf"])
            finals[k] = S[-q:, -1]
        except RuntimeError:
            finals[k] = np.nan
            failed += 1
    wall = time.perf_counter() - t0
    err = np.max(np.abs(finals - THETA), axis=1)
    err1 = np.sum(np.abs(finals - THETA), axis=1)
    out["casadi_loop"] = {"wall_s": wall, "runs_per_s": N / wall, "load": l0, "n_failed": failed,
                          "n_final_err1_below_0.01": int(np.sum(err1 < 0.01)), "rtol": rtol, "atol": atol}
    print(f"  casadi loop: {wall:.2f} s ({N / wall:.0f} runs/s), {failed} failed, "
          f"{int(np.sum(err1 < 0.01))} with |theta_hat(20) - theta|_1 < 0.01", flush=True)
    # map, 2 threads
    for mode, nt in (("serial", 1), ("thread", 2)):
        if failed:
            out[f"casadi_map_{mode}{nt}"] = {"error": f"skipped: {failed} start(s) fail in the loop, and a mapped "
                                                      "integrator fails as a whole on the first of them"}
            continue
        try:
            Fm = cl.F.map(N, mode, nt) if mode == "thread" else cl.F.map(N)
            l0 = load()
            t0 = time.perf_counter()
            Sm = np.asarray(Fm(x0=ca.DM(X0))["xf"])
            wall = time.perf_counter() - t0
            fm = Sm[-q:, :].reshape(q, N, sp.n_points)[:, :, -1].T if Sm.shape[1] == N * sp.n_points else None
            same = None if fm is None else float(np.nanmax(np.abs(fm - finals)))
            out[f"casadi_map_{mode}{nt}"] = {"wall_s": wall, "runs_per_s": N / wall, "load": l0,
                                             "max_diff_vs_loop": same}
            print(f"  casadi map {mode} x{nt}: {wall:.2f} s ({N / wall:.0f} runs/s), diff vs loop {same}", flush=True)
        except RuntimeError as exc:
            out[f"casadi_map_{mode}{nt}"] = {"error": str(exc).splitlines()[-1][:300]}
            print(f"  casadi map {mode}: failed {exc}", flush=True)
    # compiled engine through the sweep
    if fast_ok:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sweep({**spec, "axes": {"theta0": {"grid": [[0.0, 3.0, 2], [0.0, 3.0, 2]]}}}, progress=False)  # warm
            l0 = load()
            t0 = time.perf_counter()
            ds = sweep(spec, progress=False)
            wall = time.perf_counter() - t0
        e_fast = ds["error"].values.ravel()
        conv = ds["converged"].values.ravel()
        agree = np.abs(e_fast - err)
        out["fast_sweep"] = {"wall_s": wall, "runs_per_s": N / wall, "load": l0, "n_failed": int(ds.attrs["n_failed"]),
                             "n_converged": int(ds.attrs["n_converged"]),
                             "engines": sorted(set(ds["engine"].values.ravel().tolist())),
                             "run_median_ms": 1e3 * float(np.median(ds["wall_s"].values))}
        # start by start: final error of each start, and converged (sweep: reached |.|_1 < tol) vs final err1 < tol
        out["agreement"] = {"max_abs_diff_final_error": float(np.nanmax(agree)),
                            "median_abs_diff_final_error": float(np.nanmedian(agree)),
                            "n_same_side_of_0.005": int(np.sum((err < 0.005) == (e_fast < 0.005))),
                            "n_fast_converged": int(conv.sum()),
                            "n_final_err_below_0.005_fast": int(np.sum(e_fast < 0.005)),
                            "n_final_err_below_0.005_casadi": int(np.sum(err < 0.005))}
        print(f"  fast sweep: {wall:.2f} s ({N / wall:.0f} runs/s), engines {out['fast_sweep']['engines']}; "
              f"agreement {out['agreement']}", flush=True)
    else:
        out["fast_sweep"] = {"error": "engine='fast' not supported for this estimator"}
    out["casadi_final_errors"] = {"n_err_below_0.005": int(np.sum(err < 0.005)),
                                  "median_err": float(np.nanmedian(err))}
    return out


# ----------------------------------------------------------------------------------------------
# table
# ----------------------------------------------------------------------------------------------
def fmt_ms(s):
    if s is None:
        return "-"
    return f"{s * 1e3:.2f} ms" if s < 0.01 else (f"{s * 1e3:.1f} ms" if s < 10 else f"{s:.1f} s")


def _ratio(r) -> str:
    return f"{r:.0f}x" if r >= 10 else f"{r:.2g}x"


def _cvodes_ref_note(ref) -> str:
    c = ref.get("cvodes_1e-12_vs_reference")
    s = "" if c is None else (f"CVODES at rtol={c['rtol']:.0e} atol={c['atol']:.0e} vs the reference: "
                              f"theta {c['theta_max_abs']:.1e}, x {c['x_max_abs']:.1e}.")
    for f in ref.get("cvodes_tight_failed", []):
        s += f" CVODES at rtol={f['rtol']:.0e} atol={f['atol']:.0e} failed ({f['error'][-80:]})."
    return s


def table(res) -> str:
    m = res["machine"]
    lines = [f"# Engines on the circuit, 20 s simulated ({res['when']}, {'quick' if res['quick'] else 'full'} run)",
             "",
             f"Machine: {m['cpus']} cores (shared), python {m['python']}, numpy {m['numpy']}, casadi {m['casadi']}; "
             f"load average at start {res['load_start']:.2f}, at end {res['load_end']:.2f}. Warm: median of "
             f"interleaved repeats ({res['repeat']} rounds); ratios are of medians from the same run. Accuracy "
             "against LSODA at rtol = atol = 1e-12: theta_hat(20) relative error, theta_hat and x max abs error "
             "over the 2001-point grid. 'first / repeats': medians of a round's first call of the contender (right "
             "after another contender's, on cold caches) and of its next calls.", ""]
    for kind, r in res["estimators"].items():
        lines += [f"## {kind}", ""]
        if "error" in r:
            lines += [f"failed: {r['error']}", ""]
            continue
        fast = r["fast"]
        lines.append(f"Compiled engine: {'runs' if fast.get('supported') else fast.get('error', fast.get('note'))}. "
                     f"Accuracy target for the CasADi tolerance choice: theta_hat within "
                     f"{r['target']['theta_max_abs']:.1e} ({r['target']['why']}). " + _cvodes_ref_note(r["reference"]))
        lines.append("")
        lines.append("| engine | settings | warm median | first / repeats | min | x plain | load (median) | "
                     "theta(20) rel err | theta max err | x max err | cold (fresh process) |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
        cold = r.get("cold", {})
        for name, w in r["warm"].items():
            if name == "plain":
                st = f"LSODA rtol=1e-9 atol={w['atol']:.0e}, nfev {w['nfev']}"
                c = cold.get("plain", {})
            elif name == "scipy":
                st = f"{w['engine']} rtol={w['rtol']:.2g} atol={w['atol']:.2g}, nfev {w['nfev']}"
                c = cold.get("scipy", {})
            elif name == "fast":
                st = f"{w['method']}, rtol={w['rtol']:.2g} atol={w['atol']:.2g}, nfev {w['nfev']}"
                c = None
            else:
                st = (f"CVODES BDF rtol={w['rtol']:.0e} atol={w['atol']:.0e}, {w.get('nsteps')} steps, "
                      f"nfev {w.get('nfevals')}" + (", C codegen" if name == "casadi-cg" else ", SX VM"))
                c = cold.get("casadi") if name == "casadi" else None
            a = w["accuracy"]
            if name == "fast":
                cs = "; ".join(f"{k.split('(', 1)[1].rstrip(')')}: {fmt_ms(v.get('process_s'))}"
                               for k, v in cold.items() if k.startswith("fast (")) or "-"
            elif name == "casadi-cg":
                cs = "; ".join(f"{k.split('(')[1].rstrip(')')}: {fmt_ms(v.get('process_s'))}"
                               for k, v in cold.items() if k.startswith("casadi-cg")) or "-"
            else:
                cs = fmt_ms(c.get("process_s")) if c else "-"
            fr = (f"{fmt_ms(w['wall_median_first_s'])} / {fmt_ms(w['wall_median_repeat_s'])}"
                  if "wall_median_first_s" in w else "-")
            lines.append(f"| {name} | {st} | {fmt_ms(w['wall_median_s'])} | {fr} | {fmt_ms(w['wall_min_s'])} | "
                         f"{_ratio(w['speedup_vs_plain'])} | {w['load_median']:.2f} | {a['theta_final_rel']:.1e} | "
                         f"{a['theta_max_abs']:.1e} | {a['x_max_abs']:.1e} | {cs} |")
        if not fast.get("supported"):
            lines.append(f"| fast | not supported: {fast.get('error', fast.get('note'))} | | | | | | | | | |")
        b = r["batch"]
        if "n_runs" not in b:
            lines += ["", f"Batch: {b.get('note', 'not run')}", ""]
            continue
        lines += ["", f"Batch, {b['n_runs']} runs ({b['grid']}, theta_hat(0) grid, {b['n_points']} output points):", ""]
        lines.append("| batch engine | wall | runs/s | load | notes |")
        lines.append("|---|---|---|---|---|")
        cl = b["casadi_loop"]
        lines.append(f"| CasADi CVODES, loop of F(x0) | {cl['wall_s']:.2f} s | {cl['runs_per_s']:.0f} | {cl['load']:.2f} | "
                     f"{cl['n_failed']} failed, {cl['n_final_err1_below_0.01']} with final |err|_1 < 0.01 |")
        for key in ("casadi_map_serial1", "casadi_map_thread2"):
            v = b.get(key, {})
            if "error" in v:
                lines.append(f"| CasADi {key[11:]} | failed | | | {v['error']} |")
            elif v:
                lines.append(f"| CasADi F.map, {key[11:]} | {v['wall_s']:.2f} s | {v['runs_per_s']:.0f} | "
                             f"{v['load']:.2f} | max diff vs loop {v['max_diff_vs_loop']} |")
        extra = b.get("casadi_loop_rtol1e-8")
        if extra:
            lines.append(f"| CasADi CVODES rtol=1e-8 atol=1e-10, loop (re-run after the full run) | {extra['wall_s']:.2f} s | "
                         f"{extra['runs_per_s']:.0f} | {extra['load']:.2f} | {extra['n_failed']} failed, "
                         f"{extra['n_final_err_below_0.005']} with final err < 0.005; single run "
                         f"{fmt_ms(extra['single_run_warm_median_s'])}, theta max err "
                         f"{extra['single_run_accuracy']['theta_max_abs']:.1e}. {extra['note']} |")
        fs = b.get("fast_sweep", {})
        if "error" in fs:
            lines.append(f"| compiled, pb.sweep | - | - | - | {fs['error']} |")
        else:
            ag = b["agreement"]
            lines.append(f"| compiled, pb.sweep (local) | {fs['wall_s']:.2f} s | {fs['runs_per_s']:.0f} | {fs['load']:.2f} | "
                         f"{fs['n_converged']} converged (sweep's criterion); final error vs CasADi start by start: "
                         f"max diff {ag['max_abs_diff_final_error']:.1e}, median {ag['median_abs_diff_final_error']:.1e}; "
                         f"final err < 0.005: fast {ag['n_final_err_below_0.005_fast']}, CasADi "
                         f"{ag['n_final_err_below_0.005_casadi']} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run: 3 rounds, 6 x 6 batch, no empty-cache cold")
    ap.add_argument("--repeat", type=int, default=None, help="interleaved rounds (default 7, quick 3)")
    ap.add_argument("--batch-n", type=int, default=None, help="grid side of the batch (default 32, quick 6)")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS))
    ap.add_argument("--no-cold", action="store_true")
    ap.add_argument("--no-batch", action="store_true", help="skip the 1024-run batch")
    ap.add_argument("--no-empty-cache", action="store_true", help="skip the empty-NUMBA_CACHE_DIR cold run (~100 s)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "engines"))
    ap.add_argument("--table-only", action="store_true", help="rewrite table.md from engines.json and stop")
    args = ap.parse_args(argv)
    if args.table_only:
        suffix = "_quick" if args.quick else ""
        with open(os.path.join(args.out, f"engines{suffix}.json")) as fh:
            res = json.load(fh)
        atomic_write(os.path.join(args.out, f"table{suffix}.md"), table(res))
        print(table(res))
        return 0
    args.repeat = args.repeat or (3 if args.quick else 7)
    args.batch_n = args.batch_n or (6 if args.quick else 32)
    if args.quick:
        args.no_empty_cache = True
    import casadi

    os.makedirs(args.out, exist_ok=True)
    res = {"when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "quick": args.quick, "repeat": args.repeat,
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                       "casadi": casadi.__version__, "processor": platform.processor() or platform.machine()},
           "load_start": load(), "estimators": {}}
    suffix = "_quick" if args.quick else ""
    kinds = args.estimators.split(",")
    previous = os.path.join(args.out, f"engines{suffix}.json")
    if set(kinds) != set(ESTIMATORS) and os.path.exists(previous):   # a partial run updates the stored one
        with open(previous) as fh:
            res["estimators"] = json.load(fh).get("estimators", {})
    for kind in kinds:
        try:
            res["estimators"][kind] = bench_estimator(kind, args)
        except Exception as exc:  # noqa: BLE001 -- record and go on with the next estimator
            import traceback

            traceback.print_exc()
            res["estimators"][kind] = {"error": f"{type(exc).__name__}: {exc}"}
        res["load_end"] = load()
        atomic_write(os.path.join(args.out, f"engines{suffix}.json"), json.dumps(res, indent=1, default=float))
    atomic_write(os.path.join(args.out, f"table{suffix}.md"), table(res))
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
