"""Robustness study of the estimators on the paper's examples (issue 4): convergence region and noise.

Two measurements per example (``"circuit"``, §5.2; ``"ph"``, §5.1), for each
estimator by name (``"gd"``, ``"lsd"``, ``"drem"``, ``"ngd"``, ``"gradient"``; and
``"ivlsd"`` when asked for: it is not in the default :class:`StudyConfig`)
with the example's default gains (no per-start tuning):

* **convergence region**: a grid of starts (``theta_hat(0)`` grid and ``x(0)``
  grid, see :data:`GRIDS`); a start *converges* when ``|theta_hat - theta|_1 < tol``
  (default 0.01) holds from some time on until ``t_final`` (default 20 s); its
  *time to 1%* is the first time after which the error stays below ``tol``.
  Reported: the fraction of starts that converge, the median time to 1%, the
  median over the starts where the paper's G+D converges (the target
  comparison), and how often the stall detector fired on a non-converged
  (and on a converged) start. For the gradient scheme the error is that of the
  recovered ``theta`` the controller uses.
* **measurement noise**: :class:`~powerbalance.noise.BandLimitedNoise` on the
  state the regression measures, at several signal-to-noise ratios
  (``sigma_i = RMS(x_i) / 10^(SNR/20)``, ``RMS`` of the noise-free G+D run),
  with two filters (remark P8): ``F1 = 10/(p+10)`` (the paper's) and
  ``F2 = 100/(p+10)^2`` (``pF2`` strictly proper, so the high-pass channels no
  longer pass wide-band noise). Reported: bias (mean of ``theta_hat(t_final) -
  theta`` over seeds) and spread (standard deviation) per component; the same
  noise realisations are used for every estimator. ``StudyConfig.extra["filters"]``
  (a tuple of keys of :data:`FILTERS`) restricts the filters. IV-LS+D
  (``"ivlsd"``) runs on its example's own filter only (``EXAMPLE.ivlsd_lam``:
  circuit ``F2' = 25/(p+5)^2``, ph ``F1``), see :func:`filters_of`.

Engine: ``engine="fast"`` (:mod:`powerbalance.fast`, its default tolerances)
where it supports the estimator and succeeds, else scipy's LSODA at
``StudyConfig.rtol = 1e-7``, ``atol = 1e-10``: integration errors stay below
1e-6 in ``theta_hat``, far under the 1% tolerance, while the library's default
``rtol = 1e-9`` costs up to ~3e5 evaluations on LS+D runs with a barely excited
direction (see :class:`~powerbalance.estimators.LSDEstimator`). Noise runs
always use LSODA at ``noise_rtol``. IV-LS+D has no compiled step: it always runs in
LSODA (:data:`SCIPY_ONLY`).
The grids and the noise rows run through :func:`powerbalance.sweep` (in-process executor;
the runs are :class:`powerbalance.sweeps.runs.ExampleRun`'s): one sweep per estimator over
the starts of a grid, one per (filter, estimator) over the SNRs and seeds; with ``out`` (or
``robustness_study``'s ``checkpoint``) each sweep keeps its finished runs in its own
directory, so an interrupted study resumes without recomputing them.
The driver of the full study is ``benchmarks/bench_robustness.py``; the CLI
runs it with ``powerbalance robustness circuit|ph [--quick]``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .diagnostics import StalledEstimatorWarning
from .examples import EXAMPLES
from .sweeps.runs import time_to_tolerance

__all__ = ["GRIDS", "FILTERS", "ESTIMATOR_NAMES", "DEFAULT_ESTIMATORS", "StudyConfig", "grid_starts",
           "time_to_tolerance", "run_start", "convergence_study", "noise_study", "robustness_study", "markdown",
           "filter_label", "filters_of"]

#: Every estimator the study can run, by name.
ESTIMATOR_NAMES = ("gd", "lsd", "drem", "ngd", "gradient", "ivlsd")
#: What a default :class:`StudyConfig` runs (IV-LS+D, ~15x slower than LS+D per noise-free circuit run,
#: is measured on its own: ``benchmarks/bench_robustness_ivlsd.py``).
DEFAULT_ESTIMATORS = ("gd", "lsd", "drem", "ngd", "gradient")
LABELS = {"gd": "G+D (paper)", "lsd": "LS+D", "drem": "DREM (Kreisselmeier)", "ngd": "normalised G+D",
          "gradient": "gradient, standard LRE", "ivlsd": "IV-LS+D"}
#: Estimators without a compiled engine: always run in scipy's LSODA.
SCIPY_ONLY = ("ivlsd",)
#: Filters of the noise study (remark P8).
FILTERS = {"F1 = 10/(p+10)": 10.0, "F2 = 100/(p+10)^2": ([100.0], [1.0, 20.0, 100.0])}
#: Labels of other filters an estimator may bring (IV-LS+D on the circuit).
OTHER_FILTERS = {"F2' = 25/(p+5)^2": ([25.0], [1.0, 10.0, 25.0])}

#: Per example (owned by the example modules: ``Example.study_grids``, ``x_bound``, ``study_engines``):
#: grids of starts (``theta`` varies theta_hat(0), ``x0`` varies x(0)), the bound on |x| of the scipy runs,
#: the engines tried in order.
GRIDS = {name: module.EXAMPLE.study_grids for name, module in EXAMPLES.items()}
X_BOUND = {name: module.EXAMPLE.x_bound for name, module in EXAMPLES.items()}
ENGINES = {name: module.EXAMPLE.study_engines for name, module in EXAMPLES.items()}


@dataclass
class StudyConfig:
    """Sizes of one study; :meth:`quick` is the 3 x 3 smoke-test version."""

    n: int = 11
    t_final: float = 20.0
    tol: float = 0.01
    estimators: tuple = DEFAULT_ESTIMATORS
    snr_db: tuple = (60.0, 40.0, 20.0)
    seeds: tuple = (1, 2, 3, 4)
    noise_t_final: float = 20.0
    noise_rate: float = 50.0
    noise_rtol: float = 1e-6
    engines: tuple = ("fast", "scipy")
    rtol: float = 1e-7
    atol: float = 1e-10
    crosscheck_gd_scipy: bool = True
    grids: tuple = ("theta", "x0")
    n_points: int = 401
    extra: dict = field(default_factory=dict)

    @classmethod
    def quick(cls):
        return cls(n=3, snr_db=(40.0,), seeds=(1,), noise_t_final=5.0, engines=("scipy",),
                   crosscheck_gd_scipy=False)


def _module(example: str):
    if example not in EXAMPLES:
        raise ValueError(f"example: expected one of {sorted(EXAMPLES)}, got {example!r}")
    return EXAMPLES[example]


def filter_label(lam) -> str:
    """The label of a filter of :data:`FILTERS` or :data:`OTHER_FILTERS`; ``repr`` of any other."""
    for label, value in {**FILTERS, **OTHER_FILTERS}.items():
        if value == lam:
            return label
    return repr(lam)


def filters_of(module, name: str, cfg: StudyConfig) -> dict:
    """The filters (label -> filter) the noise study runs estimator ``name`` with on one example.

    IV-LS+D: its example's own filter (``EXAMPLE.filter_of("ivlsd")``); the others:
    :data:`FILTERS`, restricted to ``cfg.extra["filters"]`` when given.
    """
    if name == "ivlsd":
        lam = module.EXAMPLE.filter_of("ivlsd")
        return {filter_label(lam): lam}
    keep = cfg.extra.get("filters")
    return {k: v for k, v in FILTERS.items() if keep is None or k in keep}


def grid_starts(example: str, grid: str, n: int) -> list[dict]:
    """The starts of one grid: dicts with ``x0`` and/or ``theta0`` (and the grid coordinates ``at``)."""
    ex = EXAMPLES[example].EXAMPLE
    axes = ex.study_grids[grid]["axes"]
    A, B = (np.round(np.linspace(ax[1], ax[2], n, endpoint=ax[3] if len(ax) > 3 else True), 12) for ax in axes)
    starts = []
    for b in B:
        for a in A:
            start = ex.study_start(grid, float(a), float(b))
            if start is None:
                continue
            starts.append(dict(start, at=(float(a), float(b))))
    return starts


def _engine(example: str, name: str, cfg: StudyConfig, engines=None) -> str:
    """The sweep's ``engine`` for the engines tried in order (default ``cfg.engines`` the example allows)."""
    if engines is None:
        engines = tuple(e for e in cfg.engines if e in ENGINES[example])
        if name in SCIPY_ONLY:
            engines = ("scipy",)
    engines = tuple(engines)
    if engines == ("fast", "scipy"):
        return "auto"                     # the compiled engine where it runs the estimator, LSODA otherwise
    if len(engines) == 1 and engines[0] in ("fast", "scipy"):
        return engines[0]
    raise ValueError(f"engines: expected ('fast', 'scipy'), ('fast',) or ('scipy',), got {engines!r}")


