"""The kernels the loop calls by their compiled address, and the table of their types.

The loop (:func:`.driver._loop`) and the pieces inlined into it call each kernel through
:func:`powerbalance._numba_compat.native_caller`, with the address from the array ``ka`` (one int64 per kernel,
in the order of :data:`KERNELS`). numba links the code of a directly called function into its caller's module
and optimises it again there: the loop's module held ~47 000 instructions, ~3/4 of them its kernels', and
could only be compiled after them. Called by address, the loop's module is ~16 000 instructions and the loop
is compiled without waiting for any kernel; each kernel is compiled and kept in numba's disk cache on its own,
in this process or a second one (:mod:`.prebuild`).

A call by address passes its arguments flattened (seven words an array) and LLVM can no longer drop those the
callee does not read: for the ~250 words of a kernel taking the work arrays, ~100 ns a call, ~4 % of a run.
So each kernel is an entry (``_ros_pass_at``, ... in the kernels' modules) that takes the address of the arguments
that stay the same for a run (the work arrays, the model, the run's constants), pinned once in the loop's frame
(:func:`powerbalance._numba_compat.native_pin`) and read back by its first line (:func:`.jit._unpin`), and the
varying scalars by value; ``_delta_calY``, with five small arguments, is called as it is.

:func:`_spec` is the one table of every kernel's pinned, passed and return types, built from a small layout of
the same named tuples (numba types do not depend on array sizes). The entries are compiled for exactly those
types, and a call or pin in the loop with other types is a typing error naming the kernel
(``tests/test_prebuild.py`` checks that the loop calls no compiled function directly).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
from numba import typeof, types
from numba.core.errors import NumbaExperimentalFeatureWarning

from .._numba_compat import llvm_opt, native_address, native_caller, native_pin
from .first_stage import _delta_calY, _own_first_stage_at, _radau_first_stage_at
from .outputs import _write_outputs_at
from .rosenbrock import _iteration_matrix_at, _jacobian_at, _ros_pass_at

__all__ = ["KERNELS", "OPT_LEVEL", "addresses", "compile_kernels", "kernel_calls", "kernels_of", "model_type",
           "pinned_types", "scheme_group"]

#: the kernels, in the order of their addresses in ``ka``
KERNELS = ("_ros_pass", "_jacobian", "_iteration_matrix", "_write_outputs", "_radau_first_stage",
           "_own_first_stage", "_delta_calY")
K_ROS_PASS, K_JACOBIAN, K_ITERATION_MATRIX, K_WRITE_OUTPUTS, K_RADAU, K_OWN, K_DELTA_CALY = range(len(KERNELS))


def model_type():
    """numba type of the generated model ``model(op, t, y, P, bd, W, out)`` (see :mod:`.codegen`): a first-class
    function argument of the loop and of the kernels that evaluate it."""
    f8, i8, v1 = types.float64, types.int64, types.float64[::1]
    return types.FunctionType(types.void(i8, f8, v1, v1, v1, v1, v1))


@functools.lru_cache(maxsize=1)
def _spec() -> dict:
    """``{name: (pinned types, passed types, return type)}``: the arguments of each kernel the loop pins once per
    run (the work arrays and the run's constants: :func:`powerbalance._numba_compat.native_pin`) and those it
    passes at each call, with the types of the calls in driver.py."""
    dims, _, tab, out, smooth, first = example_layout()
    f8, i8, b1, v1 = types.float64, types.int64, types.boolean, types.float64[::1]
    model = model_type()
    T = typeof
    blk, lin, ends = (T(group) for group in smooth)
    cpl, hist, col, rw = (T(group) for group in first)
    spec = {
        "_ros_pass": ((model, b1, v1, v1, T(tab), T(dims), blk, lin, cpl), (f8, f8, i8), types.Tuple((i8, b1))),
        "_jacobian": ((model, b1, b1, v1, v1, T(dims), blk, lin, cpl, T(smooth.ends.v_cur)), (f8, i8), i8),
        "_iteration_matrix": ((b1, v1, T(dims), lin), (f8,), b1),
        "_write_outputs": ((model, v1, v1, T(dims), T(tab.H), blk, ends, cpl, hist, T(out)), (f8, f8, f8, i8, i8), i8),
        "_radau_first_stage": ((T(tab.radau_a), T(tab.radau_dd), col, rw), (f8, f8, f8, f8, f8, f8), b1),
        "_own_first_stage": ((model, v1, v1, col), (f8, i8, i8), types.none),
        "_delta_calY": ((), (T(first.col.b), i8, T(first.col.theta_g0), T(first.cpl.bd), T(first.col.mwork)),
                        types.none),
    }
    assert tuple(spec) == KERNELS
    return spec


def kernel_calls() -> dict:
    """``{name: (dispatcher, argument types, return type)}`` of what is compiled for each kernel of
    :data:`KERNELS` and called by its address: the kernel's entry below (the pinned arguments' address, then the
    passed ones), or the kernel itself where nothing is pinned."""
    return {name: (_ENTRIES[name], (types.int64, *passed) if pinned else passed, restype)
            for name, (pinned, passed, restype) in _spec().items()}


def example_layout():
    """``(dims, opts, tab, out, smooth, first)`` of a small G+D loop (n = 2, p = 3): the loop's argument types."""
    from .api import _tableau
    from .layout import Dims, Opts, Outputs, work_arrays
    from .tableaus import _METHODS

    dims = Dims(n=2, nz=6, ne=2, nb=12, p=3, q=2, m=1, my=1, q_used=2, nch=3, r=2, max_steps=10, o_u=0, o_thu=1,
                o_Y=3, o_Om=4, o_v=7, nv=3, o_est=10, o_A=4, fs=1, o_out=0)
    opts = Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0, corr_tol=0.3,
                U1=3.6, expo=0.2, autonomous=True, n_pred_max=4, check_start=False,
                refresh_first_stage=True)
    tab = _tableau(_METHODS["rodas5p"])
    z = np.zeros
    out = Outputs(t_eval=z(2), t=z(2), x=z((2, 2)), u=z((2, 1)), est=z((2, 2)), thu=z((2, 2)), delta=z(2),
                  y=z((2, 1)), om=z((2, 3)), counters=z(8, dtype=np.int64), fstate=z(13))
    smooth, first = work_arrays(z(10), z(12), z(40), dims, opts, tab, z(3, dtype=np.int64))
    return dims, opts, tab, out, smooth, first


