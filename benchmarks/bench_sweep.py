"""Sweep engine benchmark (issue 12): 1 000 circuit runs through ``powerbalance.sweeps``.

::

    python benchmarks/bench_sweep.py [--out FILE.json] [--n 32] [--scipy-sample 20] [--dask 1,2,3]
                                     [--rss 100,1000] [--skip dask,rss]

Measured, in this order (each on the same spec: circuit, G+D, 20 s simulated,
theta_hat(0) over an n x n grid of [0, 3]^2, default n = 32: 1 024 runs):

1. compile: the first compiled run in this process (reported apart; every later run is warm);
2. ``executor="local"``: the whole sweep in this process, warm;
3. ``executor="processes"`` (2 workers, forked after the compile: no recompilation);
4. the same runs through scipy's LSODA (the sweep's scipy settings, rtol 1e-7): a sample of
   ``--scipy-sample`` points of the grid, extrapolated to the full grid on 2 cores (said so in the output);
5. runs/s against the number of Dask workers on a LocalCluster (each worker warmed first: it compiles once);
6. peak RSS of a fresh process that runs a sweep of 100 and 1 000 runs (``--rss N`` runs one such process).

Results go to ``--out`` (default ``/tmp/sweep_bench.json``) and are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np


def grid_spec(n: int, engine: str = "fast", t_final: float = 20.0) -> dict:
    return {"example": "circuit", "estimator": "gd", "t_final": t_final, "engine": engine,
            "axes": {"theta0": {"grid": [[0.0, 3.0, n], [0.0, 3.0, n]]}}}


def _summary(ds, wall: float) -> dict:
    w = ds["wall_s"].values.ravel()
    n = int(ds.attrs["n_done"])
    return {"n_runs": n, "wall_s": wall, "runs_per_s": n / wall, "run_median_ms": 1e3 * float(np.median(w)),
            "run_p90_ms": 1e3 * float(np.percentile(w, 90)), "n_converged": int(ds.attrs["n_converged"]),
            "n_failed": int(ds.attrs["n_failed"]), "engines": sorted(set(ds["engine"].values.ravel().tolist()))}


def _timed(spec, **kw):
    from powerbalance.sweeps import sweep

    t0 = time.perf_counter()
    ds = sweep(spec, progress=False, **kw)
    return ds, time.perf_counter() - t0


def bench_compile() -> dict:
    from powerbalance.examples import circuit

    t0 = time.perf_counter()
    r = circuit.simulate("gd", engine="fast", t_final=20.0, n_points=401)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    circuit.simulate("gd", engine="fast", t_final=20.0, n_points=401)
    return {"first_run_s": first, "second_run_s": time.perf_counter() - t0, "status": int(r.status),
            "build_seconds": r.settings.get("build_seconds")}


def bench_scipy(n: int, sample: int) -> dict:
    """``sample`` points spread over the grid, through LSODA; extrapolated to n x n on 2 cores."""
    from powerbalance.sweeps import SweepSpec

    full = SweepSpec.from_dict(grid_spec(n))
    idx = np.unique(np.linspace(0, full.n_runs - 1, sample).round().astype(int))
    starts = [full.point(int(i))["theta0"].tolist() for i in idx]
    spec = {**grid_spec(n, engine="scipy"), "axes": {"theta0": {"values": starts}}}
    ds, wall = _timed(spec)
    w = ds["wall_s"].values.ravel()
    out = _summary(ds, wall)
    out.update(sample_indices=idx.tolist(), run_mean_ms=1e3 * float(np.mean(w)),
               extrapolated_full_grid_1core_s=float(np.mean(w)) * full.n_runs,
               extrapolated_full_grid_2cores_s=float(np.mean(w)) * full.n_runs / 2,
               note=f"extrapolated from {len(idx)} of {full.n_runs} runs (mean run time x runs / cores)")
    return out


def bench_dask(n: int, workers: list) -> list:
    import logging

    from distributed import LocalCluster

    rows = []
    for k in workers:
        t0 = time.perf_counter()
        cluster = LocalCluster(n_workers=k, threads_per_worker=1, processes=True, silence_logs=logging.ERROR,
                               dashboard_address=":0")
        start = time.perf_counter() - t0
        try:
            t0 = time.perf_counter()
            warm, _ = _timed(grid_spec(max(2, 2 * k), t_final=1.0), executor="dask",
                             scheduler=cluster.scheduler_address, chunk=1)
            warm_s = time.perf_counter() - t0
            ds, wall = _timed(grid_spec(n), executor="dask", scheduler=cluster.scheduler_address)
            row = _summary(ds, wall)
            row.update(workers=k, cluster_start_s=start, warmup_s=warm_s)
        finally:
            cluster.close()
        rows.append(row)
        print(f"  dask {k} workers: {row['runs_per_s']:.0f} runs/s ({wall:.2f} s; warm-up {warm_s:.1f} s)",
              flush=True)
    return rows


def _rss_now_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def rss_child(n_runs: int) -> dict:
    """In a fresh process: compile, then a sweep of ~n_runs runs (written to a temporary directory); RSS.

    ``peak_rss_mb`` is the process's high-water mark (the compile sets it); ``rss_growth_mb`` the resident
    size after the sweep (Dataset returned, still referenced) minus that before it (after a 4-run sweep
    that imports xarray, pyarrow and the storage path).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bench_compile()
    side = int(round(n_runs ** 0.5))
    with tempfile.TemporaryDirectory() as tmp:
        _timed(grid_spec(2), out=os.path.join(tmp, "warm"))
        before = _rss_now_mb()
        peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        ds, wall = _timed(grid_spec(side), out=os.path.join(tmp, "s"))
        after = _rss_now_mb()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"n_runs": side * side, "peak_rss_mb": peak, "peak_rss_before_mb": peak_before,
            "rss_before_mb": before, "rss_after_mb": after, "rss_growth_mb": after - before, "wall_s": wall,
            "runs_per_s": side * side / wall, "n_failed": int(ds.attrs["n_failed"])}


