"""The one place that relies on a numba internal (measured reason below; ``tests/test_numba_compat.py`` breaks if it moves).

Passing a compiled function as a first-class function argument (``numba.types.FunctionType``)
makes numba derive its address at every call of the receiving function: a compile-result and
symbol lookup, measured 0.2 ms in the compiled engine's driver and 127 us per call for an online
estimator kernel taking ``G`` that way (against ~5 us for the kernel's work). Numba's documented
Wrapper Address Protocol lets an object provide that address through ``__wrapper_address__``;
the address of a dispatcher's compiled wrapper is obtained here with the private
``numba.experimental.function_type._get_wrapper_address`` once, and cached on the dispatcher.
"""

from __future__ import annotations

__all__ = ["cache_wrapper_address"]


def cache_wrapper_address(disp, sig) -> bool:
    """Give ``disp`` a ``__wrapper_address__`` for ``sig``; False (numba's own lookup kept) if numba moved it."""
    try:
        from numba.experimental.function_type import _get_wrapper_address

        addr = _get_wrapper_address(disp, sig)
    except Exception:  # numba internals moved: keep numba's own (slower) lookup
        return False
    disp.__wrapper_address__ = lambda: addr
    return True
