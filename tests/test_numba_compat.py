"""The one numba internal the library relies on (see powerbalance._numba_compat): fails loudly when numba moves it."""

import numpy as np
from numba import njit, types

from powerbalance._numba_compat import cache_wrapper_address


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
