"""The driver's first compile on two cores: its kernels compiled in a second process while this one works.

Compiling the driver (:func:`.driver._loop`) with an empty numba cache is serial: numba types the loop, and
compiles each kernel it calls (:func:`.rosenbrock._ros_pass`, :func:`.first_stage._radau_first_stage`, ...)
when it meets the call. The kernels do not depend on each other nor on the model, so a second process can
compile some of them into numba's disk cache while this process compiles the model and the others; the loop
then loads the second process's kernels from the cache instead of compiling them (measured in BENCHMARKS.md).

Both processes name the kernels' argument types from one table (:func:`kernel_calls`), built from a small
layout of the same named tuples: numba types do not depend on array sizes. If a call in the loop changes and
the table is not changed with it, the loop compiles that kernel itself (slower, never wrong;
``tests/test_prebuild.py`` fails). Nothing runs in a second process when the driver is cached or compiled in this
process, on one core, or with ``POWERBALANCE_PARALLEL_COMPILE=0``.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
from numba import typeof, types
from numba.core.errors import NumbaError

from . import warm
from .driver import _LOOP_DISPATCHER

#: environment variable: "0" compiles the driver in this process only
ENV_SWITCH = "POWERBALANCE_PARALLEL_COMPILE"
#: the kernels the second process compiles (~15 s of the ~50 s); the others are compiled here, with the model
CHILD_KERNELS = ("_radau_first_stage", "_write_outputs", "_delta_calY")
#: seconds to wait for the second process once this one is done with its part (then numba compiles the rest)
WAIT_SECONDS = 300.0

_CHILD: list = []      # [the second process (Popen)] while it runs for this process


def kernel_calls() -> dict:
    """``{name: (dispatcher, argument types)}``: every kernel the loop calls as a compiled function of its own
    (not inlined), with the types of its call in the loop (driver.py, first_stage.py, rosenbrock.py)."""
    from . import driver, first_stage, rosenbrock

    dims, opts, tab, out, smooth, first = _example_layout()
    f8, i8, b1, v1 = types.float64, types.int64, types.boolean, types.float64[::1]
    model = driver._model_type()
    T = typeof
    blk, lin, ends = (T(group) for group in smooth)
    cpl, hist, col, rw = (T(group) for group in first)
    return {
        "_ros_pass": (rosenbrock._ros_pass, (model, b1, f8, f8, i8, i8, v1, v1, T(tab), T(dims), blk, lin, cpl)),
        "_jacobian": (rosenbrock._jacobian,
                      (model, b1, f8, i8, i8, b1, v1, v1, T(dims), blk, lin, cpl, T(smooth.ends.v_cur))),
        "_iteration_matrix": (rosenbrock._iteration_matrix, (f8, b1, v1, T(dims), lin)),
        "_write_outputs": (driver._write_outputs,
                           (model, f8, f8, f8, i8, i8, v1, v1, T(dims), T(tab.H), blk, ends, cpl, hist, T(out))),
        "_radau_first_stage": (first_stage._radau_first_stage,
                               (f8, f8, f8, T(tab.radau_a), T(tab.radau_dd), f8, col, rw)),
        "_own_first_stage": (first_stage._own_first_stage, (f8, model, v1, v1, i8, i8, col)),
        "_delta_calY": (first_stage._delta_calY,
                        (T(first.col.b), i8, T(first.col.theta_g0), T(first.cpl.bd), T(first.col.mwork))),
    }


def _example_layout():
    """``(dims, opts, tab, out, smooth, first)`` of a small G+D loop (n = 2, p = 3): the loop's argument types."""
    from .api import _tableau
    from .layout import Dims, Opts, Outputs, work_arrays
    from .tableaus import _METHODS

    dims = Dims(n=2, nz=6, ne=2, nb=12, p=3, q=2, m=1, my=1, q_used=2, nch=3, r=2, max_steps=10, o_u=0, o_thu=1,
                o_Y=3, o_Om=4, o_v=7, nv=3, o_est=10, o_A=4, fs=1, o_out=0)
    opts = Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0, corr_tol=0.3,
                U1=3.6, expo=0.2, autonomous=True, n_pred_max=4, check_start=False)
    tab = _tableau(_METHODS["rodas5p"])
    z = np.zeros
    out = Outputs(t_eval=z(2), t=z(2), x=z((2, 2)), u=z((2, 1)), est=z((2, 2)), thu=z((2, 2)), delta=z(2),
                  y=z((2, 1)), om=z((2, 3)), counters=z(8, dtype=np.int64), fstate=z(13))
    smooth, first = work_arrays(z(10), z(12), z(40), dims, opts, tab, z(3, dtype=np.int64))
    return dims, opts, tab, out, smooth, first


def _compile(names) -> None:
    calls = kernel_calls()
    for name in names:
        disp, argtypes = calls[name]
        disp.compile(argtypes)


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
    """Before the loop is compiled: compile this process's kernels, then wait for the second process."""
    if not _CHILD:
        return
    child = _CHILD[0]
    try:
        _compile([name for name in kernel_calls() if name not in CHILD_KERNELS])
        child.wait(timeout=WAIT_SECONDS)
    except (subprocess.TimeoutExpired, NumbaError):
        # a kernel the table types wrongly, or a stuck child: the loop's compile compiles what is missing (the
        # same code, slower); tests/test_prebuild.py fails on the first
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
