"""Closed-loop benchmark: the paper's circuit with G+D, 20 s simulated.

Compares, in one run,

(a) a plain user-style scipy script: one Python function ``rhs(t, s)`` for the
    circuit, the PBEP filters and the G+D estimator (numpy, adjugate by
    cofactors), integrated by ``solve_ivp(method="LSODA", rtol=1e-9)`` with the
    loosest ``atol`` of a short list that meets the accuracy target;
(b) ``powerbalance``'s ``engine="fast"``: warm (median of repeated calls in this
    process) and cold (first call in a fresh process, via subprocess), both with
    numba's on-disk cache as left by earlier runs and with an empty cache;
(c) the accuracy of both against a tight reference
    (``circuit.simulate("gd", rtol=1e-12, atol=1e-12)``, LSODA), as the maximum
    absolute error over the whole 2001-point output grid.

Timings of (a) and (b) are interleaved so that both see the same machine load;
the ratio is of the medians.

Usage::

    python benchmarks/bench_closed_loop.py [--repeat 7] [--radau] [--no-cold]

``--radau`` also checks the reference against scipy's Radau at rtol = atol = 1e-12 (slow, ~30 s).
"""

from __future__ import annotations

import os

# Single-threaded BLAS/LAPACK for both contenders: on a shared 2-core machine OpenBLAS's thread pool turns
# each tiny LAPACK call (det, solve inside expm) into milliseconds of wake-ups, which would flatter the
# compiled code. Set before numpy is imported; override from the environment if wanted.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.integrate import solve_ivp

TARGET_THETA, TARGET_X = 1e-6, 1e-3
T_FINAL, N_POINTS = 20.0, 2001

# ----------------------------------------------------------------------------------------------
# (a) what a user would write: the whole loop as one right-hand side (20 states)
# ----------------------------------------------------------------------------------------------
TH1, TH2, E, ALPHA, KP, KAPPA = 1.0, 1.5, 15.0, 2.0, 10.0, 15.0
LAM, GAMMA_G, GAMMA = 10.0, 100.0, 50.0
PT = np.eye(2) @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
THETA_G0 = np.zeros(3)


def adj3(A):
    """Adjugate of a 3x3 matrix by cofactors."""
    a, b, c = A[0]
    d, e, f = A[1]
    g, h, i = A[2]
    return np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                     [f * g - d * i, a * i - c * g, c * d - a * f],
                     [d * h - e * g, b * g - a * h, a * e - b * d]])


def rhs(t, s):
    """x (2), filters zy, z1, z2, z3 (4): z' = lam (v - z), theta_g (3), Phi (9), theta_hat (2)."""
    x1, x2 = s[0], s[1]
    zy, z1, z2, z3 = s[2], s[3], s[4], s[5]
    tg = s[6:9]
    Phi = s[9:18].reshape(3, 3)
    th = s[18:20]
    u = -KP * (th[1] * KAPPA ** 2 / E * x2 - KAPPA * x1) + E / KAPPA
    dx1 = (-x2 * u + E) / TH1
    dx2 = (-TH2 * x2 + x1 * u) / TH1 ** ALPHA
    # Y = E F[x1], Omega = (pF[x1^2/2], pF[x2^2/2], F[x2^2]) with F = lam / (p + lam)
    dzy = LAM * (E * x1 - zy)
    dz1 = LAM * (0.5 * x1 ** 2 - z1)
    dz2 = LAM * (0.5 * x2 ** 2 - z2)
    dz3 = LAM * (x2 ** 2 - z3)
    Y = zy
    Om = np.array([dz1, dz2, z3])
    dtg = GAMMA_G * Om * (Y - Om @ tg)
    dPhi = -GAMMA_G * np.outer(Om, Om @ Phi)
    A = np.eye(3) - Phi
    Delta = np.linalg.det(A)
    calY = adj3(A) @ (tg - Phi @ THETA_G0)
    G_hat = np.array([th[0], th[0] ** ALPHA, th[1]])
    dth = GAMMA * Delta * PT @ (calY - Delta * G_hat)
    return np.concatenate([[dx1, dx2, dzy, dz1, dz2, dz3], dtg, dPhi.ravel(), dth])


def user_script(atol):
    s0 = np.zeros(20)
    s0[9:18] = np.eye(3).ravel()
    s0[18:20] = [0.5, 0.5]
    t_eval = np.linspace(0.0, T_FINAL, N_POINTS)
    sol = solve_ivp(rhs, (0.0, T_FINAL), s0, method="LSODA", rtol=1e-9, atol=atol, t_eval=t_eval)
    return sol


# ----------------------------------------------------------------------------------------------
# (b) the fast engine
# ----------------------------------------------------------------------------------------------
def fast_run():
    from powerbalance.examples import circuit

    return circuit.simulate("gd", engine="fast", n_points=N_POINTS, stall=None)


COLD_SNIPPET = (
    "import time; t0 = time.perf_counter(); "
    "from powerbalance.examples import circuit; "
    "r = circuit.simulate('gd', engine='fast', stall=None); "
    "print(time.perf_counter() - t0, r.status)"
)


def cold_time(empty_cache: bool) -> float:
    env = dict(os.environ)
    tmp = None
    if empty_cache:
        tmp = tempfile.mkdtemp(prefix="pb_numba_cache_")
        env["NUMBA_CACHE_DIR"] = tmp
    out = subprocess.run([sys.executable, "-c", COLD_SNIPPET], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.split()[0])


