"""Cold start of the paper's circuit (G+D, 20 s), each configuration in a fresh process, against the plain script.

Usage::

    python benchmarks/bench_cold_start.py [--repeat 5] [--empty-cache [--empty-estimators gd,default]] [--new-model] [--study 1,2,20] [--no-byte-code] [--out FILE]

The package's and ``benchmarks/``' byte code is compiled first (what ``pip install .`` does for the package; in an
editable install under ``PYTHONDONTWRITEBYTECODE=1`` each process would compile them from source), unless
``--no-byte-code``.

Configurations (interleaved, medians over ``--repeat`` rounds):

* ``plain script``: ``bench_closed_loop.user_script`` (numpy + ``solve_ivp`` LSODA, rtol 1e-9, atol 1e-9),
  what a user writes instead of the library;
* ``default call``: ``circuit.simulate("gd")`` -- the README's call, ``engine="auto"`` -- on a machine whose
  compiled driver is ready (the cache directory filled once, as after the first run or ``powerbalance warmup``);
* ``scipy engine``: ``circuit.simulate("gd", engine="scipy")``, same cache directory;
* ``fast engine``: ``circuit.simulate("gd", engine="fast")``, same cache directory.

With ``--empty-cache``, once each in an empty numba cache directory: the default call (auto -> scipy, background
compilation off so that it does not share the cores with the measurement) and ``engine="fast"`` (the driver and
model compiled in the process: the cost of the first compiled run on a fresh install), with its CPU time (the
second process that compiles the driver's kernels included), against the same with that second process off
(``POWERBALANCE_PARALLEL_COMPILE=0``), ``--empty-repeat`` rounds interleaved, for each estimator of
``--empty-estimators`` (G+D by default; ``default`` is LS+D, whose scheme compiles other kernels).

With ``--new-model``, a model this machine has never run (a copy of the circuit's module under a new name,
written for each process, so its compiled model is never cached; the driver is ready), ``--study`` runs in one
process: the default call (``AutoSolver``: scipy for a loop seen for the first time, compiled from its second
run), ``engine="fast"`` (the model compiled at the first run) and ``engine="scipy"`` -- the measurement behind
the default's choice.

``warm`` (always): one more fresh process that makes the README's call and the plain script's run 7 times each,
interleaved, after one of each, and reports the medians: the default call warm against the plain script.

Each process runs with ``NUMBA_CACHE_DIR`` set to the run's cache directory and ``PYTHONPATH`` starting with
``benchmarks/`` (the caller's ``PYTHONPATH`` follows, so a checkout can be measured without installing it).
Each process of the rows above makes one call. Each row: ``total_s`` (the whole process, interpreter start to exit, measured by the
parent), ``import_s`` and ``first_s`` (inside the process), ``start_s`` (spawn to the first line: interpreter start,
``site`` and ``.pth`` files) and ``exit_s`` (the last line to the parent seeing the exit: interpreter teardown), both
by the wall clock, and ``cpu_s`` (user + system, all threads); warm calls are measured by ``bench_engines.py``.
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

HERE = os.path.dirname(os.path.abspath(__file__))

LIB = ("import json, time; w0 = time.time(); t0 = time.perf_counter(); from powerbalance.examples import circuit; "
       "t1 = time.perf_counter(); r = circuit.simulate('{est}'{opt}); t2 = time.perf_counter(); "
       "print(json.dumps(dict(import_s=t1 - t0, first_s=t2 - t1, engine=r.settings['engine'], "
       "theta=r.theta_hat[-1].tolist(), w0=w0, w1=time.time())))")
PLAIN = ("import json, time; w0 = time.time(); t0 = time.perf_counter(); import numpy as np; "
         "from scipy.integrate import solve_ivp; "
         "import bench_closed_loop as B; t1 = time.perf_counter(); sol = B.user_script(1e-9); "
         "t2 = time.perf_counter(); "
         "print(json.dumps(dict(import_s=t1 - t0, first_s=t2 - t1, engine='plain', "
         "theta=sol.y[18:20, -1].tolist(), w0=w0, w1=time.time())))")
CONFIGS = {"plain script": (PLAIN, ""), "default call": (LIB, ""), "scipy engine": (LIB, ", engine='scipy'"),
           "fast engine": (LIB, ", engine='fast'")}


WARM = ("import json, time, statistics; from powerbalance.examples import circuit; import bench_closed_loop as B; "
        "circuit.simulate('gd'); B.user_script(1e-9); a = []; b = []\n"
        "for _ in range(7):\n"
        "    t0 = time.perf_counter(); r = circuit.simulate('gd'); a.append(time.perf_counter() - t0)\n"
        "    t0 = time.perf_counter(); B.user_script(1e-9); b.append(time.perf_counter() - t0)\n"
        "print(json.dumps(dict(default_call_s=statistics.median(a), plain_script_s=statistics.median(b), "
        "engine=r.settings['engine'], stalled=bool(r.stalled))))")


NEW = ("import json, sys, time; sys.path.insert(0, {dir!r}); w0 = time.time(); t0 = time.perf_counter(); "
       "import {mod} as circuit; t1 = time.perf_counter(); rs = [circuit.simulate('gd', stall=None{opt}) "
       "for _ in range({n})]; t2 = time.perf_counter(); "
       "print(json.dumps(dict(import_s=t1 - t0, first_s=t2 - t1, engine=[r.settings['engine'] for r in rs], "
       "theta=rs[-1].theta_hat[-1].tolist(), w0=w0, w1=time.time())))")
_SRC = os.path.join(os.path.dirname(HERE), "src", "powerbalance", "examples", "circuit.py")


def _new_model(directory: str, tag: str) -> str:
    """A module of the circuit that this machine has never run (its own file: a model key of its own)."""
    import re

    with open(_SRC) as fh:
        text = fh.read()
    text = re.sub(r"^from \.\.(\w)", r"from powerbalance.\1", text, flags=re.M)
    text = re.sub(r"^from \.(\w)", r"from powerbalance.examples.\1", text, flags=re.M)
    name = f"user_circuit_{tag}"
    with open(os.path.join(directory, name + ".py"), "w") as fh:
        fh.write(text + f"\n_TAG = {tag!r}\n")
    return name


def run(code: str, cache: str, **env_extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("POWERBALANCE_ENGINE", "POWERBALANCE_WARMUP")}
    path = os.pathsep.join(p for p in (HERE, os.environ.get("PYTHONPATH", "")) if p)   # keep the caller's too
    env.update(NUMBA_CACHE_DIR=cache, PYTHONPATH=path, **env_extra)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0, t0 = time.time(), time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, cwd=HERE)
    total = time.perf_counter() - t0
    w1 = time.time()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update(total_s=total, cpu_s=(after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
    if "w0" in row:     # interpreter start (to the first line) and exit (after the last), by the wall clock
        row.update(start_s=row.pop("w0") - w0, exit_s=w1 - row.pop("w1"))
    return row


def _median(rows, key):
    vals = sorted(r[key] for r in rows)
    return vals[len(vals) // 2]


def compile_byte_code() -> str:
    """Compile the byte code of the imported package and of ``benchmarks/``, as ``pip install .`` (the README's
    install) does for the package: in an editable install under ``PYTHONDONTWRITEBYTECODE=1`` every process
    otherwise compiles the package's ~40 modules from source (measured 0.03-0.05 s of its imports, and 0.025 s of
    the first call, which imports the compiled engine's modules). Returns what was compiled."""
    import compileall
    import importlib.util

    spec = importlib.util.find_spec("powerbalance")
    pkg = os.path.dirname(spec.origin) if spec is not None and spec.origin else None
    done = []
    for d in (pkg, HERE):
        if d and os.access(d, os.W_OK) and compileall.compile_dir(d, quiet=1, workers=1):
            done.append(d)
    return "compiled: " + ", ".join(done) if done else "not compiled (directories not writable)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--empty-cache", action="store_true", help="also the two empty-cache rows (~1 min)")
    ap.add_argument("--empty-repeat", type=int, default=1, help="rounds of the empty-cache engine='fast' rows")
    ap.add_argument("--empty-estimators", default="gd",
                    help="the circuit's estimators of the empty-cache engine='fast' rows, e.g. gd,default (LS+D)")
    ap.add_argument("--new-model", action="store_true", help="also a model never run before, in studies")
    ap.add_argument("--study", default="1,2,20", help="runs per process of the --new-model rows")
    ap.add_argument("--out", default=None, help="write the JSON here too")
    ap.add_argument("--no-byte-code", action="store_true",
                    help="measure the package and benchmarks/ as they are, without compiling their byte code first")
    args = ap.parse_args(argv)
    byte_code = "as found" if args.no_byte_code else compile_byte_code()
    cache = tempfile.mkdtemp(prefix="pb-cold-")
    run(LIB.format(est="gd", opt=", engine='fast'"), cache)           # the driver and the model compiled once: "ready"
    rows = {k: [] for k in CONFIGS}
    for _ in range(args.repeat):
        for name, (code, opt) in CONFIGS.items():
            rows[name].append(run(code.format(est="gd", opt=opt), cache))
    med = {k: {f: _median(v, f) for f in ("total_s", "import_s", "first_s", "start_s", "exit_s", "cpu_s")}
           | {"engine": v[0]["engine"]} for k, v in rows.items()}
    res = dict(medians=med, repeat=args.repeat, byte_code=byte_code)
    w = run(WARM, cache)
    w["plain / default call"] = round(w["plain_script_s"] / w["default_call_s"], 1)
    res["warm (same process, medians of 7)"] = w
    if args.empty_cache:
        fast = {}
        for est in args.empty_estimators.split(","):
            suffix = "" if est == "gd" else f", {est!r}"
            fast[f"fast engine (kernels in a second process){suffix}"] = (est, {})
            fast[f"fast engine, one process{suffix}"] = (est, {"POWERBALANCE_PARALLEL_COMPILE": "0"})
        trials = {k: [] for k in fast}
        for _ in range(args.empty_repeat):
            for name, (est, env) in fast.items():
                trials[name].append(run(LIB.format(est=est, opt=", engine='fast'"), tempfile.mkdtemp(prefix="pb-cold-"),
                                        **env))
        res["empty cache"] = {
            "default call (auto -> scipy, background compile off)":
                run(LIB.format(est="gd", opt=""), tempfile.mkdtemp(prefix="pb-cold-"), POWERBALANCE_WARMUP="0"),
            **{k: {f: _median(v, f) for f in ("total_s", "first_s", "cpu_s")} | {"n": len(v)}
               for k, v in trials.items()},
        }
    if args.new_model:
        users = tempfile.mkdtemp(prefix="pb-user-")
        new = {}
        for n in (int(v) for v in args.study.split(",")):
            for name, opt in (("default call", ""), ("fast engine", ", engine='fast'"),
                              ("scipy engine", ", engine='scipy'")):
                trials = []
                for k in range(args.repeat):
                    mod = _new_model(users, f"{n}_{name.split()[0]}_{k}")
                    trials.append(run(NEW.format(dir=users, mod=mod, opt=opt, n=n), cache, POWERBALANCE_WARMUP="0"))
                new[f"{name}, {n} run(s)"] = {f: _median(trials, f) for f in ("total_s", "first_s", "cpu_s")} | {
                    "engines": trials[0]["engine"][:3] + (["..."] if n > 3 else [])}
        res["new model (driver ready, the model never run)"] = new
    plain = med["plain script"]
    res["total / plain script's total"] = {k: round(v["total_s"] / plain["total_s"], 3) for k, v in med.items()}
    res["loadavg"] = os.getloadavg()
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
