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
The driver of the full study is ``benchmarks/bench_robustness.py``; the CLI
runs it with ``powerbalance robustness circuit|ph [--quick]``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .diagnostics import StalledEstimatorWarning
from .examples import EXAMPLES
from .noise import BandLimitedNoise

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


def time_to_tolerance(t, err, tol) -> float:
    """First time after which ``err <= tol`` holds until the end (inf if ``err[-1] > tol``)."""
    bad = np.nonzero(~(np.asarray(err) < tol))[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == len(err) - 1:
        return float("inf")
    return float(t[bad[-1] + 1])


def _theta0_for(module, name, start):
    th0 = start.get("theta0")
    if th0 is None or name != "gradient":
        return th0
    th = np.array(th0, dtype=float)
    if module.EXAMPLE.gradient_theta1_floor is not None:
        th[0] = max(th[0], module.EXAMPLE.gradient_theta1_floor)
    return np.asarray(module.EXAMPLE.C(th), dtype=float)


def _error(result, theta):
    est = result.theta_used if result.theta_used.shape[1] == theta.size else result.theta_hat
    return np.abs(est - theta).sum(axis=1)


def run_start(module, name: str, start: dict, cfg: StudyConfig, engines=None, **options) -> dict:
    """One closed-loop run from one start; the outcome as a dict (never raises on an integration failure).

    ``options`` (e.g. ``rtol``, ``atol``) go to the scipy engine.
    """
    theta = module.EXAMPLE.theta
    out = dict(start={k: (np.asarray(v).tolist() if k != "at" else v) for k, v in start.items()})
    kw = dict(t_final=cfg.t_final, n_points=cfg.n_points, x0=start.get("x0"), theta0=_theta0_for(module, name, start))
    bound = X_BOUND[module.EXAMPLE.name]
    if engines is None:
        engines = tuple(e for e in cfg.engines if e in ENGINES[module.EXAMPLE.name])
        if name in SCIPY_ONLY:
            engines = ("scipy",)
    for engine in engines:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", StalledEstimatorWarning)
                r = module.simulate(name, engine=engine, **kw,
                                    **(dict(x_bound=bound, **options) if engine == "scipy" else {}))
        except (TypeError, ValueError) as exc:   # FastCompileError or a refused option: try the next engine
            if engine != "scipy":
                continue
            if isinstance(exc, TypeError):
                raise
            out.update(engine=engine, status=-99, message=f"{type(exc).__name__}: {exc}", t1=float("inf"),
                       err_final=float("inf"), stalled=None, wall=time.perf_counter() - t0)
            return out
        except (FloatingPointError, ArithmeticError) as exc:
            out.update(engine=engine, status=-99, message=f"{type(exc).__name__}: {exc}", t1=float("inf"),
                       err_final=float("inf"), stalled=None, wall=time.perf_counter() - t0)
            return out
        if r.status < 0 and engine != "scipy":
            continue
        err = _error(r, theta)
        complete = r.t[-1] >= cfg.t_final * (1 - 1e-9)
        out.update(engine=r.engine, status=int(r.status), message=r.message, x_max=float(np.abs(r.x).max()),
                   t1=time_to_tolerance(r.t, err, cfg.tol) if complete else float("inf"),
                   err_final=float(err[-1]) if complete else float("inf"),
                   stalled=None if r.stall is None else bool(r.stall.stalled),
                   delta_final=None if r.delta is None else float(r.delta[-1]),
                   wall=time.perf_counter() - t0, nfev=int(r.nfev))
        return out
    raise RuntimeError(f"no engine among {engines} could run {name!r}")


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
                      runs_file=None) -> dict:
    """Run every estimator from every start of one grid; return runs and summaries.

    ``runs_file``: a JSON file where each finished run is kept (atomically, keyed by
    estimator and start) and from which it is read back on a re-run with the same
    configuration, so an interrupted grid resumes where it stopped.
    """
    cfg = StudyConfig() if cfg is None else cfg
    module = _module(example)
    starts = grid_starts(example, grid, cfg.n)
    done = {k: _inf_back(v) for k, v in _load_rows(runs_file, cfg).items()}
    runs = {}
    names = [n for n in cfg.estimators if n != "gradient" or module.EXAMPLE.standard_lre is not None]
    for name in names:
        runs[name] = []
        for k, start in enumerate(starts):
            key = f"{example}|{grid}|{name}|{k}"
            if key not in done:
                done[key] = run_start(module, name, start, cfg, rtol=cfg.rtol, atol=cfg.atol)
                _save_rows(runs_file, cfg, done)
            runs[name].append(done[key])
            if progress:
                progress(f"{example}/{grid}/{name}: {k + 1}/{len(starts)}")
    if cfg.crosscheck_gd_scipy and "gd" in names and "scipy" in cfg.engines and runs["gd"] and \
            not runs["gd"][0]["engine"].startswith("scipy"):
        label = "gd (scipy LSODA)"
        runs[label] = []
        for k, start in enumerate(starts):
            runs[label].append(run_start(module, "gd", start, cfg, engines=("scipy",), rtol=cfg.rtol, atol=cfg.atol))
            if progress:
                progress(f"{example}/{grid}/gd-scipy: {k + 1}/{len(starts)}")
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


