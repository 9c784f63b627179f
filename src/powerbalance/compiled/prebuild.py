"""The driver's first compile on two cores: kernels compiled in a second process while this one works.

The loop (:func:`.driver._loop`) calls its kernels by address (:mod:`.calls`), so the loop, the model and
each kernel compile independently. With an empty numba cache a second process compiles the kernels of
:data:`CHILD_KERNELS` into numba's disk cache while this process compiles the model, the loop and the other
kernels; this process then loads the second one's kernels from the cache (measured in BENCHMARKS.md).

Both processes compile the kernels for the types of one table (:func:`.calls.kernel_calls`). Nothing runs in a
second process when the driver is cached or compiled in this process, on one core, or with
``POWERBALANCE_PARALLEL_COMPILE=0``.
"""

from __future__ import annotations

import os
import subprocess
import sys

from numba.core.errors import NumbaError

from . import warm
from .calls import KERNELS, compile_kernels, example_layout
from .driver import _LOOP_DISPATCHER, compile_loop

#: environment variable: "0" compiles the driver in this process only
ENV_SWITCH = "POWERBALANCE_PARALLEL_COMPILE"
#: the kernels the second process compiles (about half of the CPU time of the first compile; the model, the loop
#: and the other kernels are compiled here)
CHILD_KERNELS = ("_radau_first_stage", "_write_outputs", "_ros_pass", "_iteration_matrix", "_own_first_stage")
#: seconds to wait for the second process once this one is done with its part (then numba compiles the rest)
WAIT_SECONDS = 300.0

_CHILD: list = []      # [the second process (Popen)] while it runs for this process


def _compile(names) -> None:
    compile_kernels(names)


def start() -> bool:
    """Start the second process if the driver is to be compiled now; True if it started.

    Called before the model is built, so that the model's compile runs alongside it too.
    """
    if _CHILD or _LOOP_DISPATCHER or not _worthwhile() or warm.driver_ready():
        return False
    env = dict(os.environ, POWERBALANCE_WARMUP="0")
    try:
        child = subprocess.Popen([sys.executable, "-m", "powerbalance.compiled.prebuild"], env=env,
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return False
    _CHILD[:] = [child]
    return True


def finish() -> None:
    """Before the first run: compile the loop and this process's kernels, then wait for the second process."""
    if not _CHILD:
        return
    child = _CHILD[0]
    try:
        compile_loop(*example_layout())
        _compile([name for name in KERNELS if name not in CHILD_KERNELS])
        child.wait(timeout=WAIT_SECONDS)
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


if __name__ == "__main__":   # the second process
    _compile(CHILD_KERNELS)