def _start_axes(starts: list) -> tuple[dict, dict]:
    """Axes (values, one per key of the starts) and the zip that pairs them: one sweep dimension over the starts."""
    keys = [k for k in starts[0] if k != "at"]
    axes = {k: {"values": [np.atleast_1d(np.asarray(s[k], dtype=float)).tolist() for s in starts]} for k in keys}
    return axes, ({"start": keys} if len(keys) > 1 else {})


def _grid_spec(example, name, starts, cfg, engine, label, **options) -> dict:
    axes, zips = _start_axes(starts)
    return dict(example=example, estimator=name, t_final=cfg.t_final, tol=cfg.tol, engine=engine,
                n_points=cfg.n_points, rtol=options.pop("rtol", cfg.rtol), atol=options.pop("atol", cfg.atol),
                axes=axes, zip=zips, params=options, name=label)


def _store(out, legacy_file):
    """Where a study keeps its sweeps: ``out``, or the directory at the path of the former JSON file.

    (A JSON file of the former format found there is left alone: the sweeps go to ``<path>.sweeps``.)
    """
    if out is not None:
        return Path(out)
    if legacy_file is not None:
        p = Path(legacy_file)
        return p.with_name(p.name + ".sweeps") if p.is_file() else p
    return None


def _sweep(spec: dict, store, label: str):
    """Run one study sweep in this process (kept in ``store/<label>-<key>`` when ``store`` is given)."""
    from .sweeps import SweepSpec, sweep

    spec = SweepSpec.from_dict(spec)
    out = None if store is None else Path(store) / f"{label.replace(' ', '_')}-{spec.key[:12]}"
    return sweep(spec, out=out, executor="local", progress=False)


