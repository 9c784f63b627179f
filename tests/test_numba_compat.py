"""The one numba internal the library relies on (see powerbalance._numba_compat): fails loudly when numba moves it."""

import numpy as np
from numba import njit, types

from powerbalance._numba_compat import cache_wrapper_address, direct_entry, llvm_opt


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


def _sum_of_squares(a):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    return s


def test_llvm_opt_sets_the_pipeline_of_the_compiles_inside_it_and_restores_it(monkeypatch):
    """numba builds each pass pipeline from ``config.OPT`` (``NUMBA_OPT``): a compile inside ``llvm_opt(0)`` keeps
    the stack slots that level 3's SROA removes; the setting is restored, and never raised."""
    from numba.core import config

    sig = types.float64(types.float64[::1])
    before = config.OPT
    if int(before) == 0:
        import pytest

        pytest.skip("NUMBA_OPT=0: nothing to lower")
    with llvm_opt(0):
        low = njit(sig)(_sum_of_squares)
    assert config.OPT == before
    full = njit(sig)(_sum_of_squares)
    assert low(np.arange(3.0)) == full(np.arange(3.0)) == 5.0
    n_low, n_full = (d.inspect_llvm(sig.args).count(" alloca ") for d in (low, full))
    assert n_low > n_full, "numba no longer reads config.OPT when it builds a pass pipeline"
    monkeypatch.setattr(config, "OPT", type(before)(1))
    with llvm_opt(2):
        assert int(config.OPT) == 1                              # a lower level the user chose is kept
    assert int(config.OPT) == 1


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


def test_cache_writes_wait_for_the_directory_lock(tmp_path):
    """numba's ``IndexDataCacheFile.save`` is wrapped by an exclusive lock on the cache directory: a save waits
    while another holder (here this test, on its own file descriptor) has the lock, then completes."""
    import fcntl
    import os
    import threading

    from numba.core.caching import IndexDataCacheFile

    import powerbalance  # noqa: F401  (installs the wrapper)
    from powerbalance._numba_compat import CACHE_LOCK_NAME

    assert getattr(IndexDataCacheFile.save, "__powerbalance_locked__", False), "IndexDataCacheFile.save moved"
    cache = IndexDataCacheFile(str(tmp_path), "f-1.py311", ("stamp", 1))
    fd = os.open(tmp_path / CACHE_LOCK_NAME, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    worker = threading.Thread(target=cache.save, args=(("sig",), b"payload"))
    worker.start()
    worker.join(0.5)
    blocked = worker.is_alive()
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    worker.join(10)
    assert blocked, "the save did not wait for the lock"
    assert not worker.is_alive()
    assert cache.load(("sig",)) == b"payload"


_RACER = """
import sys, time
import numpy as np
import powerbalance  # noqa: F401
sys.path.insert(0, sys.argv[1])
import racemod
kind, go = int(sys.argv[2]), float(sys.argv[3])
while time.time() < go:
    pass
x = (np.ones(3), np.ones(3, dtype=np.float32), np.ones(3, dtype=np.int64), np.ones(3, dtype=np.complex128))[kind]
racemod.work(x)
"""


def test_processes_compiling_into_one_empty_cache_keep_every_signature(tmp_path):
    """Four processes compile four signatures of one function into one empty cache at the same instant: the index
    ends with all four, each naming the data of its own signature (without the lock, entries were lost in 3 of
    16 trials and an index entry could name another signature's code)."""
    import os
    import pickle
    import subprocess
    import sys
    import time

    (tmp_path / "racemod.py").write_text(
        "from numba import njit\n\n@njit(cache=True)\ndef work(x):\n    s = x[0]\n"
        "    for i in range(1, x.shape[0]):\n        s += x[i]\n    return s\n")
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    go = time.time() + 4.0
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, str(tmp_path), str(k), str(go)], env=env,
                              stderr=subprocess.PIPE) for k in range(4)]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert all(p.returncode == 0 for p in procs), b"\n".join(errs).decode()[-2000:]
    (index,) = list(cache_dir.rglob("*.nbi"))
    with open(index, "rb") as fh:
        pickle.load(fh)
        _, overloads = pickle.loads(fh.read())
    assert len(overloads) == 4
    from numba.core.typing.templates import Signature

    sys.path.insert(0, str(tmp_path))
    try:
        for key, name in overloads.items():
            payload = pickle.loads((index.parent / name).read_bytes())
            fields = payload[1] if len(payload) == 2 else payload    # (stamp, reduced result) or the result
            sigs = [v for v in fields if isinstance(v, Signature)]
            assert sigs and tuple(sigs[0].args) == tuple(key[0].args if isinstance(key[0], Signature) else key[0])
    finally:
        sys.path.remove(str(tmp_path))


