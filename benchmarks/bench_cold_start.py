"""Cold start of the paper's circuit (G+D, 20 s), each in a fresh process: scipy engine, fast engine with an empty
numba cache, and fast engine for a model seen before (same cache directory).

Usage::

    python benchmarks/bench_cold_start.py [--repeat 3]

Prints JSON: per configuration the import time, the first call and a second (warm) call, medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CODE = ("import json, time; t0 = time.perf_counter(); from powerbalance.examples import circuit; "
        "t1 = time.perf_counter(); r = circuit.simulate('gd', engine='{engine}'); t2 = time.perf_counter(); "
        "circuit.simulate('gd', engine='{engine}'); t3 = time.perf_counter(); "
        "print(json.dumps(dict(import_s=t1 - t0, first_s=t2 - t1, warm_s=t3 - t2, "
        "theta=r.theta_hat[-1].tolist())))")


def run(engine: str, cache: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    out = subprocess.run([sys.executable, "-c", CODE.format(engine=engine)], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    res = {"scipy (warm numba cache)": [], "fast, empty numba cache": [], "fast, model seen before": []}
    warm_dir = tempfile.mkdtemp()
    run("fast", warm_dir)                       # fill the cache once
    for _ in range(args.repeat):
        res["scipy (warm numba cache)"].append(run("scipy", warm_dir))
        res["fast, model seen before"].append(run("fast", warm_dir))
    res["fast, empty numba cache"].append(run("fast", tempfile.mkdtemp()))
    med = {k: {f: sorted(r[f] for r in v)[len(v) // 2] for f in ("import_s", "first_s", "warm_s")}
           for k, v in res.items()}
    print(json.dumps(dict(medians=med, repeat=args.repeat, loadavg=os.getloadavg()), indent=1))


if __name__ == "__main__":
    main()