def _outcomes(ds) -> list[dict]:
    """The outcomes of every point of a sweep, in point order."""
    names = [v for v in ds.data_vars if v != "done"]
    dims = list(ds.sizes)
    cols = {v: ds[v].transpose(*dims).values.ravel() for v in names}
    n = len(next(iter(cols.values())))
    return [{v: cols[v][k].item() if hasattr(cols[v][k], "item") else cols[v][k] for v in names} for k in range(n)]


def _finite_or_inf(v) -> float:
    return float(v) if v is not None and np.isfinite(v) else float("inf")


def _record(start: dict, o: dict, engine: str) -> dict:
    """One run of the study from the sweep's outcomes (the format of ``runs``: ``t1``, ``err_final`` 1-norm, ...)."""
    from .sweeps import STATUS_RAISED

    out = dict(start={k: (np.asarray(v).tolist() if k != "at" else v) for k, v in start.items()})
    out.update(engine=o["engine"] or ("fast" if engine == "fast" else "scipy"), status=int(o["status"]),
               message=o["message"])
    if o["status"] == STATUS_RAISED:
        out.update(t1=float("inf"), err_final=float("inf"), stalled=None, wall=float(o["wall_s"]))
        return out
    delta = o["delta_final"]
    out.update(x_max=float(o["max_abs_x"]), t1=_finite_or_inf(o["t_tol"]), err_final=_finite_or_inf(o["l1_error"]),
               stalled=bool(o["stalled"]), delta_final=None if not np.isfinite(delta) else float(delta),
               wall=float(o["wall_s"]), nfev=int(o["nfev"]))
    return out


def run_start(module, name: str, start: dict, cfg: StudyConfig, engines=None, **options) -> dict:
    """One closed-loop run from one start; the outcome as a dict (never raises on an integration failure).

    The run is the sweep's (:class:`powerbalance.sweeps.runs.ExampleRun`) of one point;
    ``engines`` the engines tried in order (default ``cfg.engines`` the example allows);
    ``options``: ``rtol``, ``atol`` of the scipy engine (default ``cfg``'s), other arguments of the run.
    """
    from .sweeps import SweepSpec
    from .sweeps.runs import make_runner, run_point

    example = module.EXAMPLE.name
    engine = _engine(example, name, cfg, engines)
    spec = SweepSpec.from_dict(_grid_spec(example, name, [start], cfg, engine, "", **options))
    return _record(start, run_point(make_runner(spec), 0, spec.point(0)), engine)


