"""IV-LS+D on the robustness grids and in the noise study (issue 4 machinery, estimator "ivlsd").

With :mod:`powerbalance.robustness` (``convergence_study``, ``noise_study``,
``StudyConfig``), for each example (``ph``, ``circuit``):

* noise-free convergence of ``"ivlsd"`` from the full grids of starts
  (``theta`` and ``x0``, ``n x n``, default n = 11); LSODA at the study's
  ``rtol = 1e-7``, ``atol = 1e-10`` (IV-LS+D has no compiled engine), converged:
  ``|theta_hat - theta|_1 < 0.01`` from some ``t <= 20 s`` on;
* the noise study's rows at 40 and 20 dB, seeds 1-4, for ``"ivlsd"`` (on its
  example's filter: circuit ``F2' = 25/(p+5)^2``, ph ``F1``) and for ``"lsd"``
  with ``F1 = 10/(p+10)`` (the examples' default); LSODA at ``rtol = 1e-6``.

Every finished run (grid start, noise row) is kept in
``<out>/<example>_<part>_runs.json`` / ``<example>_noise_rows.json`` (written
atomically), so an interrupted run resumes where it stopped; each finished part
is written to ``<out>/<example>_<part>.json``.

Usage (one process; ph ~5 min, circuit ~30 min on a shared core)::

    python benchmarks/bench_robustness_ivlsd.py ph circuit [--n 11] [--parts theta,x0,noise]
    python benchmarks/bench_robustness_ivlsd.py circuit --estimate 4     # time 4 starts per grid first
    python benchmarks/bench_robustness_ivlsd.py --report                 # Markdown tables of the JSON files

A candidate setting (not the example's) is measured with ``--set KEY=VALUE`` (a float, applied to
``EXAMPLE.ivlsd`` of every example run, in this process only) and a separate ``--out``, e.g.::

    python benchmarks/bench_robustness_ivlsd.py ph --set f0=1e7 --parts x0,noise \
        --out benchmarks/results/robustness_ivlsd/candidate_ph_f0_1e7
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from powerbalance.io import json_safe, write_atomic
from powerbalance.robustness import (LABELS, StudyConfig, _module, convergence_study, grid_starts, noise_study,
                                     run_start)

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "robustness_ivlsd"
GRID_PARTS = ("theta", "x0")


def grid_config(n: int) -> StudyConfig:
    return StudyConfig(n=n, estimators=("ivlsd",), snr_db=(), grids=GRID_PARTS)


def noise_config() -> StudyConfig:
    return StudyConfig(estimators=("ivlsd", "lsd"), snr_db=(40.0, 20.0), seeds=(1, 2, 3, 4),
                       extra={"filters": ("F1 = 10/(p+10)",)})


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n").encode())


def _meta(cfg: StudyConfig, wall: float, overrides=None) -> dict:
    return dict(config=repr(cfg), commit=_commit(), wall_s=wall, ivlsd_overrides=overrides or {},
                machine=dict(python=platform.python_version(), machine=platform.machine(), numpy=np.__version__))


def estimate(example: str, k: int, n: int, log) -> None:
    """Time ``k`` starts spread over each grid (not stored) and extrapolate to the n x n grids."""
    cfg = grid_config(n)
    module = _module(example)
    total = 0.0
    for grid in GRID_PARTS:
        starts = grid_starts(example, grid, n)
        pick = [starts[i] for i in np.linspace(0, len(starts) - 1, k).round().astype(int)]
        walls = []
        for s in pick:
            r = run_start(module, "ivlsd", s, cfg, rtol=cfg.rtol, atol=cfg.atol)
            walls.append(r["wall"])
            log(f"{example}/{grid} {s['at']}: t1 {r['t1']:.3g} s, {r['wall']:.1f} s, nfev {r.get('nfev')}")
        total += np.mean(walls) * len(starts)
        log(f"{example}/{grid}: mean {np.mean(walls):.1f} s per start -> ~{np.mean(walls) * len(starts) / 60:.1f} min")
    log(f"{example}: ~{total / 60:.0f} min for both {n} x {n} grids")


def run(example: str, parts, out: Path, n: int, log, progress, overrides=None) -> None:
    if overrides:
        ex = _module(example).EXAMPLE
        ex.ivlsd = dict(ex.ivlsd, **overrides)
        log(f"{example}: IV-LS+D settings overridden: {overrides}")
    for part in parts:
        t0 = time.perf_counter()
        if part in GRID_PARTS:
            cfg = grid_config(n)
            res = convergence_study(example, part, cfg, progress=progress, runs_file=out / f"{example}_{part}_runs.json")
            s = res["summary"]["ivlsd"]
            log(f"{example}/{part}: {s['converged']}/{s['n']} converged, median t1 {s['median_t1']}")
        else:
            cfg = noise_config()
            res = noise_study(example, cfg, progress=progress, rows_file=out / f"{example}_noise_rows.json")
            for r in res["rows"]:
                log(f"{example}/noise {r['filter']} {r['snr_db']:g} dB {r['estimator']}: bias {r['bias']} "
                    f"sd {r['sd']} failed {r['failed']}")
        _write(out / f"{example}_{part}.json", dict(part=res, **_meta(cfg, time.perf_counter() - t0, overrides)))


# ----------------------------------------------------------------------------- report


def _g(v, fmt="{:.3g}"):
    return "-" if v is None else fmt.format(v)


def _vec(v):
    return "-" if v is None else "(" + ", ".join(f"{x:.2g}" for x in v) + ")"


def _rel(worst, theta):
    return "-" if worst is None else ", ".join(f"{100 * w / abs(t):.2g}" for w, t in zip(worst, theta))


def report(out: Path) -> str:
    lines = ["| example | grid | starts | converged | median time to 1 % [s] | 90th percentile [s] | "
             "slowest [s] | wall [s] |", "|---|---|---|---|---|---|---|---|"]
    for ex in ("circuit", "ph"):
        for grid in GRID_PARTS:
            f = out / f"{ex}_{grid}.json"
            if not f.exists():
                continue
            d = json.loads(f.read_text())
            res = d["part"]
            s = res["summary"]["ivlsd"]
            t1 = np.array([np.inf if r["t1"] is None else r["t1"] for r in res["runs"]["ivlsd"]])
            ok = np.isfinite(t1)
            p90 = float(np.percentile(t1[ok], 90)) if ok.any() else None
            lines.append(f"| {ex} | {grid} ({res['what']}) | {s['n']} | {s['converged']}/{s['n']} "
                         f"({100 * s['fraction']:.1f} %) | {_g(s['median_t1'])} | {_g(p90)} | "
                         f"{_g(float(t1[ok].max()) if ok.any() else None)} | {s['wall_s']:.0f} |")
    lines += ["", "| example | SNR [dB] | estimator | filter | bias | sd | worst abs error per component | "
                  "worst rel. error [%] | median abs error (1-norm) | failed | wall per run [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for ex in ("circuit", "ph"):
        f = out / f"{ex}_noise.json"
        if not f.exists():
            continue
        res = json.loads(f.read_text())["part"]
        theta = _module(ex).EXAMPLE.theta
        for snr in (40.0, 20.0):
            for r in res["rows"]:
                if r["snr_db"] != snr:
                    continue
                worst = r.get("worst_abs_error")
                nrun = r["n"] + r["failed"]
                lines.append(f"| {ex} | {snr:g} | {LABELS.get(r['estimator'], r['estimator'])} | {r['filter']} | "
                             f"{_vec(r['bias'])} | {_vec(r['sd'])} | {_vec(worst)} | "
                             f"{_rel(worst, theta)} | {_g(r['median_abs_error'])} | {r['failed']}/{nrun} | "
                             f"{r['wall_s'] / max(nrun, 1):.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("examples", nargs="*", help="circuit and/or ph")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--n", type=int, default=11, help="n of the n x n grids")
    ap.add_argument("--parts", default="theta,x0,noise")
    ap.add_argument("--estimate", type=int, default=0, help="only time this many starts per grid")
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override one IV-LS+D setting (float) of the examples (use with another --out)")
    args = ap.parse_args(argv)
    if args.report:
        print(report(args.out))
        return 0
    bad = [e for e in args.examples if e not in ("circuit", "ph")]
    if bad or not args.examples:
        ap.error(f"examples: expected circuit and/or ph, got {args.examples}")
    overrides = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    if overrides and args.out.resolve() == DEFAULT_OUT.resolve():
        ap.error("--set: write a candidate's results to another --out")
    t0 = time.perf_counter()
    last = [-1e9]

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.0f} s] {msg}", file=sys.stderr, flush=True)

    def progress(msg):
        now = time.perf_counter()
        if now - last[0] > 30:
            log(msg)
            last[0] = now

    for ex in args.examples:
        if args.estimate:
            estimate(ex, args.estimate, args.n, log)
        else:
            run(ex, args.parts.split(","), args.out, args.n, log, progress, overrides)
            log(f"{ex}: done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
