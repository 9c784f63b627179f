"""Command line: ``powerbalance reproduce circuit|ph`` runs both schemes of a paper example.

::

    powerbalance reproduce circuit [--out DIR] [--json] [--engine auto|scipy|fast] [--t-final T]
    powerbalance warmup [--quiet]
    powerbalance robustness circuit|ph [--out DIR] [--quick] [--json]
    powerbalance sweep CONFIG.toml [--executor local|processes|dask] [--scheduler ADDR] [--workers N]
                       [--out DIR] [--resume | --no-resume] [--json] [--no-figures]
    powerbalance --version

``reproduce`` simulates the G+D scheme (PBEP, Lemma 1) and the gradient scheme (standard
LRE, eq. (graest)) with the example's defaults, writes the figures of
:func:`powerbalance.plotting.example_figures` as PNG and ``summary.json`` into ``DIR``
(default ``./out/<example>``), and prints a short table, or with ``--json`` the summary.
Every file is written to a temporary file in ``DIR`` and renamed into place, so an
interrupted run never leaves a truncated file.

Each scheme's entry in ``summary.json`` has a ``stall`` record (the stall detector of
:mod:`powerbalance.diagnostics`: ``stalled``, ``since``, ``rate_final``, ``budget``,
``criterion``); a stalled run is listed under the table (the gradient scheme of the
paper stalls by design).

``robustness`` runs :func:`powerbalance.robustness.robustness_study` (convergence region
over grids of starts, measurement noise with two filters, every estimator) and writes
``robustness.json``, the figures ``convergence_theta.png``, ``convergence_x0.png``,
``noise.png`` and prints the Markdown tables; ``--quick`` is the 3 x 3 smoke test
(minutes for the circuit, well under one for ``ph``). The full study takes about an hour
per example on one core (see BENCHMARKS.md); each finished part (a grid, the noise study) is
kept in ``DIR/parts`` and reused when the same command is run again after an interruption.

``sweep`` runs the study a TOML file describes (:mod:`powerbalance.sweeps`: an example or a model
file, ``model = "rig.toml"`` relative to the configuration, with its controller or open-loop input and
the true parameters, :mod:`powerbalance.sweeps.modelspec`; axes as grids, values or random draws,
zipped or crossed) on one of the executors, keeps every finished run
in ``DIR`` (default ``./out/sweep-<config name>``) and resumes from there when run again; it writes
``results.parquet``, ``summary.json`` and the figures ``DIR/figures/*.png|svg``, and prints the
counts (``--json``: ``n_runs``, ``n_done``, ``n_failed``, ``n_converged``, ...). Failed runs are
outcomes of the study: they are counted, not an error.

Exit codes: 0 success; 1 an integration failed (outputs are still written, with its
status and message); 2 bad arguments (unknown example, ``--out`` not a writable directory,
engine not available). Comparisons with the paper are reported under ``checks`` and do
not change the exit code.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import scipy

from . import __version__
from .io import json_safe as _json_safe
from .io import write_atomic as _write_atomic

__all__ = ["main", "summarize"]

# §5.2 as reported: Theta_hat -> (1.00, 0.17, 0.25) while Theta = (1, 1, 1.5); G+D x2 -> kappa = 15.
PAPER = {
    "circuit": {
        "section": "5.2",
        "gradient.Theta_hat_final": [1.00, 0.17, 0.25],
        "gradient.Theta_true": [1.0, 1.0, 1.5],
        "gd.x2_final": 15.0,
        "claims": "G+D estimates converge to theta = (1, 1.5) and x2 -> kappa = 15 (Figs. 2-3); the gradient "
                  "estimate Theta_hat -> (1.00, 0.17, 0.25) != Theta and x2 is not driven to kappa (Figs. 4-5)",
    },
    "ph": {
        "section": "5.1",
        "claims": "G+D converges for all x(0) != 0; the gradient on the overparameterised LRE converges iff "
                  "F[u] is not square integrable, which regulation (u -> 0) prevents. No values or figure given.",
    },
}
TOL_PAPER_THETA = 0.02  # the paper prints two decimals
TOL_GD_THETA = 1e-3
TOL_GD_X2 = 0.05
TOL_PH_GD = 1e-6
MIN_PH_GRADIENT_ERROR = 0.1


class UsageError(Exception):
    """A bad command-line argument; the message names it."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    from .examples import EXAMPLES

    parser = argparse.ArgumentParser(prog="powerbalance", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"powerbalance {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    rep = sub.add_parser("reproduce", help="run both schemes of a paper example; write figures and summary.json",
                         description="Run the G+D and the gradient scheme of one example of §5 and write the "
                                     "figures and summary.json.")
    rep.add_argument("example", choices=sorted(EXAMPLES), help="circuit (§5.2, Figs. 2-5) or ph (§5.1)")
    rep.add_argument("--out", type=Path, default=None, metavar="DIR", help="output directory (default ./out/<example>)")
    rep.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    rep.add_argument("--engine", choices=("auto", "scipy", "fast"), default=None,
                     help="integrator: auto (default: the compiled loop when it is compiled on this machine, "
                          "else scipy LSODA), scipy or fast (the compiled loop)")
    rep.add_argument("--t-final", type=_positive_float, default=None, metavar="T",
                     help="simulated time in seconds (default: the example's, 20 s)")
    rob = sub.add_parser("robustness", help="convergence region and noise study of every estimator",
                         description="Convergence region (grids of starts) and measurement-noise study of the "
                                     "estimators gd, lsd, drem, ngd and gradient on one example; writes "
                                     "robustness.json and figures.")
    rob.add_argument("example", choices=sorted(EXAMPLES), help="circuit (§5.2) or ph (§5.1)")
    rob.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="output directory (default ./out/robustness-<example>)")
    rob.add_argument("--quick", action="store_true", help="3 x 3 grids, one SNR, one seed, 5 s noise runs")
    rob.add_argument("--json", action="store_true", help="print robustness.json on stdout instead of the tables")
    ide = sub.add_parser("identify", help="parameters of a model (TOML) from a measured log (CSV / Parquet)",
                         description="Identify the parameters of a model file from a log: PBEP least squares, "
                                     "instrumental variables, output error; a table of estimates and 95 percent "
                                     "intervals on stdout.")
    ide.add_argument("--model", required=True, metavar="M.toml",
                     help="model file (keys states, inputs, params, storage, dissipation, supply, dynamics, ...), "
                          "or the name of a shipped one: duffing, pendulum, friction")
    ide.add_argument("--data", required=True, metavar="LOG", help="log as .csv or .parquet with a column t")
    ide.add_argument("--columns", default=None, metavar="a=b,...",
                     help="rename columns of the log to the model's names: column_in_log=model_name,...")
    ide.add_argument("--method", choices=("auto", "ls", "iv", "oe"), default="auto")
    ide.add_argument("--gaps", choices=("error", "keep"), default="error",
                     help="time steps > 10x the median: refuse (default) or integrate across")
    ide.add_argument("--input-hold", choices=("cubic", "foh", "zoh"), default="cubic",
                     help="how the simulation holds the logged inputs between samples: cubic (default, a smooth "
                          "input), foh (linear), zoh (a DAC's zero-order hold: otherwise a bias of order h u')")
    ide.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    ide.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="write identification.json and figures (PNG, SVG) into DIR, atomically")
    mk = sub.add_parser("make-log", help="write a synthetic log of a built-in test rig (to try identify)",
                        description="Simulate a built-in rig under a multisine and write its log.")
    mk.add_argument("rig", choices=("duffing", "pendulum", "friction"))
    mk.add_argument("--out", type=Path, required=True, metavar="FILE", help=".csv or .parquet")
    mk.add_argument("--snr", type=float, default=None, metavar="DB", help="white noise on every state at this SNR")
    mk.add_argument("--seed", type=int, default=0)
    mk.add_argument("--t-final", type=_positive_float, default=60.0, metavar="T", help="length in seconds (60)")
    mk.add_argument("--rate", type=_positive_float, default=1000.0, metavar="HZ", help="sampling rate (1000)")
    swp = sub.add_parser("sweep", help="run a study (grids, random draws, noise) of an example or a model file; "
                                       "resumable",
                         description="Run every point of the study described by CONFIG.toml, keep each finished "
                                     "run in DIR (rerun to resume), write results.parquet, summary.json and "
                                     "figures.")
    swp.add_argument("config", type=Path, metavar="CONFIG.toml",
                     help="the study: example or model (+ controller or input), estimator, t_final, [axes], "
                          "zip, [params], ... (see powerbalance.sweeps)")
    swp.add_argument("--executor", choices=("local", "processes", "dask"), default=None,
                     help="where runs are computed: this process (default), a process pool, dask.distributed")
    swp.add_argument("--scheduler", default=None, metavar="ADDR",
                     help="address of a Dask scheduler (tcp://host:8786); implies --executor dask")
    swp.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                     help="worker processes of the pool or of the LocalCluster (default: CPUs)")
    swp.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="output directory (default ./out/sweep-<config name>)")
    swp.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                     help="keep the runs already in DIR (default) or start over")
    swp.add_argument("--json", action="store_true", help="print the summary as JSON; no progress bar")
    swp.add_argument("--no-figures", action="store_true", help="do not write the figures")
    wrm = sub.add_parser("warmup", help="compile the compiled engine's driver now (once per installation)",
                         description="Compile (or load from the cache) the compiled engine's driver, so that "
                                     "simulate's default engine uses it from the first call.")
    wrm.add_argument("--quiet", action="store_true", help="no messages")
    return parser


