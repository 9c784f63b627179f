"""The recommended online estimator under measurement noise (issue 9, item 7): LS+D against IV-LS+D.

Band-limited white noise (:class:`~powerbalance.noise.BandLimitedNoise`, 50 Hz
samples, ``sigma_i = RMS(x_i) / 10^(SNR/20)`` with the RMS of the noise-free G+D
run, as in the robustness study) on the state the regression measures, at
40 and 20 dB, on the paper's circuit (§5.2) and on §5.1, closed loop through
:func:`powerbalance.simulate` (LSODA). Compared, each with the example's
``theta_hat(0)``, ``x(0)``, ``T``, ``P``, ``gamma`` and ``f0``:

* ``lsd_F1``  -- today's recommended LS+D (:class:`~powerbalance.LSDEstimator`), ``F1 = 10/(p+10)``;
* ``lsd_F2``  -- candidate 1: the same LS+D with ``F2 = 100/(p+10)^2``;
* ``ivlsd``   -- the chosen noise-aware estimator
  (:class:`~powerbalance.estimators.ivlsd.IVLSDEstimator`), with the examples' settings
  (``EXAMPLE.settings_of("ivlsd")``: the LS+D settings plus ``IVLSD_EXTRA`` of
  :mod:`powerbalance.examples.circuit` / ``.ph_lti``) and filter (``EXAMPLE.ivlsd_lam``):
  circuit ``F2' = 25/(p+5)^2``, §5.1 ``F1``.

Reported per run: ``theta_hat(t_final)``, the relative error per parameter, wall
time, evaluations; and the Cramér-Rao bound of that run (:func:`crb`: the states
measured at the noise's 50 Hz samples with ``v_k ~ N(0, diag sigma^2)``, ``x(0)``
and the applied input ``u_p(t)`` known, the plant's *open-loop* sensitivity
``S = dx/dtheta`` along the recorded ``(x, u_p)``, information
``sum_k S_k^T Sigma^-1 S_k``). Then, for ``ivlsd`` only, noise-free convergence from
reduced grids of starts (the grids of :mod:`powerbalance.robustness`;
converged: ``|theta_hat - theta|_1 < 0.01`` from some ``t <= 20 s`` on).

Usage::

    python benchmarks/bench_online_noise.py [--seeds 1,2,3] [--snr 40,20] [--grid 4] [--jobs 2]
                                            [--out benchmarks/results/online_noise.json] [--quick]

Runs in ~10-15 min on 2 cores (``--quick``: one seed, 40 dB, 2 x 2 grids).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from multiprocessing import Pool

import numpy as np

import powerbalance as pb
from powerbalance.diagnostics import StalledEstimatorWarning
from powerbalance.estimators import Box
from powerbalance.estimators.ivlsd import IVLSDEstimator
from powerbalance.examples import circuit as _circuit, ph_lti as _ph_lti
from powerbalance.io import json_safe, write_atomic
from powerbalance.noise import BandLimitedNoise
from powerbalance.robustness import GRIDS, X_BOUND, grid_starts, time_to_tolerance

FILTERS = {"F1": 10.0,                                  # the paper's, the examples' default
           "F2": ([100.0], [1.0, 20.0, 100.0]),          # the robustness study's second-order filter
           "F2_5": ([25.0], [1.0, 10.0, 25.0])}          # second order, lambda = 5
FILTER_LABEL = {"F1": "F1 = 10/(p+10)", "F2": "F2 = 100/(p+10)^2", "F2_5": "F2' = 25/(p+5)^2"}
METHODS = {"lsd_F1": ("lsd", "F1"), "lsd_F2": ("lsd", "F2"), "ivlsd": ("ivlsd", None)}
LABELS = {"lsd_F1": "LS+D, F1 (today's default)", "lsd_F2": "LS+D, F2 (candidate 1)",
          "ivlsd": "IV-LS+D (chosen)"}

_EXAMPLES = {"circuit": _circuit, "ph": _ph_lti}


def _filter_key(lam) -> str:
    """The key of :data:`FILTERS` whose filter is ``lam``."""
    for key, value in FILTERS.items():
        if value == lam:
            return key
    raise ValueError(f"lam: {lam!r} is not one of the benchmark's FILTERS")


#: The chosen configuration, read from the example modules (one source of truth): the filter
#: (``EXAMPLE.ivlsd_lam``, as a key of FILTERS) and the settings of IVLSDEstimator beyond the
#: example's LS+D settings (T, P, gamma, theta0, f0; ph also its projection onto theta_hat >= 0.1).
IVLSD_FILTER = {e: _filter_key(m.EXAMPLE.filter_of("ivlsd")) for e, m in _EXAMPLES.items()}
IVLSD = {e: dict(m.IVLSD_EXTRA) for e, m in _EXAMPLES.items()}
NOISE_RATE = 50.0
RTOL_NOISE = 1e-5          # noise runs (the noise dominates the integration error by orders of magnitude)
RTOL_CLEAN, ATOL_CLEAN = 1e-7, 1e-10   # noise-free grids, as the robustness study
N_POINTS = 4001            # 5 ms records: the CRB integrates the sensitivities along them


def _module(example):
    from powerbalance.examples import circuit, ph_lti
    return {"circuit": circuit, "ph": ph_lti}[example]


def ivlsd_settings(example: str) -> dict:
    """Constructor settings of :class:`IVLSDEstimator` for an example (without plant, regression, controller)."""
    return _module(example).EXAMPLE.settings_of("ivlsd")


def method_filter(example: str, method: str):
    """Key of :data:`FILTERS` that ``method`` uses on ``example``."""
    kind, filt = METHODS[method]
    return IVLSD_FILTER[example] if filt is None else filt


def build_ivlsd(example: str, lam=None, theta0=None, x0=None, **overrides):
    """``(regression, estimator, controller)`` of the chosen configuration on one example."""
    ex = _module(example).EXAMPLE
    reg = ex.pbep(FILTERS[IVLSD_FILTER[example]] if lam is None else lam)
    ctrl = pb.CertaintyEquivalentController(ex.beta, m=ex.plant.m, x_star=ex.x_star)
    cfg = dict(ivlsd_settings(example), **overrides)
    if theta0 is not None:
        cfg["theta0"] = theta0
    x0 = ex.x0 if x0 is None else np.asarray(x0, dtype=float)
    est = IVLSDEstimator(G=ex.G, G_jacobian=ex.G_jacobian, plant=ex.plant, regression=reg, controller=ctrl,
                         x0=x0, sources=ex.sources, **cfg)
    return reg, est, ctrl


def run_method(example, method, *, noise=None, theta0=None, x0=None, t_final=None, rtol=RTOL_NOISE, atol=None,
               n_points=N_POINTS):
    """One closed-loop run of ``method`` (a key of :data:`METHODS`); returns the SimulationResult."""
    mod = _module(example)
    ex = mod.EXAMPLE
    kind = METHODS[method][0]
    lam = FILTERS[method_filter(example, method)]
    t_final = ex.t_final if t_final is None else t_final
    atol = rtol * 1e-2 if atol is None else atol
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        if kind == "lsd":
            return mod.simulate("lsd", lam=lam, theta0=theta0, x0=x0, t_final=t_final, measurement_noise=noise,
                                rtol=rtol, atol=atol, n_points=n_points, x_bound=X_BOUND[example])
        reg, est, ctrl = build_ivlsd(example, lam, theta0=theta0, x0=x0)
        x0 = ex.x0 if x0 is None else np.asarray(x0, dtype=float)
        return pb.simulate(ex.plant, reg, est, ctrl, theta=ex.theta, x0=x0, t_final=t_final, sources=ex.sources,
                           rtol=rtol, atol=atol, n_points=n_points, measurement_noise=noise,
                           x_bound=X_BOUND[example], theta_true_estimate=ex.theta)


# ----------------------------------------------------------------------------- Cramer-Rao bound


def _fd_jacobian(fun, z, rel=1e-6):
    f0 = np.asarray(fun(z), dtype=float)
    J = np.empty((f0.size, z.size))
    for k in range(z.size):
        h = rel * max(1.0, abs(z[k]))
        dz = np.zeros(z.size)
        dz[k] = h
        J[:, k] = (np.asarray(fun(z + dz), dtype=float) - np.asarray(fun(z - dz), dtype=float)) / (2 * h)
    return J


def _expm_small(A):
    """``exp(A)`` by scaling and squaring of a degree-8 Taylor polynomial (small matrices, ``|A|`` ~ 1e-2)."""
    nrm = np.abs(A).sum(axis=1).max()
    s = max(0, int(np.ceil(np.log2(nrm / 0.05)))) if nrm > 0.05 else 0
    B = A / 2.0 ** s
    E = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for j in range(1, 9):
        term = term @ B / j
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def crb(plant, theta, t, x, u_p, sigma, rate=NOISE_RATE):
    """Cramér-Rao bound of ``theta`` from ``x(t_k) + v_k`` (``t_k = k / rate``, ``v_k ~ N(0, diag sigma^2)``).

    ``x(0)`` and the input ``u_p(t)`` are known. The sensitivity ``S = dx/dtheta``
    of the plant's open-loop dynamics ``x' = f(x, theta) + g(x, theta) u_p(t)``
    obeys ``S' = A S + B`` (``A = d(f + g u_p)/dx``, ``B = d(f + g u_p)/dtheta``,
    central differences) along the recorded ``(x, u_p)``, held at the midpoint of
    each record interval and stepped exactly (matrix exponential); ``S(0) = 0``.
    The record must contain the sample times. Returns ``(sd, information)``,
    ``sd = sqrt(diag(I^-1))``.
    """
    theta = np.asarray(theta, dtype=float)
    n, q = x.shape[1], theta.size
    W = np.diag(1.0 / np.asarray(sigma, dtype=float) ** 2)
    S = np.zeros((n, q))
    info = np.zeros((q, q))
    tk = np.arange(1, int(np.floor(t[-1] * rate + 1e-9)) + 1) / rate
    k = 0
    H = np.zeros((n + q, n + q))
    for i in range(len(t) - 1):
        h = t[i + 1] - t[i]
        xm, um = 0.5 * (x[i] + x[i + 1]), 0.5 * (u_p[i] + u_p[i + 1])
        H[:n, :n] = _fd_jacobian(lambda z: plant.dynamics(0.0, z, um, theta), xm)
        H[:n, n:] = _fd_jacobian(lambda th: plant.dynamics(0.0, xm, um, th), theta)
        E = _expm_small(H * h)
        S = E[:n, :n] @ S + E[:n, n:]
        while k < tk.size and tk[k] <= t[i + 1] + 1e-9 * h:
            if abs(tk[k] - t[i + 1]) > 1e-6 * h:
                raise ValueError("crb: the record does not contain the noise's sample times")
            info += S.T @ W @ S
            k += 1
    return np.sqrt(np.diag(np.linalg.inv(info))), info


def run_crb(example, r, sigma):
    ex = _module(example).EXAMPLE
    E = np.zeros((r.t.size, 0)) if ex.sources is None else np.tile(np.atleast_1d(ex.sources), (r.t.size, 1))
    sd, _ = crb(ex.plant, ex.theta, r.t, r.x, np.hstack([r.u, E]), sigma)
    return sd


# ----------------------------------------------------------------------------- tasks


def noise_sigma(example: str, snr_db: float) -> np.ndarray:
    """``sigma_i = RMS(x_i) / 10^(SNR/20)``, RMS of the noise-free G+D run (as in the robustness noise study)."""
    mod = _module(example)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        ref = mod.simulate("gd", n_points=401)
    rms = np.sqrt(np.mean(ref.x ** 2, axis=0))
    return rms / 10 ** (snr_db / 20)


def noise_task(args):
    """One noisy run (and the CRB of it); never raises."""
    example, method, snr, seed, sigma = args
    ex = _module(example).EXAMPLE
    t_final = ex.t_final
    noise = BandLimitedNoise(np.asarray(sigma), t_final=t_final, rate=NOISE_RATE, seed=seed)
    out = dict(example=example, method=method, filter=FILTER_LABEL[method_filter(example, method)], snr_db=snr,
               seed=seed,
               sigma=list(sigma))
    t0 = time.perf_counter()
    try:
        r = run_method(example, method, noise=noise)
    except Exception as exc:   # an integration failure is a result, not a crash of the study
        out.update(status=-99, message=f"{type(exc).__name__}: {exc}", wall_s=time.perf_counter() - t0)
        return out
    wall = time.perf_counter() - t0
    complete = r.status >= 0 and r.t[-1] >= t_final * (1 - 1e-9)
    out.update(status=int(r.status), message=r.message, complete=bool(complete), wall_s=wall, nfev=int(r.nfev),
               theta_hat=r.theta_hat[-1].tolist(), x_max=float(np.abs(r.x).max()),
               theta_hat_max=np.abs(r.theta_hat).max(axis=0).tolist())
    if complete:
        out["rel_error"] = ((r.theta_hat[-1] - ex.theta) / ex.theta).tolist()
        t1 = time.perf_counter()
        try:
            sd = run_crb(example, r, sigma)
            out["crb_rel"] = (sd / np.abs(ex.theta)).tolist()
        except Exception as exc:
            out["crb_error"] = f"{type(exc).__name__}: {exc}"
        out["crb_wall_s"] = time.perf_counter() - t1
    return out


def clean_task(args):
    """One noise-free run of ``ivlsd`` from one start of a grid; never raises."""
    example, grid, start = args
    ex = _module(example).EXAMPLE
    out = dict(example=example, grid=grid, at=start["at"])
    t0 = time.perf_counter()
    try:
        r = run_method(example, "ivlsd", theta0=start.get("theta0"), x0=start.get("x0"), rtol=RTOL_CLEAN,
                       atol=ATOL_CLEAN, n_points=401)
    except Exception as exc:
        out.update(status=-99, message=f"{type(exc).__name__}: {exc}", t1=float("inf"),
                   wall_s=time.perf_counter() - t0)
        return out
    err = np.abs(r.theta_hat - ex.theta).sum(axis=1)
    complete = r.status >= 0 and r.t[-1] >= ex.t_final * (1 - 1e-9)
    out.update(status=int(r.status), t1=time_to_tolerance(r.t, err, 0.01) if complete else float("inf"),
               err_final=float(err[-1]), nfev=int(r.nfev), wall_s=time.perf_counter() - t0,
               delta_final=float(r.delta[-1]))
    return out


# ----------------------------------------------------------------------------- summary


def summarise(rows):
    """Per (example, method, SNR): per-parameter mean |rel error|, max |rel error|, RMS, mean CRB, RMS / CRB."""
    groups = {}
    for r in rows:
        groups.setdefault((r["example"], r["method"], r["snr_db"]), []).append(r)
    out = []
    for (example, method, snr), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], -kv[0][2], kv[0][1])):
        ok = [r for r in rs if "rel_error" in r]
        s = dict(example=example, method=method, label=LABELS[method], filter=rs[0]["filter"], snr_db=snr,
                 seeds=[r["seed"] for r in rs], failed=len(rs) - len(ok),
                 wall_s_mean=float(np.mean([r["wall_s"] for r in rs])))
        if ok:
            E = np.abs(np.array([r["rel_error"] for r in ok]))
            s.update(rel_error_per_seed=[r["rel_error"] for r in ok], mean_abs_rel_error=E.mean(0).tolist(),
                     max_abs_rel_error=E.max(0).tolist(), rms_rel_error=np.sqrt((E ** 2).mean(0)).tolist())
            crbs = [r["crb_rel"] for r in ok if "crb_rel" in r]
            if crbs:
                C = np.array(crbs)
                s["crb_rel_mean"] = C.mean(0).tolist()
                s["rms_over_crb"] = (np.sqrt((E ** 2).mean(0)) / np.sqrt((C ** 2).mean(0))).tolist()
        out.append(s)
    return out


def _pct(v):
    return "(" + ", ".join(f"{100 * a:.2g}" for a in v) + ")"


def markdown(summary, clean):
    lines = ["| example | method | filter | SNR [dB] | seeds | failed | max abs rel. error per parameter [%] | "
             "RMS [%] | CRB [%] | RMS / CRB | wall per run [s] |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['example']} | {s['label']} | {s['filter']} | {s['snr_db']:g} | {len(s['seeds'])} | "
                     f"{s['failed']} | "
                     f"{_pct(s['max_abs_rel_error']) if 'max_abs_rel_error' in s else '-'} | "
                     f"{_pct(s['rms_rel_error']) if 'rms_rel_error' in s else '-'} | "
                     f"{_pct(s['crb_rel_mean']) if 'crb_rel_mean' in s else '-'} | "
                     f"{', '.join(f'{v:.2g}' for v in s['rms_over_crb']) if 'rms_over_crb' in s else '-'} | "
                     f"{s['wall_s_mean']:.0f} |")
    if clean:
        lines += ["", "| example | grid | starts | converged (1-norm < 0.01 from t <= 20 s on) | "
                      "median time to 1 % [s] |",
                  "|---|---|---|---|---|"]
        for (example, grid), c in clean.items():
            lines.append(f"| {example} | {grid} | {c['n']} | {c['converged']}/{c['n']} | "
                         f"{c['median_t1'] if c['median_t1'] is None else round(c['median_t1'], 2)} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--snr", default="40,20")
    ap.add_argument("--examples", default="circuit,ph")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--grid", type=int, default=4, help="n of the n x n noise-free grids (0: none)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one seed, 40 dB, 2 x 2 grids")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                                   "online_noise.json"))
    args = ap.parse_args(argv)
    seeds = [1] if args.quick else [int(s) for s in args.seeds.split(",")]
    snrs = [40.0] if args.quick else [float(s) for s in args.snr.split(",")]
    grid_n = 2 if args.quick else args.grid
    examples = args.examples.split(",")
    methods = args.methods.split(",")
    t0 = time.perf_counter()
    sig = {(e, s): noise_sigma(e, s).tolist() for e in examples for s in snrs}
    noisy = [(e, m, s, k, sig[e, s]) for e in examples for s in snrs for m in methods for k in seeds]
    cost = {"circuit": 10, "ph": 1}
    noisy.sort(key=lambda a: -(cost[a[0]] * (3 if a[1] == "ivlsd" else 1)))
    clean = []
    if grid_n > 0:
        for e in examples:
            for g in GRIDS[e]:
                clean += [(e, g, st) for st in grid_starts(e, g, grid_n)]
    rows, clean_rows = [], []

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", flush=True)

    log(f"{len(noisy)} noisy runs, {len(clean)} noise-free runs, {args.jobs} processes")
    with Pool(args.jobs) as pool:
        for r in pool.imap_unordered(noise_task, noisy):
            rows.append(r)
            err = "-" if "rel_error" not in r else " ".join(f"{100 * v:+.3g}%" for v in r["rel_error"])
            crb_s = "" if "crb_rel" not in r else " CRB " + " ".join(f"{100 * v:.2g}%" for v in r["crb_rel"])
            log(f"{r['example']} {r['method']} {r['snr_db']:g} dB seed {r['seed']}: error {err}{crb_s} "
                f"({r['wall_s']:.0f} s, {len(rows)}/{len(noisy)})")
        for r in pool.imap_unordered(clean_task, clean):
            clean_rows.append(r)
            log(f"{r['example']} {r['grid']} {r['at']}: t1 {r['t1']:.3g} s ({r['wall_s']:.0f} s, "
                f"{len(clean_rows)}/{len(clean)})")
    summary = summarise(rows)
    cs = {}
    for e in examples:
        for g in GRIDS[e]:
            rs = [r for r in clean_rows if r["example"] == e and r["grid"] == g]
            if rs:
                t1 = np.array([r["t1"] for r in rs])
                ok = np.isfinite(t1)
                cs[(e, g)] = dict(n=len(rs), converged=int(ok.sum()),
                                  median_t1=float(np.median(t1[ok])) if ok.any() else None,
                                  what=GRIDS[e][g]["what"].replace("n x n", f"{grid_n} x {grid_n}")
                                  .replace("n values", f"{grid_n} values")
                                  .replace("x n directions", f"x {grid_n} directions"))
    result = dict(
        what=__doc__.splitlines()[0], seeds=seeds, snr_db=snrs, noise_rate_hz=NOISE_RATE, rtol_noise=RTOL_NOISE,
        rtol_clean=RTOL_CLEAN, atol_clean=ATOL_CLEAN,
        methods={m: dict(label=LABELS[m], estimator=METHODS[m][0],
                         filter={e: FILTER_LABEL[method_filter(e, m)] for e in examples}) for m in methods},
        ivlsd_settings={e: {k: (repr(v) if isinstance(v, Box) else np.asarray(v).tolist() if not np.isscalar(v) else v)
                            for k, v in ivlsd_settings(e).items()} for e in examples},
        sigma={f"{e} {s:g} dB": v for (e, s), v in sig.items()}, runs=sorted(rows, key=lambda r: (
            r["example"], r["method"], -r["snr_db"], r["seed"])), summary=summary,
        noise_free=dict(runs=clean_rows, summary={f"{e}/{g}": v for (e, g), v in cs.items()}),
        wall_s=time.perf_counter() - t0,
        machine=dict(python=platform.python_version(), machine=platform.machine(), numpy=np.__version__,
                     cpus=os.cpu_count()))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_atomic(args.out, (json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n").encode())
    print(markdown(summary, cs))
    log(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