def bench_rss(sizes: list) -> list:
    rows = []
    for n in sizes:
        res = subprocess.run([sys.executable, __file__, "--rss-child", str(n)], capture_output=True, text=True,
                             timeout=1800)
        if res.returncode != 0:
            raise RuntimeError(res.stderr[-2000:])
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"  {r['n_runs']} runs (with out=): peak RSS {r['peak_rss_mb']:.0f} MB (before the sweep "
              f"{r['peak_rss_before_mb']:.0f}); resident {r['rss_before_mb']:.0f} -> {r['rss_after_mb']:.0f} MB; "
              f"{r['runs_per_s']:.0f} runs/s", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="/tmp/sweep_bench.json")
    ap.add_argument("--n", type=int, default=32, help="grid side (n x n runs), default 32")
    ap.add_argument("--scipy-sample", type=int, default=20)
    ap.add_argument("--dask", default="1,2,3")
    ap.add_argument("--rss", default="100,1000")
    ap.add_argument("--skip", default="")
    ap.add_argument("--rss-child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rss_child is not None:
        print(json.dumps(rss_child(args.rss_child)))
        return 0
    skip = set(filter(None, args.skip.split(",")))
    warnings.simplefilter("ignore")
    res = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                       "loadavg_start": os.getloadavg()}, "grid": f"{args.n} x {args.n}"}
    print("compile ...", flush=True)
    res["compile"] = bench_compile()
    print(f"  first run {res['compile']['first_run_s']:.2f} s, then {1e3 * res['compile']['second_run_s']:.1f} ms",
          flush=True)
    _timed(grid_spec(2))                                 # the sweep's own first-call imports
    for name, kw in (("local", {}), ("processes", {"executor": "processes", "workers": 2})):
        ds, wall = _timed(grid_spec(args.n), **kw)
        res[name] = _summary(ds, wall)
        print(f"{name}: {res[name]['n_runs']} runs in {wall:.2f} s ({res[name]['runs_per_s']:.0f} runs/s, "
              f"median run {res[name]['run_median_ms']:.2f} ms), engines {res[name]['engines']}", flush=True)
        if name == "local":
            ref = ds
        else:
            same = all(np.array_equal(ref[v].values, ds[v].values, equal_nan=v not in ("message", "engine"))
                       for v in ref.data_vars if v != "wall_s")
            res[name]["bit_identical_to_local"] = bool(same)
    if "scipy" not in skip:
        print("scipy sample ...", flush=True)
        res["scipy"] = bench_scipy(args.n, args.scipy_sample)
        s = res["scipy"]
        print(f"  {s['n_runs']} runs, mean {s['run_mean_ms']:.0f} ms, median {s['run_median_ms']:.0f} ms; "
              f"full grid ~{s['extrapolated_full_grid_2cores_s']:.0f} s on 2 cores ({s['note']})", flush=True)
    if "dask" not in skip:
        print("dask scaling ...", flush=True)
        res["dask"] = bench_dask(args.n, [int(k) for k in args.dask.split(",")])
    if "rss" not in skip:
        print("peak RSS ...", flush=True)
        res["rss"] = bench_rss([int(k) for k in args.rss.split(",")])
    res["machine"]["loadavg_end"] = os.getloadavg()
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
