"""Robustness of the estimators (issue 4): convergence region and measurement noise on §5.1 and §5.2.

For each example, every estimator (G+D of the paper, LS+D, DREM, normalised G+D,
gradient on the standard LRE) with the example's default gains, no per-start
tuning (see :mod:`powerbalance.robustness` for the definitions):

* convergence region over a grid of ``theta_hat(0)`` and a grid of ``x(0)``: the
  fraction of starts with ``|theta_hat - theta|_1 < 0.01`` from some ``t <= 20 s``
  on, the median time to 1 %, the median over the starts where G+D converges,
  and how often the stall detector fired;
* measurement noise at several SNRs with two filters (remark P8): bias and
  spread of ``theta_hat(t_final)`` over seeds; a figure.

Run (one process at a time; about 1-2 h for the circuit, 15 min for ph on one core)::

    python benchmarks/bench_robustness.py circuit [--out benchmarks/results/robustness] [--quick]
    python benchmarks/bench_robustness.py ph
    python benchmarks/bench_robustness.py --report --markdown BENCHMARKS.md

``--report`` reads the JSON files written by the runs and replaces (or appends)
the section "## Robustness (issue 4)" of the Markdown file, leaving the rest of
the file as it is.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from powerbalance.cli import _json_safe, _write_atomic
from powerbalance.robustness import StudyConfig, markdown, robustness_study

TITLE = "## Robustness (issue 4)"
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "robustness"


def run(example: str, out: Path, quick: bool) -> dict:
    from powerbalance.plotting import robustness_figures

    cfg = StudyConfig.quick() if quick else StudyConfig()
    (out / example).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(msg):
        now = time.perf_counter()
        if now - last[0] > 30:
            print(f"[{now - t0:7.0f} s] {msg}", file=sys.stderr, flush=True)
            last[0] = now

    study = robustness_study(example, cfg, progress=progress, checkpoint=out / example / "parts")
    study["machine"] = dict(python=platform.python_version(), machine=platform.machine(), numpy=np.__version__)
    d = out / example
    figs = robustness_figures(study)
    for stem, fig in figs.items():
        fig.savefig(d / f"{stem}.png", dpi=110)
    study["figures"] = [f"{stem}.png" for stem in figs]
    text = json.dumps(_json_safe(study), indent=1, allow_nan=False) + "\n"
    _write_atomic(d / "robustness.json", lambda fh: fh.write(text.encode()))
    print(markdown(study))
    print(f"wrote {d} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return study


def replace_section(path: Path, body: str) -> None:
    """Replace the section TITLE (up to the next '## ' heading or the end) of ``path``, or append it."""
    text = path.read_text() if path.exists() else ""
    section = f"{TITLE}\n\n{body.strip()}\n"
    if TITLE in text:
        head, rest = text.split(TITLE, 1)
        nxt = rest.find("\n## ")
        tail = "" if nxt < 0 else rest[nxt + 1:]
        text = head + section + ("\n" + tail if tail else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("example", nargs="?", choices=("circuit", "ph"))
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report", action="store_true", help="print the tables of the JSON files in --out")
    parser.add_argument("--markdown", type=Path, default=None, help="with --report: write the section into this file")
    parser.add_argument("--preamble", type=Path, default=None, help="with --report: text placed before the tables")
    args = parser.parse_args(argv)
    if args.report:
        parts = [args.preamble.read_text().strip()] if args.preamble else []
        for ex in ("circuit", "ph"):
            f = args.out / ex / "robustness.json"
            if f.exists():
                parts.append(markdown(json.loads(f.read_text())))
        body = "\n\n".join(parts)
        if args.markdown:
            replace_section(args.markdown, body)
        else:
            print(body)
        return 0
    if args.example is None:
        parser.error("example: expected circuit or ph (or --report)")
    run(args.example, args.out, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
