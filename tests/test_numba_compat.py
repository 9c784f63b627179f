"""The one numba internal the library relies on (see powerbalance._numba_compat): fails loudly when numba moves it."""

import numpy as np
from numba import njit, types

from powerbalance._numba_compat import cache_wrapper_address, direct_entry


def test_wrapper_address_is_cached_and_used():
    sig = types.float64(types.float64)

    @njit(sig)
    def f(x):
        return 2.0 * x

    assert cache_wrapper_address(f, sig), "numba.experimental.function_type._get_wrapper_address moved"
    addr = f.__wrapper_address__()
    assert isinstance(addr, int) and addr != 0

    @njit(types.float64(types.FunctionType(sig), types.float64))
    def call(g, x):
        return g(x)

    assert call(f, 1.5) == 3.0
    assert np.isclose(call(f, -2.0), -4.0)


def test_direct_entry_skips_the_dispatcher_and_gives_the_same_result():
    from typing import NamedTuple

    class Pair(NamedTuple):
        a: np.ndarray
        b: np.ndarray

    from numba import typeof

    w = Pair(np.arange(3.0), np.ones(3))

    @njit(types.float64(typeof(w)))
    def dot(w):
        s = 0.0
        for i in range(w.a.shape[0]):
            s += w.a[i] * w.b[i]
        return s

    entry = direct_entry(dot)
    assert entry is not dot, "numba's Dispatcher.overloads[sig].entry_point moved"
    assert entry(w) == dot(w) == 3.0