def _warmup(args) -> int:
    from .warmup import main as warmup_main

    return warmup_main(["--quiet"] if args.quiet else [])


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def main(argv=None) -> int:
    """Entry point of the ``powerbalance`` console script; returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed usage/error (code 2) or --help/--version (code 0)
        return 0 if exc.code is None else int(exc.code)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    handlers = {"robustness": _robustness, "reproduce": _reproduce, "identify": _identify, "make-log": _make_log,
                "sweep": _sweep, "warmup": _warmup}
    try:
        return handlers[args.command](args)
    except BrokenPipeError:   # e.g. `powerbalance identify ... | head`: the reader has gone, nothing to report
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except UsageError as exc:
        print(f"powerbalance: error: {exc}", file=sys.stderr)
        return 2


# ---------------------------------------------------------------------------- reproduce

def _output_dir(out: Path | None, example: str) -> Path:
    """Create ``out`` if needed and check a file can be written there."""
    out = Path("out", example) if out is None else out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"argument --out: {str(out)!r} exists and is not a directory") from None
    except OSError as exc:
        raise UsageError(f"argument --out: cannot create directory {str(out)!r}: {exc.strerror}") from None
    if not out.is_dir():
        raise UsageError(f"argument --out: {str(out)!r} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(dir=out, prefix=".powerbalance-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(f"argument --out: cannot write in {str(out)!r}: {exc.strerror}") from None
    return out


def _run(module, scheme: str, engine: str, t_final):
    from .diagnostics import StalledEstimatorWarning

    start = time.perf_counter()
    try:
        with warnings.catch_warnings():  # recorded in result.stall and reported in the summary
            warnings.simplefilter("ignore", StalledEstimatorWarning)
            result = module.simulate(scheme, engine=engine, t_final=t_final)
    except ImportError as exc:
        if engine == "fast":
            raise UsageError(f"argument --engine: 'fast' is not available ({exc})") from None
        raise
    return result, time.perf_counter() - start


def _reproduce(args) -> int:
    from .examples import EXAMPLES
    from .simulate import default_engine

    start = time.perf_counter()
    out = _output_dir(args.out, args.example)
    module = EXAMPLES[args.example]
    args.engine = args.engine or default_engine()
    results, walls = {}, {}
    for scheme in ("gd", "gradient"):
        results[scheme], walls[scheme] = _run(module, scheme, args.engine, args.t_final)

    from .plotting import (
        example_figures,  # matplotlib only now, and only through plotting
    )

    figures = example_figures(args.example, results)
    try:
        for stem, fig in figures.items():
            _write_atomic(out / f"{stem}.png", lambda fh, fig=fig: fig.savefig(fh, format="png", dpi=120))
        summary = summarize(args.example, results, engine=args.engine, wall_time=walls,
                            figures=[f"{stem}.png" for stem in figures])
        summary["wall_time_s"]["total"] = time.perf_counter() - start
        text = json.dumps(_json_safe(summary), indent=2, allow_nan=False)
        _write_atomic(out / "summary.json", lambda fh: fh.write((text + "\n").encode()))
    except OSError as exc:
        raise UsageError(f"argument --out: cannot write in {str(out)!r}: {exc.strerror or exc}") from None
    if args.json:
        print(text)
    else:
        print(_table(summary, out))
    return 0 if all(r.status >= 0 for r in results.values()) else 1


# ---------------------------------------------------------------------------- summary

def _norm(v) -> float:
    return float(np.linalg.norm(np.asarray(v, dtype=float)))


def _run_summary(r) -> dict:
    return {"status": r.status, "message": r.message, "success": r.success, "engine": r.engine,
            "nfev": r.nfev, "njev": r.njev, "nlu": r.nlu, "nsteps": r.nsteps, "n_samples": len(r.t),
            "t_final": r.t[-1], "x_final": r.x[-1], "u_final": r.u[-1],
            "stall": None if r.stall is None else r.stall.to_dict()}


def _check(value: float, tol: float, *, at_most: bool = True, what: str) -> dict:
    ok = bool(value <= tol) if at_most else bool(value > tol)
    if not math.isfinite(value):
        ok = False
    return {"what": what, "value": value, ("tol" if at_most else "min"): tol, "ok": ok}


def summarize(example: str, results: dict, *, engine: str, wall_time: dict | None = None,
              figures: list | None = None) -> dict:
    """The ``summary.json`` content of a ``reproduce`` run (not yet JSON-safe; see ``_json_safe``).

    ``results`` maps ``"gd"`` and ``"gradient"`` to their :class:`SimulationResult`.
    """
    gd, gr = results["gd"], results["gradient"]
    theta = np.asarray(gd.theta_true, dtype=float)
    gd_err = gd.theta_hat[-1] - theta
    gr_err = gr.theta_hat[-1] - gr.theta_true
    return {
        "example": example,
        "version": __version__,
        "engine": engine,
        "versions": {"python": platform.python_version(), "numpy": np.__version__,
                     "scipy": scipy.__version__},
        "x_star": None if gd.x_star is None else gd.x_star[-1],
        "gd": dict(_run_summary(gd), theta_hat_final=gd.theta_hat[-1], theta_true=theta,
                   theta_used_final=gd.theta_used[-1], error_final=_norm(gd_err),
                   delta_final=None if gd.delta is None else gd.delta[-1]),
        "gradient": dict(_run_summary(gr), Theta_hat_final=gr.theta_hat[-1], Theta_true=gr.theta_true,
                         error_final=_norm(gr_err), theta_used_final=gr.theta_used[-1], theta_true=theta,
                         theta_used_error_final=_norm(gr.theta_used[-1] - theta)),
        "settings": {"gd": gd.settings, "gradient": gr.settings},
        "paper": PAPER.get(example),
        "checks": _checks(example, gd, gr),
        "figures": figures or [],
        "wall_time_s": dict(wall_time or {}),
    }


def _checks(example: str, gd, gr) -> dict:
    gd_err = float(np.max(np.abs(gd.theta_hat[-1] - gd.theta_true)))
    if example == "circuit":
        kappa = float(gd.settings.get("kappa", PAPER["circuit"]["gd.x2_final"]))
        paper = np.asarray(PAPER["circuit"]["gradient.Theta_hat_final"])
        return {
            "gradient_Theta_hat_vs_paper": _check(float(np.max(np.abs(gr.theta_hat[-1] - paper))), TOL_PAPER_THETA,
                                                  what="max |Theta_hat_final - (1.00, 0.17, 0.25)|"),
            "gradient_Theta_hat_not_Theta": _check(float(np.max(np.abs(gr.theta_hat[-1] - gr.theta_true))), 0.5,
                                                   at_most=False, what="max |Theta_hat_final - Theta| (paper: 1.25)"),
            "gd_theta_hat_vs_truth": _check(gd_err, TOL_GD_THETA, what="max |theta_hat_final - theta|"),
            "gd_x2_vs_kappa": _check(abs(float(gd.x[-1, 1]) - kappa), TOL_GD_X2, what="|x2_final - kappa| (G+D)"),
            "gradient_x2_not_regulated": _check(abs(float(gr.x[-1, 1]) - kappa), 1.0, at_most=False,
                                                what="|x2_final - kappa| (gradient)"),
        }
    return {
        "gd_theta_hat_vs_truth": _check(gd_err, TOL_PH_GD, what="max |theta_hat_final - theta|"),
        "gradient_theta_not_converged": _check(float(np.max(np.abs(gr.theta_used[-1] - gd.theta_true))),
                                               MIN_PH_GRADIENT_ERROR, at_most=False,
                                               what="max |theta_hat_final - theta| (gradient, recovered)"),
    }


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return f"{v:.4g}"


def _table(summary: dict, out: Path) -> str:
    s = _json_safe(summary)
    gd, gr = s["gd"], s["gradient"]
    rows = [
        ("", "G+D (PBEP)", "gradient (standard LRE)"),
        ("estimate, final", _fmt(gd["theta_hat_final"]), _fmt(gr["Theta_hat_final"])),
        ("true value", _fmt(gd["theta_true"]), _fmt(gr["Theta_true"])),
        ("|error| (2-norm)", _fmt(gd["error_final"]), _fmt(gr["error_final"])),
        ("theta used, final", _fmt(gd["theta_used_final"]), _fmt(gr["theta_used_final"])),
        ("x final", _fmt(gd["x_final"]), _fmt(gr["x_final"])),
        ("Delta final", _fmt(gd["delta_final"]), "-"),
        ("status", f"{gd['status']} ({gd['engine']})", f"{gr['status']} ({gr['engine']})"),
        ("wall time [s]", _fmt(s["wall_time_s"].get("gd")), _fmt(s["wall_time_s"].get("gradient"))),
    ]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [f"powerbalance {s['version']}: reproduce {s['example']} (engine {s['engine']}), "
             f"x_star = {_fmt(s['x_star'])}"]
    lines += ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    lines.append("checks:")
    for name, c in s["checks"].items():
        bound = f"<= {c['tol']:g}" if "tol" in c else f"> {c['min']:g}"
        lines.append(f"  [{'ok' if c['ok'] else 'FAIL'}] {c['what']} = {_fmt(c['value'])} {bound}")
    for key, name in (("gd", "G+D"), ("gradient", "gradient")):
        st = s[key].get("stall")
        if st and st["stalled"]:
            lines.append(f"stalled: {name}: {st['message']}")
    lines.append(f"wrote {len(s['figures'])} figures and summary.json to {out} "
                 f"({s['wall_time_s'].get('total', 0.0):.1f} s)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- robustness

def _robustness(args) -> int:
    from .robustness import StudyConfig, markdown, robustness_study

    start = time.perf_counter()
    out = _output_dir(Path("out", f"robustness-{args.example}") if args.out is None else args.out, args.example)
    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    study = robustness_study(args.example, cfg, checkpoint=out / "parts")  # finished parts survive an interruption
    from .plotting import robustness_figures

    figures = robustness_figures(study)
    study["figures"] = [f"{stem}.png" for stem in figures]
    study["version"] = __version__
    study["machine"] = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
                        "cpus": os.cpu_count()}
    study["wall_time_s_total"] = time.perf_counter() - start
    text = json.dumps(_json_safe(study), indent=1, allow_nan=False)
    try:
        for stem, fig in figures.items():
            _write_atomic(out / f"{stem}.png", lambda fh, fig=fig: fig.savefig(fh, format="png", dpi=110))
        _write_atomic(out / "robustness.json", lambda fh: fh.write((text + "\n").encode()))
    except OSError as exc:
        raise UsageError(f"argument --out: cannot write in {str(out)!r}: {exc.strerror or exc}") from None
    print(text if args.json else markdown(study) + f"\nwrote {len(figures)} figures and robustness.json to {out} "
          f"({study['wall_time_s_total']:.0f} s)")
    return 0


# ---------------------------------------------------------------------------- identify

def _columns(text):
    if not text:
        return None
    out = {}
    for item in text.split(","):
        if item.count("=") != 1 or not all(p.strip() for p in item.split("=")):
            raise UsageError(f"argument --columns: expected column_in_log=model_name,..., got {item!r}")
        a, b = (p.strip() for p in item.split("="))
        out[a] = b
    return out


def _identify(args) -> int:
    from .identification import IdentificationError, LogError, ModelMismatchWarning, identify
    from .modelfile import ModelFileError, load_model
    from .symbolic.parse import ExpressionError

    columns = _columns(args.columns)
    try:
        model = load_model(args.model)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ModelMismatchWarning)     # printed below with the other notes
            res = identify(model, args.data, method=args.method, columns=columns, gaps=args.gaps,
                           input_hold=args.input_hold)
    except LogError as exc:
        text = str(exc).replace("pass gaps='keep'", "pass --gaps keep")
        print(f"powerbalance identify: error: {text}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"powerbalance identify: error: {exc}", file=sys.stderr)
        return 2
    except (ModelFileError, ExpressionError, LogError, IdentificationError, ValueError, TypeError) as exc:
        print(f"powerbalance identify: error: {exc}", file=sys.stderr)
        return 2
    if args.out is not None:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            res.save(args.out)
        except OSError as exc:
            raise UsageError(f"argument --out: cannot write in {str(args.out)!r}: {exc.strerror or exc}") from None
    if args.json:
        print(res.to_json())
    else:
        print(res)
        print(f"method: {res.method['why']}")
        for note in res.notes:
            print(f"note: {note}")
    return 0


def _make_log(args) -> int:
    from .examples.rigs import make_log

    suffix = args.out.suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise UsageError(f"argument --out: expected a .csv or .parquet file name, got {str(args.out)!r}")
    if args.snr is not None and not math.isfinite(args.snr):
        raise UsageError(f"argument --snr: expected a finite number of dB, got {args.snr}")
    df = make_log(args.rig, snr_db=args.snr, seed=args.seed, t_final=args.t_final, rate=args.rate)
    if not args.out.parent.is_dir():
        raise UsageError(f"argument --out: directory {str(args.out.parent)!r} does not exist")
    if suffix == ".csv":
        _write_atomic(args.out, lambda fh: df.to_csv(fh, index=False))
    else:
        _write_atomic(args.out, lambda fh: df.to_parquet(fh, index=False))
    print(f"wrote {len(df)} rows of rig {args.rig!r} to {args.out}")
    return 0


# ---------------------------------------------------------------------------- sweep

def _sweep(args) -> int:
    from .sweeps import SpecError, SweepError, SweepSpec, sweep, sweep_figures

    start = time.perf_counter()
    executor = args.executor or ("dask" if args.scheduler else "local")
    if args.scheduler and executor != "dask":
        raise UsageError(f"argument --scheduler: a scheduler is used by --executor dask only, not {executor!r}")
    try:
        spec = SweepSpec.from_toml(args.config)
    except SpecError as exc:
        text = str(exc)
        prefix = "" if text.startswith(repr(str(args.config))) else f"{str(args.config)!r}: "
        print(f"powerbalance sweep: error: {prefix}{text}", file=sys.stderr)
        return 2
    out = Path("out", f"sweep-{args.config.stem}") if args.out is None else args.out
    try:
        ds = sweep(spec, out=out, executor=executor, scheduler=args.scheduler, workers=args.workers,
                   resume=args.resume, progress=not args.json)
    except KeyboardInterrupt:
        print(f"powerbalance sweep: interrupted; the finished runs are kept in {str(out)!r}: run the same command "
              "again to resume", file=sys.stderr)
        return 130
    except SweepError as exc:
        text = str(exc).replace("out: ", "argument --out: ", 1) if str(exc).startswith("out: ") else str(exc)
        text = text.replace("scheduler ", "argument --scheduler: ", 1) if text.startswith("scheduler ") else text
        print(f"powerbalance sweep: error: {text}", file=sys.stderr)
        return 2
    figures = []
    if not args.no_figures:
        try:
            written = sweep_figures(ds, out)
        except OSError as exc:
            raise UsageError(f"argument --out: cannot write in {str(out)!r}: {exc.strerror or exc}") from None
        figures = [str(p.relative_to(out)) for paths in written.values() for p in paths]
    a = ds.attrs
    summary = {"n_runs": a["n_runs"], "n_done": a["n_done"], "n_failed": a["n_failed"],
               "n_converged": a["n_converged"], "n_stalled": int((ds["stalled"] & ds["done"]).sum()),
               "out": str(out), "executor": executor, "key": a["key"], "figures": figures,
               "wall_time_s": time.perf_counter() - start, "version": __version__}
    text = json.dumps(_json_safe(summary), indent=1, allow_nan=False)
    try:
        _write_atomic(out / "summary.json", (text + "\n").encode())
    except OSError as exc:
        raise UsageError(f"argument --out: cannot write in {str(out)!r}: {exc.strerror or exc}") from None
    if args.json:
        print(text)
    else:
        print(f"powerbalance sweep {args.config}: {summary['n_done']}/{summary['n_runs']} runs, "
              f"{summary['n_converged']} converged, {summary['n_failed']} failed, {summary['n_stalled']} stalled "
              f"({executor}, {summary['wall_time_s']:.1f} s); results, summary.json"
              f"{' and ' + str(len(figures)) + ' figure files' if figures else ''} in {out}")
    if summary["n_runs"] and summary["n_failed"] == summary["n_runs"]:
        msg = str(ds["message"].values.ravel()[0]) if "message" in ds else ""
        print(f"powerbalance sweep: error: every run failed{'; the first: ' + msg if msg else ''}", file=sys.stderr)
        return 1
    return 0
