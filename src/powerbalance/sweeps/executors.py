"""Executors: where the runs of a sweep are computed. Each yields ``(index, outcomes)`` as runs finish.

* ``"local"``: in this process, one run after the other (the compiled engine is
  compiled once, on the first run, and reused).
* ``"processes"``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers``
  processes (default: the number of CPUs). On Linux the workers are forked, so
  code the parent has already compiled is not compiled again; elsewhere each
  worker compiles once.
* ``"dask"``: :mod:`dask.distributed`: a ``LocalCluster`` of ``workers``
  single-threaded processes, or the cluster whose scheduler is at ``scheduler``
  (``"tcp://host:8786"``). The run function is sent to every worker once; results
  come back to this process, which alone writes the output directory (the workers
  need no shared file system). A scheduler that does not answer within
  :data:`CONNECT_TIMEOUT` seconds is an error.

Runs are sent in chunks of ``chunk`` points (default: small enough to keep every
worker busy, large enough that the per-task overhead stays below the run time of a
compiled run), with at most a few chunks per worker in flight, so that memory does
not grow with the number of runs. Which worker computes a point never changes its
outcomes: the runs are deterministic given their point.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from itertools import islice

from .runs import run_chunk

__all__ = ["EXECUTORS", "CONNECT_TIMEOUT", "SchedulerError", "execute", "default_chunk"]

EXECUTORS = ("local", "processes", "dask")
#: Seconds to wait for a Dask scheduler given by address before giving up.
CONNECT_TIMEOUT = 5.0
_IN_FLIGHT = 4          # chunks per worker queued at most


class SchedulerError(RuntimeError):
    """The Dask scheduler cannot be reached (or a cluster cannot be started)."""


def default_chunk(n_todo: int, workers: int, executor: str) -> int:
    """Points per task: ~8 tasks per worker, at most 16 (processes) or 64 (dask, ~1 ms overhead a task)."""
    cap = 64 if executor == "dask" else 16
    return max(1, min(cap, n_todo // max(1, 8 * workers)))


def _chunks(items, size):
    it = iter(items)
    while True:
        chunk = list(islice(it, size))
        if not chunk:
            return
        yield chunk


def execute(executor: str, runner, items, *, n_todo: int, workers=None, scheduler=None, chunk=None, on_info=None):
    """Compute ``items`` (an iterable of ``(index, point)``); yield ``(index, outcomes)`` in completion order.

    ``on_info(text)`` receives one-line notes (the Dask dashboard link).
    """
    if executor == "local":
        yield from _local(runner, items)
    elif executor == "processes":
        yield from _processes(runner, items, n_todo, workers, chunk)
    elif executor == "dask":
        yield from _dask(runner, items, n_todo, workers, scheduler, chunk, on_info)
    else:
        raise ValueError(f"executor: expected one of {EXECUTORS}, got {executor!r}")


def _local(runner, items):
    for i, p in items:
        yield from run_chunk(runner, [(i, p)])


# ---------------------------------------------------------------------------- processes

_WORKER_RUNNER = None


def _init_worker(runner):
    global _WORKER_RUNNER
    _WORKER_RUNNER = runner


def _worker_chunk(items):
    return run_chunk(_WORKER_RUNNER, items)


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    if sys.platform.startswith("linux") and "fork" in methods:
        return multiprocessing.get_context("fork")     # workers inherit the parent's compiled code
    return multiprocessing.get_context("spawn")


def _processes(runner, items, n_todo, workers, chunk):
    workers = workers or os.cpu_count() or 1
    size = chunk or default_chunk(n_todo, workers, "processes")
    before = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context(), initializer=_init_worker,
                               initargs=(runner,))
    pending = set()
    try:
        chunks = _chunks(items, size)
        exhausted = False
        while True:
            while not exhausted and len(pending) < _IN_FLIGHT * workers:
                c = next(chunks, None)
                if c is None:
                    exhausted = True
                else:
                    pending.add(pool.submit(_worker_chunk, c))
            if not pending:
                break
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield from fut.result()
    except KeyboardInterrupt:
        # Ctrl-C while waiting: hand over the chunks that finished (the caller commits them), stop the rest now
        finished = [f for f in pending if f.done() and not f.cancelled() and f.exception() is None]
        _stop(pool, before)
        for fut in finished:
            yield from fut.result()
        raise
    except BaseException:       # the caller stopped iterating, or a chunk raised
        _stop(pool, before)
        raise
    pool.shutdown(wait=True)


def _stop(pool, before: set) -> None:
    """Shut ``pool`` down without waiting for the chunks in flight: its processes (the children that appeared
    with it) are terminated."""
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in set(multiprocessing.active_children()) - before:
        proc.terminate()


# ---------------------------------------------------------------------------- dask

def _dask_chunk(runner, items):
    return run_chunk(runner, items)


def _client(workers, scheduler):
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise SchedulerError(f"executor 'dask' needs dask.distributed: pip install 'powerbalance[sweep]' ({exc})") \
            from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout=f"{CONNECT_TIMEOUT}s"), None
        except (OSError, ValueError, TypeError) as exc:
            raise SchedulerError(f"scheduler {scheduler!r}: no Dask scheduler answers there within "
                                 f"{CONNECT_TIMEOUT:g} s ({exc})") from None
    import logging

    try:
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               silence_logs=logging.ERROR, dashboard_address=":0")
    except Exception as exc:  # noqa: BLE001 -- any failure to start the cluster is reported as such
        raise SchedulerError(f"executor 'dask': cannot start a LocalCluster ({type(exc).__name__}: {exc})") from None
    return Client(cluster), cluster


def _dask(runner, items, n_todo, workers, scheduler, chunk, on_info):
    from distributed import as_completed

    client, cluster = _client(workers, scheduler)
    try:
        if on_info is not None:
            try:
                on_info(f"dask dashboard: {client.dashboard_link}")
            except Exception:  # noqa: BLE001 -- no dashboard (bokeh missing): nothing to show
                pass
        n_workers = max(1, len(client.scheduler_info().get("workers", {})) or (workers or 1))
        size = chunk or default_chunk(n_todo, n_workers, "dask")
        remote_runner = client.scatter(runner, broadcast=True, hash=False)
        chunks = _chunks(items, size)
        queue = as_completed()
        in_flight = 0
        for c in islice(chunks, _IN_FLIGHT * n_workers):
            queue.add(client.submit(_dask_chunk, remote_runner, c, pure=False))
            in_flight += 1
        while in_flight:
            fut = next(queue)
            in_flight -= 1
            result = fut.result()
            fut.release()
            c = next(chunks, None)
            if c is not None:
                queue.add(client.submit(_dask_chunk, remote_runner, c, pure=False))
                in_flight += 1
            yield from result
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