def _summary(runs, gd_ok=None) -> dict:
    t1 = np.array([r["t1"] for r in runs])
    ok = np.isfinite(t1)
    stalled = np.array([bool(r.get("stalled")) for r in runs])
    s = dict(n=len(runs), converged=int(ok.sum()), fraction=float(ok.mean()) if runs else float("nan"),
             median_t1=float(np.median(t1[ok])) if ok.any() else None,
             stall_flag_on_failures=int((stalled & ~ok).sum()), failures=int((~ok).sum()),
             stall_flag_on_converged=int((stalled & ok).sum()),
             engines=sorted({r["engine"] for r in runs}), wall_s=float(sum(r["wall"] for r in runs)))
    if gd_ok is not None:
        both = gd_ok & ok
        s["median_t1_on_gd_converged"] = float(np.median(t1[gd_ok & ok])) if both.any() else None
        s["converged_on_gd_converged"] = int(both.sum())
    return s


def convergence_study(example: str, grid: str, cfg: StudyConfig | None = None, progress=None,
                      runs_file=None, *, out=None) -> dict:
    """Run every estimator from every start of one grid; return runs and summaries.

    Each estimator's starts are one :func:`powerbalance.sweep` (in this process; one
    dimension over the starts). ``out``: a directory where the sweeps are kept (one
    sweep directory per estimator and configuration): every finished run is committed
    atomically and read back on a re-run, so an interrupted grid resumes where it
    stopped. ``runs_file``: the former name of ``out`` (the runs were a JSON file; now the
    sweeps' directory is at that path).
    """
    cfg = StudyConfig() if cfg is None else cfg
    module = _module(example)
    starts = grid_starts(example, grid, cfg.n)
    store = _store(out, runs_file)
    runs = {}
    names = [n for n in cfg.estimators if n != "gradient" or module.EXAMPLE.standard_lre is not None]
    plan = [(name, name, _engine(example, name, cfg)) for name in names]
    for name, label, engine in plan:
        ds = _sweep(_grid_spec(example, name, starts, cfg, engine, f"{example}/{grid}/{label}"), store, label)
        runs[label] = [_record(st, o, engine) for st, o in zip(starts, _outcomes(ds))]
        if progress:
            progress(f"{example}/{grid}/{label}: {len(starts)}/{len(starts)}")
    if cfg.crosscheck_gd_scipy and "gd" in names and "scipy" in cfg.engines and runs["gd"] and \
            not runs["gd"][0]["engine"].startswith("scipy"):
        label = "gd (scipy LSODA)"
        ds = _sweep(_grid_spec(example, "gd", starts, cfg, "scipy", f"{example}/{grid}/{label}"), store, "gd-scipy")
        runs[label] = [_record(st, o, "scipy") for st, o in zip(starts, _outcomes(ds))]
        if progress:
            progress(f"{example}/{grid}/gd-scipy: {len(starts)}/{len(starts)}")
    gd_ok = np.isfinite([r["t1"] for r in runs["gd"]]) if "gd" in runs else None
    summary = {name: _summary(rs, gd_ok) for name, rs in runs.items()}
    if gd_ok is not None and summary["gd"]["median_t1"]:
        ref = summary["gd"]["median_t1"]
        for s in summary.values():
            m = s.get("median_t1_on_gd_converged")
            s["speedup_vs_gd"] = None if m is None or m <= 0 else ref / m
    return dict(example=example, grid=grid, what=GRIDS[example][grid]["what"].replace("n x n", f"{cfg.n} x {cfg.n}")
                .replace("n values", f"{cfg.n} values").replace("x n directions", f"x {cfg.n} directions"),
                axes=GRIDS[example][grid]["axes"], n=cfg.n, tol=cfg.tol, t_final=cfg.t_final,
                starts=[s["at"] for s in starts], runs=runs, summary=summary)


