"""The circuit's 20 dB rows of the noise study that "Robustness (issue 4)" did not run.

G+D, DREM, normalised G+D and the gradient scheme at 20 dB with ``F1`` and ``F2``, seeds 1-4, with the
study's machinery and settings (:func:`powerbalance.robustness.noise_study`; LSODA at ``rtol = 1e-6``,
runs stopped at ``|x| > 1e4``). LS+D's and IV-LS+D's 20 dB rows are in ``results/robustness_ivlsd``.
Every finished row is checkpointed; an interrupted run resumes.

Usage::

    python benchmarks/bench_noise_20db.py [--out benchmarks/results/robustness_20db]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from powerbalance.io import json_safe, write_atomic
from powerbalance.robustness import StudyConfig, noise_study


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(os.path.dirname(os.path.abspath(__file__))) / "results"
                    / "robustness_20db")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = StudyConfig(estimators=("gd", "drem", "ngd", "gradient"), snr_db=(20.0,), seeds=(1, 2, 3, 4))
    t0 = time.perf_counter()
    part = noise_study("circuit", cfg, progress=lambda m: print(m, flush=True),
                       rows_file=args.out / "circuit_noise_20db_rows.json")
    out = dict(config=repr(cfg), part=part, wall_s=time.perf_counter() - t0)
    write_atomic(args.out / "circuit_noise_20db.json", (json.dumps(json_safe(out), indent=1) + "\n").encode())
    for r in part["rows"]:
        print(json.dumps(json_safe({k: r[k] for k in ("estimator", "filter", "snr_db", "bias", "sd", "failed")
                                    if k in r})))


if __name__ == "__main__":
    main()
