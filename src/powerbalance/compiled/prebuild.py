"""The driver's first compile on two cores: kernels (or the loop) compiled in a second process while this one works.

The loop (:func:`.driver._loop`) calls its kernels by address (:mod:`.calls`), so the loop, the model and
each kernel compile independently. With an empty numba cache a second process compiles the jobs of
:func:`child_jobs` (kernels, and for the schemes without G+D's Radau step the loop itself) into numba's disk
cache while this process compiles the model and the rest; this process then loads the second one's work from the
cache (measured in BENCHMARKS.md).

Only the kernels of the run's scheme are compiled (:func:`.calls.kernels_of`: LS+D and DREM, for one, never call
G+D's Radau step, the largest kernel). Both processes compile the kernels for the types of one table
(:func:`.calls.kernel_calls`). Nothing runs in a second process when the driver and the scheme's kernels are
cached, when the driver is compiled in this process already, on one core, or with
``POWERBALANCE_PARALLEL_COMPILE=0``.
"""

from __future__ import annotations

import os
import subprocess
import sys

from numba.core.errors import NumbaError

from . import warm
from .calls import KERNELS, compile_kernels, example_layout, kernels_of, scheme_group
from .driver import _LOOP_DISPATCHER, compile_loop

#: environment variable: "0" compiles the driver in this process only
ENV_SWITCH = "POWERBALANCE_PARALLEL_COMPILE"
#: the driver's loop among the jobs of :data:`CHILD_JOBS`
LOOP = "_loop"
#: what the second process compiles for each group of kernels (:func:`.calls.scheme_group`): about half the CPU
#: time of the first compile, this process compiling the model and the rest. Measured shares (BENCHMARKS.md): the
#: loop ~1/3 of the whole, G+D's Radau step ~1/6, LS+D's model (estimator field and first stage) twice G+D's.
CHILD_JOBS = {"gd": ("_radau_first_stage", "_ros_pass", "_write_outputs", "_iteration_matrix", "_delta_calY"),
              "own": (LOOP, "_iteration_matrix", "_jacobian"),
              "block": (LOOP,)}
#: seconds to wait for the second process once this one is done with its part (then numba compiles the rest)
WAIT_SECONDS = 300.0

_CHILD: list = []      # [(the second process (Popen), the run's scheme)] while it runs for this process


def _compile(names) -> None:
    compile_kernels(names)


def child_jobs(fs: int) -> tuple:
    """What the second process compiles for a loop of scheme ``fs``: kernels of :func:`.calls.kernels_of`, and
    :data:`LOOP`."""
    return CHILD_JOBS[scheme_group(fs)]


def start(fs: int) -> bool:
    """Start the second process if the driver is to be compiled now for a loop of scheme ``fs``
    (:attr:`.layout.Dims.fs`); True if it started.

    Called before the model is built, so that the model's compile runs alongside it too.
    """
    if _CHILD or _LOOP_DISPATCHER or not _worthwhile() or warm.driver_ready(fs):
        return False
    env = dict(os.environ, POWERBALANCE_WARMUP="0")
    try:
        child = subprocess.Popen([sys.executable, "-m", "powerbalance.compiled.prebuild", *child_jobs(fs)],
                                 env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
    except OSError:
        return False
    _CHILD[:] = [(child, fs)]
    return True


def finish() -> None:
    """Before the first run: compile the loop and this process's kernels, then wait for the second process."""
    if not _CHILD:
        return
    child, fs = _CHILD[0]
    jobs = child_jobs(fs)
    try:
        if LOOP not in jobs:
            compile_loop(*example_layout())
        _compile([name for name in kernels_of(fs) if name not in jobs])
        child.wait(timeout=WAIT_SECONDS)
        if LOOP in jobs:
            compile_loop(*example_layout())      # from the cache the second process wrote
    except (subprocess.TimeoutExpired, NumbaError):
        # a kernel the table types wrongly, or a stuck child: the run compiles what is missing (typing errors
        # then name the kernel); tests/test_prebuild.py fails on the first
        pass
    finally:
        _CHILD.clear()


def _worthwhile() -> bool:
    from numba.core import config

    if os.environ.get(ENV_SWITCH, "1") == "0" or config.DISABLE_JIT:
        return False
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (cores or 1) >= 2


if __name__ == "__main__":   # the second process: the jobs named on its command line
    if LOOP in sys.argv[1:]:
        compile_loop(*example_layout())
    _compile([name for name in sys.argv[1:] if name in KERNELS])