def noise_study(example: str, cfg: StudyConfig | None = None, progress=None, rows_file=None) -> dict:
    """Bias and spread of the final estimate under measurement noise, per estimator, filter and SNR.

    Runs stop (and count as failed) when ``|x|`` exceeds the example's bound: noise
    can make a certainty-equivalent loop unstable. ``rows_file``: a JSON file where
    each finished row is kept (atomically) and from which it is read back on a re-run.
    """
    cfg = StudyConfig() if cfg is None else cfg
    module = _module(example)
    done = _load_rows(rows_file, cfg)
    theta = module.EXAMPLE.theta
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        ref = module.simulate("gd", t_final=cfg.noise_t_final, n_points=cfg.n_points)
    rms = np.sqrt(np.mean(ref.x ** 2, axis=0))
    names = [n for n in cfg.estimators if n != "gradient" or module.EXAMPLE.standard_lre is not None]
    per_name = {name: filters_of(module, name, cfg) for name in names}
    filters = {}
    for fs in per_name.values():
        filters.update(fs)
    filters = {k: filters[k] for k in [*FILTERS, *sorted(set(filters) - set(FILTERS))] if k in filters}
    rows = []
    for fname, filt in filters.items():
        for snr in cfg.snr_db:
            sigma = rms / 10 ** (snr / 20)
            for name in names:
                if fname not in per_name[name]:
                    continue
                key = f"{fname}|{snr:g}|{name}"
                if key in done:
                    rows.append(done[key])
                    continue
                finals, walls, fails, seeds_ok = [], [], 0, []
                for seed in cfg.seeds:
                    noise = BandLimitedNoise(sigma, t_final=cfg.noise_t_final, rate=cfg.noise_rate, seed=seed)
                    t0 = time.perf_counter()
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", StalledEstimatorWarning)
                            r = module.simulate(name, t_final=cfg.noise_t_final, n_points=cfg.n_points, lam=filt,
                                                measurement_noise=noise, rtol=cfg.noise_rtol,
                                                atol=cfg.noise_rtol * 1e-2, x_bound=X_BOUND[example])
                        ok = r.status >= 0 and r.t[-1] >= cfg.noise_t_final * (1 - 1e-9)
                    except (ValueError, FloatingPointError, ArithmeticError):
                        ok = False
                    walls.append(time.perf_counter() - t0)
                    if not ok:
                        fails += 1
                        continue
                    est = r.theta_used if r.theta_used.shape[1] == theta.size else r.theta_hat
                    finals.append(est[-1] - theta)
                    seeds_ok.append(seed)
                    if progress:
                        progress(f"{example}/noise/{fname}/{snr:g} dB/{name}: seed {seed}")
                F = np.array(finals)
                rows.append(dict(filter=fname, snr_db=float(snr), sigma=sigma.tolist(), estimator=name,
                                 n=len(finals), failed=fails,
                                 bias=F.mean(axis=0).tolist() if len(F) else None,
                                 sd=F.std(axis=0, ddof=1).tolist() if len(F) > 1 else None,
                                 median_abs_error=float(np.median(np.abs(F).sum(axis=1))) if len(F) else None,
                                 worst_abs_error=np.abs(F).max(axis=0).tolist() if len(F) else None,
                                 errors=F.tolist(), seeds=seeds_ok,
                                 wall_s=float(sum(walls))))
                done[key] = rows[-1]
                _save_rows(rows_file, cfg, done)
    return dict(example=example, rms=rms.tolist(), t_final=cfg.noise_t_final, rate=cfg.noise_rate,
                seeds=list(cfg.seeds), filters=list(filters), rows=rows)


def robustness_study(example: str, cfg: StudyConfig | None = None, progress=None, checkpoint=None) -> dict:
    """Both studies of one example.

    ``checkpoint``: a directory; each part (one grid, the noise study) is written
    there as JSON when done and read back instead of recomputed on the next call
    with the same configuration.
    """
    cfg = StudyConfig() if cfg is None else cfg
    t0 = time.perf_counter()
    grids = {g: _checkpointed(checkpoint, f"{example}_{g}", cfg, lambda g=g: convergence_study(
        example, g, cfg, progress, None if checkpoint is None else f"{checkpoint}/{example}_{g}_runs.json"))
        for g in cfg.grids}
    rows_file = None if checkpoint is None else f"{checkpoint}/{example}_noise_rows.json"
    noise = _checkpointed(checkpoint, f"{example}_noise", cfg,
                          lambda: noise_study(example, cfg, progress, rows_file)) if cfg.snr_db else None
    module = _module(example)
    return dict(example=example, default_estimator=module.EXAMPLE.default_estimator,
                settings={n: _settings(module, n) for n in cfg.estimators},
                grids=grids, noise=noise, wall_s=time.perf_counter() - t0,
                config=dict(n=cfg.n, t_final=cfg.t_final, tol=cfg.tol, rtol=cfg.rtol, atol=cfg.atol, snr_db=list(cfg.snr_db), seeds=list(cfg.seeds),
                            noise_t_final=cfg.noise_t_final, noise_rate=cfg.noise_rate, engines=list(cfg.engines)))


def _inf_back(run: dict) -> dict:
    """A run read back from JSON: the infinite ``t1`` / ``err_final`` that JSON stores as null are inf again."""
    return {k: (float("inf") if v is None and k in ("t1", "err_final") else v) for k, v in run.items()}


def _load_rows(rows_file, cfg) -> dict:
    """Finished rows of an interrupted part; a corrupt or partial file is reported and recomputed (:mod:`.io`)."""
    from .io import read_checkpoint

    if rows_file is None:
        return {}
    return read_checkpoint(rows_file, repr(cfg)) or {}


def _save_rows(rows_file, cfg, done) -> None:
    if rows_file is not None:
        from .io import write_checkpoint

        write_checkpoint(rows_file, repr(cfg), done)


def _checkpointed(directory, stem, cfg, compute):
    if directory is None:
        return compute()
    from pathlib import Path

    from .io import read_checkpoint, write_checkpoint

    path = Path(directory) / f"{stem}.json"
    part = read_checkpoint(path, repr(cfg))
    if part is None:
        part = compute()
        write_checkpoint(path, repr(cfg), part)
    return part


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