_BLOCK = ("_ros_pass", "_jacobian", "_iteration_matrix", "_write_outputs")
#: the kernels of each group of :func:`scheme_group`: the Rosenbrock block's four, and the first stage's
_GROUP_KERNELS = {"block": _BLOCK, "gd": _BLOCK + ("_radau_first_stage", "_delta_calY"),
                  "own": _BLOCK + ("_own_first_stage",)}


def scheme_group(fs: int) -> str:
    """The group of kernels a loop of scheme ``fs`` (:attr:`.layout.Dims.fs`) calls: "gd" (G+D's Radau step and
    mixing, ``fs`` 1 and 3), "own" (the estimator's own first-stage step, ``fs`` 2) or "block" (``fs`` 0); one
    readiness marker each (:func:`.warm.driver_ready`)."""
    return "gd" if fs in (1, 3) else ("own" if fs == 2 else "block")


def kernels_of(fs: int) -> tuple:
    """The kernels a loop of scheme ``fs`` calls (those of its :func:`scheme_group`)."""
    return _GROUP_KERNELS[scheme_group(fs)]


#: LLVM's optimisation level of the kernels and the loop (``NUMBA_OPT``'s scale; numba's default is 3). Measured
#: on the circuit: level 2 compiles the kernels in ~22 % less CPU time (the second process's part 20-22 -> 15-18
#: s), and the warm runs stay within the machine's noise (BENCHMARKS.md).
OPT_LEVEL = 2


def compile_kernels(names) -> dict:
    """``{name: (address, return type)}`` of the kernels ``names``, each compiled (or loaded from numba's cache)
    for the table's types."""
    calls = kernel_calls()
    with warnings.catch_warnings():
        # numba flags first-class function types (the model) as experimental; they are what lets a kernel be cached
        warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
        with llvm_opt(OPT_LEVEL):
            return {name: native_address(*calls[name][:2]) for name in names}


_ADDRESSES: list = []    # [the int64 array ``ka``]: 0 where a kernel is not compiled in this process yet
_SCHEMES: set = set()    # the schemes whose kernels are all in ``ka``


def addresses(fs: int) -> np.ndarray:
    """``ka``: the address of each kernel of :data:`KERNELS` that a loop of scheme ``fs`` calls
    (:func:`kernels_of`), each compiled or loaded from numba's cache on the first need in a process; 0 for the
    others until a run of their scheme (the loop never calls them). Raises ``RuntimeError`` if a kernel compiles
    to another return type than the table's (the loop would read its result wrongly)."""
    if fs in _SCHEMES:
        return _ADDRESSES[0]
    if not _ADDRESSES:
        _ADDRESSES.append(np.zeros(len(KERNELS), dtype=np.int64))
    ka = _ADDRESSES[0]
    missing = [name for name in kernels_of(fs) if ka[KERNELS.index(name)] == 0]
    table = kernel_calls()
    for name, (addr, got) in compile_kernels(missing).items():
        if got != table[name][2]:
            raise RuntimeError(f"kernel {name} returns {got}; the loop calls it for {table[name][2]} "
                               "(powerbalance.compiled.calls.kernel_calls)")
        ka[KERNELS.index(name)] = addr
    _SCHEMES.add(fs)
    return ka


def _caller(name: str):
    def signature():
        _, argtypes, restype = kernel_calls()[name]
        return argtypes, restype
    return native_caller(name, signature)


def pinned_types(name: str) -> tuple:
    """The types of the arguments the loop pins for kernel ``name`` (what its entry unpins, :func:`.jit._unpin`)."""
    return _spec()[name][0]


def _pin(name: str):
    return native_pin(name, lambda: pinned_types(name))


#: what is compiled and called for each kernel: its entry (the kernel, reading its pinned arguments), or the kernel
#: with plain arguments where nothing is pinned
_ENTRIES = {"_ros_pass": _ros_pass_at, "_jacobian": _jacobian_at, "_iteration_matrix": _iteration_matrix_at,
            "_write_outputs": _write_outputs_at, "_radau_first_stage": _radau_first_stage_at,
            "_own_first_stage": _own_first_stage_at, "_delta_calY": _delta_calY}

#: the loop's pins (``pin_x(values) -> ref``, once a run) and calls (``x(ka[K_X], (ref, passed...))``)
pin_ros_pass = _pin("_ros_pass")
pin_jacobian = _pin("_jacobian")
pin_iteration_matrix = _pin("_iteration_matrix")
pin_write_outputs = _pin("_write_outputs")
pin_radau = _pin("_radau_first_stage")
pin_own = _pin("_own_first_stage")
ros_pass = _caller("_ros_pass")
jacobian = _caller("_jacobian")
iteration_matrix = _caller("_iteration_matrix")
write_outputs = _caller("_write_outputs")
radau_first_stage = _caller("_radau_first_stage")
own_first_stage = _caller("_own_first_stage")
delta_calY = _caller("_delta_calY")
