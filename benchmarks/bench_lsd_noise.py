"""LS+D under measurement noise on the circuit (§5.2): does a larger ``psi = 1/f0``, or forgetting, remove the bias?

Same noise model, filter F1 = 10/(p+10), horizon and integrator settings as the
noise study of ``bench_robustness.py`` (:class:`powerbalance.robustness.StudyConfig`);
the LS+D gains are varied. Writes the final errors ``theta_hat(T) - theta`` per
setting, SNR and seed to ``--out`` (JSON, written atomically).

Usage::

    python benchmarks/bench_lsd_noise.py [--out benchmarks/results/robustness/circuit/lsd_noise.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings

import numpy as np

from powerbalance.diagnostics import StalledEstimatorWarning
from powerbalance.examples import circuit
from powerbalance.noise import BandLimitedNoise
from powerbalance.robustness import FILTERS, X_BOUND, StudyConfig

SETTINGS = [dict(f0=1e4), dict(f0=1e2), dict(f0=1.0), dict(f0=1e4, beta=0.5)]
SNR_DB = (60.0, 40.0)
SEEDS = (1, 2)


def run(settings=SETTINGS, snr_db=SNR_DB, seeds=SEEDS, progress=print):
    cfg = StudyConfig()
    theta = circuit.EXAMPLE.theta
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        ref = circuit.simulate("gd", t_final=cfg.noise_t_final, n_points=cfg.n_points)
    rms = np.sqrt(np.mean(ref.x ** 2, axis=0))
    rows = []
    for snr in snr_db:
        sigma = rms / 10 ** (snr / 20)
        for st in settings:
            finals, fails, wall = [], 0, 0.0
            for seed in seeds:
                noise = BandLimitedNoise(sigma, t_final=cfg.noise_t_final, rate=cfg.noise_rate, seed=seed)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", StalledEstimatorWarning)
                    r = circuit.simulate("lsd", t_final=cfg.noise_t_final, n_points=cfg.n_points,
                                         lam=FILTERS["F1 = 10/(p+10)"], measurement_noise=noise,
                                         rtol=cfg.noise_rtol, atol=cfg.noise_rtol * 1e-2,
                                         x_bound=X_BOUND["circuit"], **st)
                wall += time.perf_counter() - t0
                if r.status >= 0 and r.t[-1] >= cfg.noise_t_final * (1 - 1e-9):
                    finals.append((r.theta_hat[-1] - theta).tolist())
                else:
                    fails += 1
            rows.append(dict(snr_db=snr, settings=st, final_errors=finals, failed=fails, wall_s=wall))
            progress(json.dumps(rows[-1]))
    return dict(example="circuit", filter="F1 = 10/(p+10)", t_final=cfg.noise_t_final, seeds=list(seeds),
                sigma_per_snr={f"{s:g}": (rms / 10 ** (s / 20)).tolist() for s in snr_db}, rows=rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/robustness/circuit/lsd_noise.json")
    args = ap.parse_args(argv)
    res = run()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(args.out)), suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(res, fh, indent=1)
    os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