def _by_address_example():
    from typing import NamedTuple

    from numba import typeof

    from powerbalance._numba_compat import native_caller

    class Work(NamedTuple):
        a: np.ndarray
        b: np.ndarray

    w = Work(np.arange(3.0), np.zeros(3))
    argtypes = (typeof(w), types.float64, types.int64)
    restype = types.Tuple((types.int64, types.boolean))

    @njit(restype(*argtypes), _nrt=False)
    def kernel(w, x, k):
        w.b[0] = w.a[1] * x
        return k + 1, x > 0.0

    return w, kernel, argtypes, restype, native_caller("kernel", lambda: (argtypes, restype))


def test_a_kernel_called_by_its_address_gives_the_direct_call():
    """``native_caller``/``native_address``: numba's calling convention through a raw address (the compiled
    engine's loop calls its kernels so); literal arguments are cast to the compiled types."""
    from numba import typeof

    from powerbalance._numba_compat import native_address

    w, kernel, argtypes, restype, call = _by_address_example()
    addr, got = native_address(kernel, argtypes)
    assert got == restype and isinstance(addr, int) and addr != 0

    @njit(types.float64(typeof(w), types.int64), _nrt=False)
    def loop(w, addr):
        s = 0.0
        for i in range(4):
            k, ok = call(addr, (w, 0.5 * i, 2))          # 2: a literal, cast to int64
            if ok:
                s += k + w.b[0]
        return s

    assert loop(w, addr) == sum(3 + 1.0 * 0.5 * i for i in range(1, 4))


def test_a_call_with_other_types_than_compiled_is_a_typing_error_naming_the_kernel():
    import pytest
    from numba import typeof
    from numba.core.errors import TypingError

    w, kernel, argtypes, restype, call = _by_address_example()

    @njit
    def wrong(w, addr):
        k, ok = call(addr, (w, 1, 2))                    # an int where the kernel takes a float64
        return k

    with pytest.raises(TypingError, match=r"kernel called with 3 arguments.*argument 1: int64 \(compiled for float64\)"):
        wrong(w, 0)
    assert typeof(w) == argtypes[0]


_NAMER = """
import powerbalance
from numba import njit

@njit
def same(x):
    return x + 1.0

same(1.0)
(cres,) = same.overloads.values()
print(cres.fndesc.llvm_func_name)
"""


def test_each_process_numbers_its_functions_from_an_offset_of_its_own():
    """numba's counter of compiled functions continues at a random offset once powerbalance is imported: the
    same function compiled first in two processes gets two symbol names (with numba's counter both get one,
    and a process loading both from the cache runs one body for both, numba issue #10486)."""
    import subprocess
    import sys

    from numba.core.bytecode import FunctionIdentity

    from powerbalance._numba_compat import distinct_function_ids

    assert getattr(FunctionIdentity._unique_ids, "__powerbalance__", False)    # installed by the import
    before = next(FunctionIdentity._unique_ids)
    assert distinct_function_ids()                                               # idempotent
    assert next(FunctionIdentity._unique_ids) == before + 1
    names = {subprocess.run([sys.executable, "-c", _NAMER], capture_output=True, text=True, check=True,
                            timeout=300).stdout.strip() for _ in range(2)}
    assert len(names) == 2 and all(n.startswith("_ZN8__main__4same") for n in names)
