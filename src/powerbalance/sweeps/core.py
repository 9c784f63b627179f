"""``sweep``: run every point of a specification on an executor, commit as runs finish, return the Dataset."""

from __future__ import annotations

import sys
import time

from .executors import EXECUTORS, SchedulerError, execute
from .runs import make_runner, noise_rms
from .spec import SweepSpec, as_spec
from .storage import SweepError, SweepStore, dataset_attrs, to_dataset

__all__ = ["sweep"]

#: A fragment is committed when this many seconds have passed since the last one (or at the end).
COMMIT_EVERY = 0.25
#: ... or when this many runs are waiting.
COMMIT_MAX = 512


def _needs_noise(spec: SweepSpec) -> bool:
    if spec.example is None and spec.model is None:
        return False
    if "snr_db" in spec.axes:
        return True
    return spec.snr_db is not None and spec.snr_db != float("inf")


def _check_options(executor, scheduler, workers, chunk):
    if executor not in EXECUTORS:
        raise SweepError(f"executor: expected one of {EXECUTORS}, got {executor!r}")
    if scheduler is not None:
        if executor != "dask":
            raise SweepError(f"scheduler: a scheduler address is used by executor='dask' only (executor={executor!r})")
        if not isinstance(scheduler, str) or not scheduler:
            raise SweepError(f"scheduler: expected an address such as 'tcp://host:8786', got {scheduler!r}")
    for name, v in (("workers", workers), ("chunk", chunk)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise SweepError(f"{name}: expected a positive integer, got {v!r}")


def sweep(spec, *, out=None, executor: str = "local", scheduler: str | None = None, workers: int | None = None,
          resume: bool = True, progress: bool = True, chunk: int | None = None, info=None,
          commit_every: float = COMMIT_EVERY):
    """Run a study: every point of ``spec`` through its run function; the outcomes as an xarray Dataset.

    Parameters
    ----------
    spec : SweepSpec, dict or path of a TOML file
        What to run and what varies (:mod:`powerbalance.sweep.spec`).
    out : directory, optional
        Where the sweep is kept (:mod:`powerbalance.sweep.storage`): every finished run is
        committed there within a fraction of a second, so an interrupted sweep (even by
        ``kill -9``) loses at most the runs in flight; rerun the same call to finish it.
        Without ``out`` nothing is written.
    executor : {"local", "processes", "dask"}
        In this process, a local process pool, or dask.distributed
        (:mod:`powerbalance.sweep.executors`). The outcomes are the same, bit for bit,
        whichever runs them (except ``wall_s``).
    scheduler : str, optional
        ``executor="dask"``: the address of a running scheduler (default: a new ``LocalCluster``).
    workers : int, optional
        Processes of the pool or of the LocalCluster (default: the number of CPUs).
    resume : bool, default True
        Keep the runs already in ``out`` (False: discard them and start over).
    progress : bool, default True
        A progress bar with ETA (tqdm, on stderr); the Dask dashboard link.
    chunk : int, optional
        Points per task sent to a worker (default chosen from the number of runs and workers).
    info : callable, optional
        Receives one-line notes (default: printed on stderr when ``progress``).
    commit_every : float, default 0.25
        Seconds between two commits to ``out`` (0: every run its own fragment).

    Returns
    -------
    xarray.Dataset
        One dimension per axis (a vector grid: one per component), coordinates the axis
        values, data variables the outcomes of :data:`powerbalance.sweep.runs.OUTCOMES`
        (and those a run function returns) and ``done``; ``attrs`` hold ``n_runs``, ``n_done``,
        ``n_failed``, ``n_converged``, the spec (JSON) and its key.

    Raises
    ------
    SpecError
        A bad specification (unknown axis, zipped axes of different lengths, ...).
    SweepError
        A bad option, an output directory that cannot be written or holds something else,
        a Dask scheduler that does not answer.
    """
    spec = as_spec(spec)
    _check_options(executor, scheduler, workers, chunk)
    bar = None
    if info is None:
        def info(text):
            if not progress:
                return
            if bar is not None:
                bar.write(text, file=sys.stderr)        # above the bar, which stays in place
            else:
                print(text, file=sys.stderr, flush=True)
    store = SweepStore(out, spec) if out is not None else None
    resolved = store.open(resume) if store is not None else {}
    if _needs_noise(spec) and "rms" not in resolved:
        resolved["rms"] = _noise_scale(spec)
    if store is not None:
        store.write_spec(resolved)
    runner = make_runner(spec, resolved.get("rms"))
    n = spec.n_runs
    done = store.load_done() if store is not None else {}
    todo = [i for i in range(n) if i not in done]
    items = ((i, spec.point(i)) for i in todo)
    bar = _bar(n, len(done), progress)
    pending, last = [], time.monotonic()
    try:
        for idx, outcome in execute(executor, runner, items, n_todo=len(todo), workers=workers,
                                    scheduler=scheduler, chunk=chunk, on_info=info):
            done[idx] = outcome
            pending.append((idx, outcome))
            if bar is not None:
                bar.update(1)
            now = time.monotonic()
            if store is not None and (now - last >= commit_every or len(pending) >= COMMIT_MAX):
                store.commit(pending)
                pending, last = [], now
    except SchedulerError as exc:
        raise SweepError(str(exc)) from None
    finally:
        if store is not None and pending:
            store.commit(pending)           # whatever finished survives an interruption
        if bar is not None:
            bar.close()
    attrs = dataset_attrs(spec.to_dict(), spec.key)
    ds = to_dataset(spec.layout.dims, spec.layout.coords, done, n, attrs)
    if store is not None:
        store.write_results(ds)
    return ds


def _noise_scale(spec: SweepSpec) -> list:
    """``noise_rms`` of the spec, or the RMS of each state along the noise-free reference run."""
    if spec.noise_rms is not None:
        return list(spec.noise_rms)
    if spec.model is not None:
        from .modelrun import model_noise_rms

        return model_noise_rms(spec)
    return noise_rms(spec.example, spec.t_final, spec.n_points)


def _bar(total, initial, progress):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="run", desc="sweep", file=sys.stderr, dynamic_ncols=True,
                smoothing=0.05)