def noise_study(example: str, cfg: StudyConfig | None = None, progress=None, rows_file=None, *, out=None) -> dict:
    """Bias and spread of the final estimate under measurement noise, per estimator, filter and SNR.

    Runs stop (and count as failed) when ``|x|`` exceeds the example's bound: noise
    can make a certainty-equivalent loop unstable. Each (filter, estimator) is one
    :func:`powerbalance.sweep` over the SNRs and the seeds, with the noise scale of the
    noise-free G+D run (LSODA at the library defaults: ``noise_rms``). ``out``: a directory where the sweeps are
    kept (every finished run committed, read back on a re-run); ``rows_file``: the former
    name of ``out`` (the rows were a JSON file; now the sweeps' directory is at that path).
    """
    from .sweeps import STATUS_RAISED

    cfg = StudyConfig() if cfg is None else cfg
    module = _module(example)
    store = _store(out, rows_file)
    theta = module.EXAMPLE.theta
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        ref = module.simulate("gd", engine="scipy", t_final=cfg.noise_t_final, n_points=cfg.n_points)
    rms = np.sqrt(np.mean(ref.x ** 2, axis=0))
    names = [n for n in cfg.estimators if n != "gradient" or module.EXAMPLE.standard_lre is not None]
    per_name = {name: filters_of(module, name, cfg) for name in names}
    filters = {}
    for fs in per_name.values():
        filters.update(fs)
    filters = {k: filters[k] for k in [*FILTERS, *sorted(set(filters) - set(FILTERS))] if k in filters}
    done = {}
    for k, (fname, filt) in enumerate(filters.items()):
        for name in names:
            if fname not in per_name[name]:
                continue
            spec = dict(example=example, estimator=name, t_final=cfg.noise_t_final, engine="scipy",
                        n_points=cfg.n_points, rtol=cfg.noise_rtol, atol=cfg.noise_rtol * 1e-2,
                        noise_rate=cfg.noise_rate, noise_rms=rms.tolist(), params={"lam": filt},
                        axes={"snr_db": [float(v) for v in cfg.snr_db], "noise_seed": [int(v) for v in cfg.seeds]},
                        name=f"{example}/noise/{fname}/{name}")
            ds = _sweep(spec, store, f"F{k + 1}-{name}")
            outs = _outcomes(ds)
            for i, snr in enumerate(cfg.snr_db):
                done[(fname, float(snr), name)] = outs[i * len(cfg.seeds):(i + 1) * len(cfg.seeds)]
            if progress:
                progress(f"{example}/noise/{fname}/{name}: {len(outs)} runs")
    rows = []
    for fname in filters:
        for snr in cfg.snr_db:
            sigma = rms / 10 ** (snr / 20)
            for name in names:
                if fname not in per_name[name]:
                    continue
                finals, fails, seeds_ok, walls = [], 0, [], []
                for seed, o in zip(cfg.seeds, done[(fname, float(snr), name)]):
                    walls.append(o["wall_s"])
                    if o["status"] < 0 or o["status"] == STATUS_RAISED or not np.isfinite(o["l1_error"]):
                        fails += 1
                        continue
                    finals.append([o[f"error_{i}"] for i in range(theta.size)])
                    seeds_ok.append(seed)
                F = np.array(finals)
                rows.append(dict(filter=fname, snr_db=float(snr), sigma=sigma.tolist(), estimator=name,
                                 n=len(finals), failed=fails,
                                 bias=F.mean(axis=0).tolist() if len(F) else None,
                                 sd=F.std(axis=0, ddof=1).tolist() if len(F) > 1 else None,
                                 median_abs_error=float(np.median(np.abs(F).sum(axis=1))) if len(F) else None,
                                 worst_abs_error=np.abs(F).max(axis=0).tolist() if len(F) else None,
                                 errors=F.tolist(), seeds=seeds_ok,
                                 wall_s=float(sum(walls))))
    return dict(example=example, rms=rms.tolist(), t_final=cfg.noise_t_final, rate=cfg.noise_rate,
                seeds=list(cfg.seeds), filters=list(filters), rows=rows)


