"""Whether the compiled driver is compiled on this machine, and its compilation in the background.

The compiled engine's driver (:func:`.driver._loop`) is compiled once per
machine and installation (40-50 s, then kept in numba's disk cache); loading
it from the cache takes ~0.1 s. ``simulate(engine="auto")`` (the default)
uses the compiled engine only when the driver is ready -- loaded in this
process, or compiled before with the same sources, numba and Python
(:func:`driver_ready`, a marker file next to the generated model files) --
and otherwise runs scipy's integrator and starts the compilation in a
detached, low-priority process (:func:`start_background_warmup`), so that a
later process finds it ready. ``POWERBALANCE_WARMUP=0`` turns the background
compilation off; ``powerbalance warmup`` (or :func:`powerbalance.warmup`)
compiles in the foreground.

The same holds, per loop, for the loop's generated model (one compilation of
a few seconds per model, then cached on disk keyed by the model's content):
:func:`model_ready` says whether a loop's model was compiled before -- in this
process, or in any process with the same sources (a marker file keyed by
:func:`loop_key`) -- so ``engine="auto"`` can run a loop seen for the first
time on scipy instead of waiting for its compilation
(:class:`powerbalance.solvers.AutoSolver`).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time

import numpy as np

from .._gencache import CACHE_FORMAT, cache_root
from .calls import scheme_group

__all__ = ["driver_ready", "failure_path", "lock_path", "loop_key", "mark_driver_ready", "mark_model_ready",
           "marker_path", "model_ready", "start_background_warmup", "warmup_enabled"]

#: environment variable: "0", "false", "no" or "off" disables the background compilation
ENV_WARMUP = "POWERBALANCE_WARMUP"
#: a lock younger than this (seconds) means a warm-up is running: none is started beside it
_LOCK_TTL = 900.0
#: the groups of kernels (:func:`.calls.scheme_group`) the driver has run with in this process
_LOADED: set = set()
#: keys (:func:`loop_key`) of the loops whose model is compiled in this process
_MODELS: set = set()
#: loop_key of each identity key (:func:`_identity`): hashing the user's code once per loop and process
_KEYS: dict = {}


def _sources_key() -> str:
    """Versions, the package's location and the stamp of every source file of the package (an edit anywhere
    may change what numba compiles into the driver; numba's own cache is keyed on the same stamps).

    The walk over the package's files (~2 ms) is done once per process and cache directory: what numba
    compiled in this process is what it read when it started.
    """
    env = (os.environ.get("NUMBA_OPT", ""), os.environ.get("NUMBA_CACHE_DIR", ""))
    key = _SOURCES.get(env)
    if key is None:
        key = _SOURCES[env] = _walk_sources(*env)
    return key


#: _sources_key of each (NUMBA_OPT, NUMBA_CACHE_DIR) seen in this process
_SOURCES: dict = {}


def _walk_sources(numba_opt: str, numba_cache_dir: str) -> str:
    import numba
    import numpy

    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for part in (CACHE_FORMAT, sys.version, numba.__version__, numpy.__version__, pkg,
                 numba_opt, numba_cache_dir):
        h.update(part.encode() + b"\0")
    for base, dirs, files in sorted(os.walk(pkg)):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for f in sorted(files):
            if f.endswith(".py"):
                st = os.stat(os.path.join(base, f))
                h.update(f"{os.path.relpath(os.path.join(base, f), pkg)}:{st.st_mtime_ns}:{st.st_size}\0".encode())
    return h.hexdigest()[:32]


def _driver_base() -> str:
    return os.path.join(cache_root(), f"driver-{_sources_key()}")


def marker_path(fs: int = 1) -> str:
    """The file whose existence says the driver and the kernels of scheme ``fs`` (:attr:`.layout.Dims.fs`; G+D's
    by default) were compiled (and cached) with these sources: one file for each group of
    :func:`.calls.scheme_group`."""
    return f"{_driver_base()}-{scheme_group(fs)}.ok"


def failure_path() -> str:
    """The file where a background compilation that failed (or could not be cached) left its reason."""
    return _driver_base() + ".failed"


def lock_path() -> str:
    """The file that says a background compilation is running (:func:`start_background_warmup`)."""
    return _driver_base() + ".lock"


#: one scheme of each group of :func:`.calls.scheme_group`: ``powerbalance warmup`` compiles them all
_ONE_SCHEME_A_GROUP = (1, 2, 0)


def driver_ready(fs: int | None = None) -> bool:
    """Whether running the compiled engine now costs no compilation of the driver and of the kernels of scheme
    ``fs`` (loaded in this process, or in the disk cache); ``fs=None``: of every scheme."""
    return all(scheme_group(k) in _LOADED or os.path.exists(marker_path(k))
               for k in (_ONE_SCHEME_A_GROUP if fs is None else (fs,)))


def mark_driver_ready(dispatcher, fs: int) -> None:
    """Record that the driver and the kernels of scheme ``fs`` are loaded in this process and, when numba cached
    the driver on disk, on this machine (the Rosenbrock block's kernels, which every scheme calls, too)."""
    groups = {scheme_group(fs), scheme_group(0)}
    _LOADED.update(groups)
    stats = getattr(dispatcher, "stats", None)
    cache_dir = getattr(stats, "cache_path", None)
    if not (cache_dir and os.path.isdir(cache_dir)):
        return              # numba could not cache it: every process compiles, so claim nothing on disk
    from ..io import write_atomic

    for k in {fs, 0}:
        try:
            path = marker_path(k)
            if not os.path.exists(path):
                os.makedirs(os.path.dirname(path), exist_ok=True)
                write_atomic(path, b"")
        except OSError:
            pass


def warmup_enabled() -> bool:
    """Whether background compilation is allowed (``POWERBALANCE_WARMUP`` not set to 0/false/no/off)."""
    return os.environ.get(ENV_WARMUP, "1").strip().lower() not in ("0", "false", "no", "off")


def start_background_warmup() -> str:
    """Start compiling the driver in a detached, low-priority process, unless one is running.

    Returns a short description for the run's ``settings`` ("started (pid N)", "running", "disabled", or
    why it could not start). The child runs ``python -m powerbalance.warmup --quiet --nice`` with this environment.
    """
    if not warmup_enabled():
        return f"disabled ({ENV_WARMUP}=0)"
    failed = failure_path()
    if os.path.exists(failed):     # not again at every call: `powerbalance warmup` retries in the foreground
        return f"not started: an earlier background compilation failed (reason in {failed}; `powerbalance warmup` retries)"
    lock = lock_path()
    try:
        os.makedirs(os.path.dirname(lock), exist_ok=True)
        try:
            if time.time() - os.stat(lock).st_mtime < _LOCK_TTL:
                return "running (another process)"
            os.unlink(lock)                     # stale: its process died
        except FileNotFoundError:
            pass
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return "running (another process)"
    except OSError as exc:
        return f"not started ({exc.strerror or exc})"
    try:
        proc = subprocess.Popen([sys.executable, "-m", "powerbalance.warmup", "--quiet", "--nice", "--lock", lock],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, close_fds=True)
    except OSError as exc:
        os.close(fd)
        os.unlink(lock)
        return f"not started ({exc.strerror or exc})"
    os.write(fd, str(proc.pid).encode())
    os.close(fd)
    return f"started (pid {proc.pid})"


def _identity(plant, regression, estimator, controller, sources) -> tuple:
    """The objects and sizes that select a loop's generated model (user functions by identity)."""
    from .api import _regression_key
    from .controller import controller_key

    f = regression.filter
    return (plant.f, plant.g, plant.h, plant.j, plant.n, plant.m, plant.n_p, plant.q,
            controller_key(controller) if hasattr(controller, "recover") else type(controller).__qualname__,
            sources if callable(sources) else ("const", None if sources is None else int(np.size(sources))),
            _regression_key(regression), f.order, regression.n_low, regression.n_high, regression.p, regression.m,
            type(estimator).__qualname__, getattr(estimator, "G", None), int(np.size(estimator.state)),
            estimator.p, type(getattr(estimator, "projection", None)).__qualname__)


def _content(obj) -> str:
    """A process-independent text of a piece of :func:`_identity` (functions by code, not identity)."""
    from .._gencache import fingerprint

    if isinstance(obj, tuple):
        return "(" + ",".join(_content(o) for o in obj) + ")"
    if callable(obj) and not isinstance(obj, type):
        return fingerprint(obj)
    return repr(obj)


def loop_key(plant, regression, estimator, controller, sources) -> str:
    """A key of the loop's compiled model that is the same in every process: the user's functions by their
    code (:func:`powerbalance._gencache.fingerprint`), the layers' types and sizes, the package's sources.

    It is a hint for :func:`model_ready` (a wrong answer costs a compilation, never a wrong result).
    """
    ident = _identity(plant, regression, estimator, controller, sources)
    try:
        key = _KEYS.get(ident)
    except TypeError:           # an unhashable piece: no memo
        key, ident = None, None
    if key is None:
        h = hashlib.sha256(_sources_key().encode())
        h.update(_content(ident if ident is not None else
                          _identity(plant, regression, estimator, controller, sources)).encode())
        key = h.hexdigest()[:32]
        if ident is not None:
            _KEYS[ident] = key
    return key


def _model_marker(key: str) -> str:
    return os.path.join(cache_root(), f"model-{key}.ok")


def model_ready(key: str) -> bool:
    """Whether the loop of :func:`loop_key` ``key`` runs compiled without compiling its model (compiled in this
    process, or before on this machine with the same sources)."""
    return key in _MODELS or os.path.exists(_model_marker(key))


def mark_model_ready(key: str) -> None:
    """Record that the loop's model is compiled here and, where the cache directory is writable, on disk."""
    if key in _MODELS:
        return
    _MODELS.add(key)
    from ..io import write_atomic

    path = _model_marker(key)
    try:
        if not os.path.exists(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
            write_atomic(path, b"")
    except OSError:
        pass
