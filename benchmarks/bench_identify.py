"""Identification from noisy logs: accuracy, interval coverage, output-error anchor, speed (issue 9).

Parts (``python benchmarks/bench_identify.py PART [--seeds N] [--out DIR]``):

* ``accuracy``  the three rigs of :mod:`powerbalance.examples.rigs` (60 s at 1 kHz, white noise on
  every state): noise-free, 40 dB and 20 dB, ``--seeds`` seeds each; per parameter the RMS relative
  error of ``identify`` (default path), of PBEP least squares alone, and (at 20 dB) of an output-error
  fit started at the truth (the anchor: same criterion, started where no local minimum can catch it);
  coverage of the 95 % intervals.
* ``anchor``    what a user would write instead: ``scipy.optimize.least_squares`` over a
  ``solve_ivp`` simulation (finite-difference Jacobian, ``np.interp`` input, at most 60
  evaluations of the residual), started from all ones and from +-20 % of the truth; accuracy
  and time against ``identify`` on the same logs.
* ``speed``     ``identify(method="ls")`` and the default path on a 60 000-row log against
  filtering the same regression with ``scipy.signal.lsim`` (one call per channel; and one call
  with all channels as a block-diagonal system) and solving with ``numpy.linalg.lstsq``;
  medians over repeats, same run; cold numbers in a fresh process.

Results go to ``DIR/<part>.json`` (default ``benchmarks/results/identify``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

import powerbalance as pb
from powerbalance.examples import rigs
from powerbalance.identification import identify
from powerbalance.identification.core import default_filter
from powerbalance.identification.methods import noise_std, output_error
from powerbalance.identification.problem import Problem
from powerbalance.identification.simulation import choose_substeps
from powerbalance.io import json_safe, write_atomic

RIGS = ("duffing", "pendulum", "friction")


def _truth(name, index):
    return np.array([rigs.rig(name).theta[k] for k in index])


def _oe_at_truth(name, df):
    model = rigs.rig(name).model()
    prob = Problem(model)
    states = [str(s) for s in model.states]
    t, x, u = df["t"].to_numpy(), df[states].to_numpy(), df[["u"]].to_numpy()
    th = _truth(name, prob.params)
    sub = choose_substeps(prob.rhs_kernel(), t, x, u, th)
    return output_error(prob, t, x, u, th, x[0], noise_std(x), substeps=sub).theta


def accuracy(seeds: int):
    out = {}
    for name in RIGS:
        model = rigs.rig(name).model()
        for snr in (None, 40.0, 20.0):
            key = f"{name}/{'clean' if snr is None else f'{snr:g}dB'}"
            rows = {"default": [], "ls": [], "oe_truth": [], "covered": [], "time": []}
            for seed in range(1 if snr is None else seeds):
                df = rigs.make_log(name, snr_db=snr, seed=seed)
                t0 = time.perf_counter()
                res = identify(model, df)
                rows["time"].append(time.perf_counter() - t0)
                tru = _truth(name, res.theta.index)
                rows["default"].append((res.theta.to_numpy() - tru) / tru)
                ci = res.ci()
                rows["covered"].append(((ci["lower"] <= tru) & (tru <= ci["upper"])).to_numpy())
                ls = identify(model, df, method="ls")
                rows["ls"].append((ls.theta.to_numpy() - tru) / tru)
                if snr == 20.0:
                    rows["oe_truth"].append((_oe_at_truth(name, df) - tru) / tru)
            params = list(res.theta.index)
            entry = {"params": params, "seeds": len(rows["time"]), "time_median_s": float(np.median(rows["time"]))}
            for k in ("default", "ls", "oe_truth"):
                if rows[k]:
                    e = np.array(rows[k])
                    entry[f"{k}_rms_rel"] = dict(zip(params, np.sqrt(np.mean(e ** 2, axis=0)).tolist()))
                    entry[f"{k}_max_rel"] = float(np.max(np.abs(e)))
            if rows["oe_truth"]:
                entry["ratio_to_oe_truth"] = {p: entry["default_rms_rel"][p] / entry["oe_truth_rms_rel"][p]
                                              for p in params}
            if snr is not None:
                entry["coverage95"] = float(np.mean(rows["covered"]))
            out[key] = entry
            print(key, json.dumps(json_safe(entry)), flush=True)
    return out


def _anchor_fit(name, df, start, careful=False):
    """The lean user baseline: least_squares over solve_ivp (RK45: the rigs are not stiff),
    finite-difference Jacobian, x(0) fitted too, residuals scaled by each state's spread.

    Default ("quick"): rtol 1e-6 and scipy's default difference step. ``careful``: rtol 1e-8 and
    ``diff_step=1e-5``, so that the difference quotients are not swamped by the integrator's error."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import least_squares

    model = rigs.rig(name).model()
    states = [str(s) for s in model.states]
    t, x, u = df["t"].to_numpy(), df[states].to_numpy(), df["u"].to_numpy()
    rtol = 1e-8 if careful else 1e-6
    plant = model.plant()
    f, g = plant.f, plant.g

    def resid(p):
        th = np.asarray(p[:-2])

        def rhs(tt, z):
            return f(z, th) + g(z, th)[:, 0] * np.interp(tt, t, u)

        sol = solve_ivp(rhs, (t[0], t[-1]), p[-2:], t_eval=t, method="RK45", rtol=rtol, atol=rtol * 1e-2)
        if not sol.success or sol.y.shape[1] != t.size:
            return np.full(x.size, 1e6)
        return ((sol.y.T - x) / x.std(axis=0)).ravel()

    p0 = np.r_[start, x[0]]
    lo = np.r_[np.zeros(len(start)), -np.inf, -np.inf]
    t0 = time.perf_counter()
    sol = least_squares(resid, np.maximum(p0, lo + 1e-6), bounds=(lo, np.inf), method="trf", x_scale="jac",
                        max_nfev=60, diff_step=1e-5 if careful else None)
    return sol.x[:-2], time.perf_counter() - t0, int(sol.nfev)