def robustness_study(example: str, cfg: StudyConfig | None = None, progress=None, checkpoint=None) -> dict:
    """Both studies of one example.

    ``checkpoint``: a directory where the studies' sweeps are kept
    (``<example>_<grid>/`` and ``<example>_noise/``, one sweep directory per estimator):
    every finished run is committed atomically, and the same call after an interruption
    (even ``kill -9``) computes only the runs not yet there.
    """
    cfg = StudyConfig() if cfg is None else cfg
    t0 = time.perf_counter()
    where = (lambda part: None) if checkpoint is None else (lambda part: Path(checkpoint) / f"{example}_{part}")
    grids = {g: convergence_study(example, g, cfg, progress, out=where(g)) for g in cfg.grids}
    noise = noise_study(example, cfg, progress, out=where("noise")) if cfg.snr_db else None
    module = _module(example)
    return dict(example=example, default_estimator=module.EXAMPLE.default_estimator,
                settings={n: _settings(module, n) for n in cfg.estimators},
                grids=grids, noise=noise, wall_s=time.perf_counter() - t0,
                config=dict(n=cfg.n, t_final=cfg.t_final, tol=cfg.tol, rtol=cfg.rtol, atol=cfg.atol, snr_db=list(cfg.snr_db), seeds=list(cfg.seeds),
                            noise_t_final=cfg.noise_t_final, noise_rate=cfg.noise_rate, engines=list(cfg.engines)))


def _settings(module, name):
    ex = module.EXAMPLE
    if name == "gradient":
        return None if ex.gradient is None else {k: np.asarray(v).tolist() for k, v in ex.gradient.items()}
    return {k: (repr(v) if k == "projection" else np.asarray(v).tolist()) for k, v in ex.settings_of(name).items()}


# ----------------------------------------------------------------------------- report


def _f(v, fmt="{:.3g}"):
    if v is None:
        return "-"
    if isinstance(v, float) and not np.isfinite(v):
        return "inf"
    return fmt.format(v)


def markdown(study: dict) -> str:
    """Markdown tables of one :func:`robustness_study`."""
    lines = []
    ex = study["example"]
    for g, res in study["grids"].items():
        lines += [f"**{ex}, {g} grid** ({res['what']}; converged: |theta_hat - theta|_1 < {res['tol']:g} from some "
                  f"t <= {res['t_final']:g} s on):", "",
                  "| estimator | converged | median time to 1% [s] | median on G+D's converged starts [s] "
                  "| G+D median / this | stall flag on failures | stall flag on converged | engine |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, s in res["summary"].items():
            lines.append(f"| {LABELS.get(name, name)} | {s['converged']}/{s['n']} ({100 * s['fraction']:.0f}%) | "
                         f"{_f(s['median_t1'])} | {_f(s.get('median_t1_on_gd_converged'))} "
                         f"({s.get('converged_on_gd_converged', '-')}) | {_f(s.get('speedup_vs_gd'), '{:.2g}x')} | "
                         f"{s['stall_flag_on_failures']}/{s['failures']} | {s['stall_flag_on_converged']}/"
                         f"{s['converged']} | {', '.join(s['engines'])} |")
        lines.append("")
    nz = study.get("noise")
    if nz:
        lines += [f"**{ex}, measurement noise** (band-limited white noise at {nz['rate']:g} Hz on the regression's "
                  f"x, sigma_i = RMS(x_i)/10^(SNR/20) with RMS = {_vec(nz['rms'])}; theta_hat({nz['t_final']:g} s) "
                  f"over seeds {nz['seeds']}; bias = mean error, sd = standard deviation, per component):", "",
                  "| filter | SNR [dB] | estimator | bias | sd | median abs error (1-norm) | failed runs |",
                  "|---|---|---|---|---|---|---|"]
        for r in nz["rows"]:
            lines.append(f"| {r['filter']} | {r['snr_db']:g} | {LABELS.get(r['estimator'], r['estimator'])} | "
                         f"{_vec(r['bias'])} | {_vec(r['sd'])} | {_f(r['median_abs_error'])} | {r['failed']}/"
                         f"{r['n'] + r['failed']} |")
        if nz.get("missing"):
            lines.append(f"Not run (study stopped before them): {', '.join(nz['missing'])}.")
        lines.append("")
    return "\n".join(lines)


def _vec(v):
    if v is None:
        return "-"
    return "(" + ", ".join(f"{x:.2g}" for x in v) + ")"
