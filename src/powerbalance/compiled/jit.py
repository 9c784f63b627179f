"""The numba decorators of the compiled engine (the settings every kernel shares)."""

from __future__ import annotations

from numba import njit


#: Decorator of the generic compiled kernels (no user code inside): cached on disk; numpy's error
#: model (a division by zero gives inf/NaN, caught by the finiteness checks, instead of a branch
#: raising ZeroDivisionError at every division).
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}   # no 'nnan'/'ninf': the finiteness checks must stay
_kernel = njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
#: Decorator of the kernels called per step or per stage, which allocate nothing: compiled without numba's
#: reference counting (``_nrt=False``). With it, every array argument is incref'd on entry and decref'd on
#: exit wherever numba's pruning pass gives up -- two atomic calls per array per call, measured at ~70 ns for
#: a call passing five arrays, more than the work of most of these kernels.
_hot = njit(cache=True, error_model="numpy", fastmath=_FASTMATH, _nrt=False)
#: Decorator of the small helpers called per stage or per output: inlined into their callers at numba IR
#: level (measured: a call passing array views costs ~0.1 us, more than a 1x1 or 4x4 solve itself).
_inline = njit(error_model="numpy", fastmath=_FASTMATH, inline="always")
#: Decorator of the entries the loop calls by their address (:mod:`.calls`) and of the kernels they link: as
#: :data:`_hot`, without the Python and C wrappers numba otherwise compiles for every function (nothing calls these
#: from Python or C; a wrapper unboxing a kernel's named tuples of arrays is as large as many a kernel: measured
#: 0.4-0.7 s of compile a kernel). A kernel is its own entry (its first line unpins the run's arguments,
#: :func:`_unpin`): a kernel an entry linked was optimised and emitted by LLVM in both libraries (measured alone,
#: empty cache: ``_ros_pass`` 3.6 -> 2.9 s), and inlined into it at numba IR level numba copied its IR, with its
#: own inlined helpers, again (``_ros_pass`` 4.6 s). The Radau step, which its unit test calls with plain
#: arguments, is inlined into its entry (6.3 -> 5.4-5.7 s).
_entry = njit(cache=True, error_model="numpy", fastmath=_FASTMATH, _nrt=False, no_cpython_wrapper=True,
              no_cfunc_wrapper=True)


def _unpin(name: str):
    """The intrinsic ``unpin(ref)`` with which kernel ``name``'s entry reads the arguments the loop pinned for the
    run (:func:`powerbalance._numba_compat.native_unpin`); their types come from the table of :mod:`.calls`,
    read when the kernel is typed (``calls`` imports the kernels' modules)."""
    from .._numba_compat import native_unpin

    def types_of():
        from .calls import pinned_types

        return pinned_types(name)

    return native_unpin(name, types_of)