def anchor(seeds: int, careful: bool):
    out = {}
    todo = [(name, snr) for name in RIGS for snr in (40.0, 20.0)] if not careful else [("duffing", 40.0)]
    for name, snr in todo:
        model = rigs.rig(name).model()
        params = [str(s) for s in model.params]
        tru = _truth(name, params)
        signs = np.array([1, -1, 1, -1][:len(params)])
        for seed in range(seeds):
            df = rigs.make_log(name, snr_db=snr, seed=seed)
            t0 = time.perf_counter()
            res = identify(model, df)
            t_ours = time.perf_counter() - t0
            row = {"identify": {"max_rel": float(np.max(np.abs(res.theta.to_numpy() / tru - 1))), "time_s": t_ours}}
            starts = {"pm20": tru * (1 + 0.2 * signs)} if careful else \
                {"ones": np.ones(len(params)), "pm20": tru * (1 + 0.2 * signs)}
            for label, st in starts.items():
                th, el, nfev = _anchor_fit(name, df, st, careful=careful)
                row[f"anchor_{label}"] = {"max_rel": float(np.max(np.abs(th / tru - 1))), "time_s": el,
                                          "nfev": nfev, "start": st.tolist(), "careful": careful}
            key = f"{name}/{snr:g}dB/seed{seed}"
            out[key] = row
            print(key, json.dumps(json_safe(row)), flush=True)
    return out


def _lsim_baseline(prob, df, states):
    """Filter every PBEP channel with scipy.signal.lsim, assemble, solve with numpy.linalg.lstsq."""
    from scipy.signal import lsim

    t = df["t"].to_numpy()
    x, u = df[states].to_numpy(), df[["u"]].to_numpy()
    low, high = prob.inputs(x, u, np.zeros((len(t), 0)))
    F = prob.filter
    n, d = F.num, F.den
    hp_num = np.polymul(n, [1.0, 0.0])          # p F(p): proper, not strictly
    F_low = np.column_stack([lsim((n, d), low[:, k], t)[1] for k in range(low.shape[1])])
    pF_high = np.column_stack([lsim((hp_num, d), high[:, k], t, X0=None)[1] for k in range(high.shape[1])])
    Y, Om = prob.regression.assemble_many(F_low, pF_high)
    return np.linalg.lstsq(Om[:, :, 0], Y[:, 0], rcond=None)[0]