def errors(t, x, th, ref):
    return np.abs(th - ref.theta_hat).max(), np.abs(x - ref.x).max()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="timed repetitions of each contender")
    ap.add_argument("--radau", action="store_true", help="also check the reference against Radau (slow)")
    ap.add_argument("--no-cold", action="store_true", help="skip the subprocess cold-start measurements")
    args = ap.parse_args(argv)

    from powerbalance.examples import circuit

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, numpy {np.__version__}")
    t0 = time.perf_counter()
    ref = circuit.simulate("gd", rtol=1e-12, atol=1e-12, n_points=N_POINTS)
    print(f"reference: circuit.simulate('gd', rtol=1e-12, atol=1e-12) [LSODA], {time.perf_counter() - t0:.1f} s, "
          f"nfev={ref.nfev}")
    if args.radau:
        rad = circuit.simulate("gd", method="Radau", rtol=1e-12, atol=1e-12, n_points=N_POINTS)
        e_th, e_x = errors(rad.t, rad.x, rad.theta_hat, ref)
        print(f"  Radau 1e-12 vs reference: theta_hat {e_th:.1e}, x {e_x:.1e}")

    # (a) the fastest atol of a short list that meets the target (the strongest baseline)
    atol_user, best = None, np.inf
    for atol in (1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10):
        t0 = time.perf_counter()
        sol = user_script(atol)
        el = time.perf_counter() - t0
        e_th, e_x = errors(sol.t, sol.y[:2].T, sol.y[18:20].T, ref)
        ok = e_th <= TARGET_THETA and e_x <= TARGET_X
        print(f"user script LSODA rtol=1e-9 atol={atol:.0e}: {el * 1e3:6.0f} ms, nfev={sol.nfev:6d}, "
              f"err theta_hat {e_th:.2e}, x {e_x:.2e} -> {'meets' if ok else 'misses'} the target")
        if ok and el < best:
            atol_user, best, user_err = atol, el, (e_th, e_x, sol.nfev)
    if atol_user is None:
        raise SystemExit("no atol in the list meets the target")
    print(f"baseline: atol={atol_user:.0e} (fastest that meets the target)")

    r = fast_run()  # compile / load from cache before timing
    fast_err = errors(r.t, r.x, r.theta_hat, ref)
    if r.status != 0:
        raise SystemExit(f"fast engine failed: {r.message}")

    # interleaved timings: wall-clock and process CPU time (the latter is less sensitive to a busy machine)
    t_user, t_fast, c_user, c_fast = [], [], [], []
    n_user = max(3, args.repeat // 2)
    for k in range(args.repeat):
        if k < n_user:
            t0, c0 = time.perf_counter(), time.process_time()
            user_script(atol_user)
            t_user.append(time.perf_counter() - t0)
            c_user.append(time.process_time() - c0)
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            fast_run()
            t_fast.append(time.perf_counter() - t0)
            c_fast.append(time.process_time() - c0)
    mu, mf = float(np.median(t_user)), float(np.median(t_fast))
    cu, cf = float(np.median(c_user)), float(np.median(c_fast))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")

    cold_cached = cold_empty = None
    if not args.no_cold:
        cold_cached = cold_time(empty_cache=False)
        cold_empty = cold_time(empty_cache=True)

    print()
    print(f"load average during the run: {load:.2f} on {os.cpu_count()} cores")
    print(f"{'contender':50s} {'wall median':>12s} {'CPU median':>11s} {'runs':>5s} {'err theta_hat':>14s} {'err x':>9s}")
    print(f"{'(a) user script, LSODA rtol=1e-9 atol=' + f'{atol_user:.0e}':50s} {mu * 1e3:10.1f}ms {cu * 1e3:9.1f}ms "
          f"{len(t_user):5d} {user_err[0]:14.2e} {user_err[1]:9.2e}")
    print(f"{'(b) engine=fast, warm':50s} {mf * 1e3:10.2f}ms {cf * 1e3:9.2f}ms {len(t_fast):5d} "
          f"{fast_err[0]:14.2e} {fast_err[1]:9.2e}")
    print(f"    fast: {r.nsteps} steps, {r.settings['n_rejected']} rejected, {r.settings['n_corrected']} corrected, "
          f"nfev={r.nfev}, njev={r.njev}; {r.settings['method']}, rtol={r.settings['rtol']:.0e}, "
          f"atol={r.settings['atol']:.0e}")
    print(f"    wall min/max: fast {min(t_fast) * 1e3:.2f}/{max(t_fast) * 1e3:.2f} ms, "
          f"user {min(t_user) * 1e3:.1f}/{max(t_user) * 1e3:.1f} ms")
    if cold_cached is not None:
        print(f"(b) engine=fast, cold (fresh process, import + build + compile + run): {cold_cached:.2f} s with numba's "
              f"on-disk cache of the driver, {cold_empty:.1f} s with an empty cache")
    print()
    print(f"speed-up warm: {mu / mf:.0f}x wall, {cu / cf:.0f}x CPU (target >= 100x)")
    if cold_cached is not None:
        print(f"speed-up cold (cached / empty cache): {mu / cold_cached:.2f}x / {mu / cold_empty:.3f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