def _lsim_block(prob, df, states):
    """Same, one lsim call on a block-diagonal system holding every channel."""
    import scipy.linalg
    from scipy.signal import lsim, tf2ss

    t = df["t"].to_numpy()
    x, u = df[states].to_numpy(), df[["u"]].to_numpy()
    low, high = prob.inputs(x, u, np.zeros((len(t), 0)))
    F = prob.filter
    A1, B1, C1, D1 = tf2ss(F.num, F.den)
    A2, B2, C2, D2 = tf2ss(np.polymul(F.num, [1.0, 0.0]), F.den)
    blocks = [(A1, B1, C1, D1)] * low.shape[1] + [(A2, B2, C2, D2)] * high.shape[1]
    A = scipy.linalg.block_diag(*[b[0] for b in blocks])
    B = scipy.linalg.block_diag(*[b[1] for b in blocks])
    C = scipy.linalg.block_diag(*[b[2] for b in blocks])
    D = scipy.linalg.block_diag(*[b[3] for b in blocks])
    out = lsim((A, B, C, D), np.hstack([low, high]), t)[1]
    Y, Om = prob.regression.assemble_many(out[:, :low.shape[1]], out[:, low.shape[1]:])
    return np.linalg.lstsq(Om[:, :, 0], Y[:, 0], rcond=None)[0]


def speed(repeat: int):
    name = "duffing"
    model = rigs.rig(name).model()
    states = [str(s) for s in model.states]
    df = rigs.make_log(name, snr_db=40, seed=0)
    assert len(df) >= 60000
    prob = Problem(model, filter=default_filter(df["t"].to_numpy(), df[states].to_numpy()))
    identify(model, df, method="ls")
    identify(model, df)
    times = {"identify_ls": [], "identify_default": [], "lsim_per_channel": [], "lsim_block": []}
    for _ in range(repeat):
        for key, fn in (("identify_ls", lambda: identify(model, df, method="ls")),
                        ("identify_default", lambda: identify(model, df)),
                        ("lsim_per_channel", lambda: _lsim_baseline(prob, df, states)),
                        ("lsim_block", lambda: _lsim_block(prob, df, states))):
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    G_ls = identify(model, df, method="ls").G_hat.to_numpy()
    G_lsim = _lsim_baseline(prob, df, states)
    out = {"rows": len(df), "repeat": repeat, "median_s": med,
           "ratio_lsim_per_channel_to_identify_ls": med["lsim_per_channel"] / med["identify_ls"],
           "ratio_lsim_block_to_identify_ls": med["lsim_block"] / med["identify_ls"],
           "ratio_lsim_per_channel_to_identify_default": med["lsim_per_channel"] / med["identify_default"],
           "G_ls_vs_lsim_max_rel_diff": float(np.max(np.abs(G_ls / G_lsim - 1)))}
    code = ("import time; t0=time.perf_counter(); import powerbalance as pb; from powerbalance.examples import rigs;"
            "df=rigs.make_log('duffing', snr_db=40, t_final=60.0); t1=time.perf_counter();"
            "from powerbalance.identification import identify; identify(rigs.rig('duffing').model(), df{kw});"
            "print(time.perf_counter()-t1)")
    for label, kw, env_extra in (("cold_ls_warm_cache", ", method='ls'", {}),
                                 ("cold_default_warm_cache", "", {}),
                                 ("cold_default_empty_cache", "", {"NUMBA_CACHE_DIR": "__tmp__"})):
        env = dict(os.environ)
        if env_extra:
            import tempfile

            env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp()
        r = subprocess.run([sys.executable, "-c", code.format(kw=kw)], capture_output=True, text=True, env=env)
        out[label + "_s"] = float(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else r.stderr[-500:]
    print(json.dumps(json_safe(out), indent=1), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("part", choices=("accuracy", "anchor", "speed"))
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--careful", action="store_true", help="anchor: the careful baseline (rtol 1e-8, diff_step 1e-5), "
                                                           "one rig, +-20 %% start only (about half an hour)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "identify"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    res = {"accuracy": lambda: accuracy(args.seeds), "anchor": lambda: anchor(args.seeds, args.careful),
           "speed": lambda: speed(args.repeat)}[args.part]()
    res = {"part": args.part, "powerbalance": pb.__version__, "results": res}
    stem = args.part + ("_careful" if args.part == "anchor" and args.careful else "")
    write_atomic(os.path.join(args.out, f"{stem}.json"), (json.dumps(json_safe(res), indent=1) + "\n").encode())


if __name__ == "__main__":
    main()
