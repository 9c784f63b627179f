"""The one place that relies on numba internals (measured reasons below; ``tests/test_numba_compat.py`` and
``tests/test_import_cost.py`` break if they move).

Passing a compiled function as a first-class function argument (``numba.types.FunctionType``)
makes numba derive its address at every call of the receiving function: a compile-result and
symbol lookup, measured 0.2 ms in the compiled engine's driver and 127 us per call for an online
estimator kernel taking ``G`` that way (against ~5 us for the kernel's work). Numba's documented
Wrapper Address Protocol lets an object provide that address through ``__wrapper_address__``;
the address of a dispatcher's compiled wrapper is obtained here with the private
``numba.experimental.function_type._get_wrapper_address`` once, and cached on the dispatcher.

One behaviour of numba is worked around here as well (:func:`import_numba_lean`, issue 11): the first
use of numba's CPU target in a process (compiling a function, or loading one from the disk cache)
imports ``numba.np.arraymath``, whose import-time BLAS check ``import scipy.linalg.cython_blas``
executes the whole ``scipy.linalg`` package (and through it ``scipy._lib._array_api``, ``numpy.f2py``,
``numpy.testing``, ...): measured 0.19 s of the 1.0 s a fresh ``circuit.simulate("gd")`` took, for a
check that needs one extension module. Nothing in numba is patched: the extension module is loaded by
itself for the duration of that import, then taken out of ``sys.modules`` again, so that a later
``import scipy.linalg`` (by the user, or by numba when it compiles a function that calls BLAS) runs
the package normally. If numba moves the check, ``scipy.linalg`` is imported as before (only slower);
``tests/test_import_cost.py`` fails.

One method of numba is wrapped (:func:`lock_cache_writes`): numba's on-disk cache keeps, per function, an
index (signature -> data file) and numbered data files, and ``IndexDataCacheFile.save`` reads the index,
picks the first free number and writes index and data with no lock between processes. Two processes
compiling two signatures of one function into an empty cache (the test run's two workers; a user's
parallel study on a fresh install) can both pick number 1: the index then names one signature and the
data file holds the other's machine code, which a later process loads and calls with the wrong types
(numba issue #10128). Measured: 3 of 16 trials of four processes lost an index entry, and a test run
ended in a heap corruption (``corrupted size vs. prev_size``). The wrapper holds an exclusive file lock
on the cache directory for the duration of the original method; nothing else changes.
``tests/test_numba_compat.py`` fails if numba renames the method.

The compiled engine's kernels are compiled with LLVM's pipeline at level 2 instead of numba's 3
(:func:`llvm_opt`): measured ~22 % less CPU time for their first compile, and warm runs within the machine's
noise. numba builds each pass pipeline from ``numba.config.OPT`` (what ``NUMBA_OPT`` sets) when it compiles,
so the value is lowered around those compiles only; ``tests/test_numba_compat.py`` fails if numba stops reading
it there (the compile inside ``llvm_opt(0)`` then keeps no more stack slots than one at level 3).

numba's counter of compiled functions is started at a random offset in each process
(:func:`distinct_function_ids`): numba names a function's machine code by its module, qualified name and
that counter, and one process loading two cache entries with the same name, compiled in different
processes, runs one body for both (numba issue #10486). Two processes that compile in the same order give a
function the same number; measured: a DREM run after a G+D model was loaded returned its initial estimate
with status 0 (the generated models also get names of their own, :func:`powerbalance._gencache.distinct_name`;
the offset covers the user's functions linked into them, e.g. closures of one factory). Only the numbers
change; ``tests/test_numba_compat.py`` fails if numba moves the counter.

A compiled function calls another by its address (:func:`native_caller`, :func:`native_address`): numba links
every function a compiled function calls into the caller's LLVM module and optimises the whole again, so the
compiled engine's loop re-optimised the code of every kernel it calls (~3/4 of its ~47 000 instructions: 21 s
of its first compile) and could only be compiled after them. Called by address (numba's calling convention, the
way numba itself calls a first-class function's compiled entry), each kernel is compiled and cached on its own,
in any order or process. numba's first-class function arguments do the same but type their signature again at
every call (measured 78 us per call for a kernel taking named tuples of arrays). A call by address passes its
arguments flattened (each array 7 words), which LLVM can no longer trim to what the callee reads: 99 ns for a
call passing four named tuples of nine arrays, against 4 ns with the tuples stored once in the caller's frame
and passed as one address (:func:`native_pin`, :func:`native_unpin`).
"""

from __future__ import annotations

import contextlib
import sys

__all__ = ["cache_compile_result", "cache_wrapper_address", "direct_entry", "distinct_function_ids", "import_numba_lean",
           "llvm_opt", "lock_cache_writes", "native_address", "native_caller", "native_pin", "native_unpin"]

_BLAS = "scipy.linalg.cython_blas"
#: the extension module loaded by :func:`import_numba_lean` (kept alive: it is the one scipy gets again later)
_KEPT: list = []


def import_numba_lean() -> None:
    """Import ``numba.np.arraymath`` (what numba's first compile or cache load imports) without ``scipy.linalg``.

    Does nothing beyond the import when ``scipy.linalg`` is imported already, or when anything fails
    (scipy missing, an unexpected layout): numba then finds its BLAS its own way.
    """
    if "numba.np.arraymath" in sys.modules:
        return
    mod = None
    if "scipy.linalg" not in sys.modules and _BLAS not in sys.modules:
        try:
            mod = _load_cython_blas()
        except Exception:  # any surprise: let numba import scipy.linalg itself
            mod = None
    try:
        import numba.np.arraymath  # noqa: F401  (runs numba's BLAS check with the module at hand)
    finally:
        if mod is not None and sys.modules.get(_BLAS) is mod and "scipy.linalg" not in sys.modules:
            del sys.modules[_BLAS]


class _OffsetIds:
    """numba's counter of function identities, from ``start`` (see :func:`distinct_function_ids`)."""

    __powerbalance__ = True

    def __init__(self, start: int):
        import itertools

        self._count = itertools.count(start)

    def __iter__(self):
        return self

    def __next__(self) -> int:
        return next(self._count)


def distinct_function_ids() -> bool:
    """Continue numba's counter of compiled functions at a random offset of this process; False if numba
    moved it. Idempotent.

    The offset is a multiple of 2**20 drawn from 2**40 values, above every number handed out already: two
    processes compiling fewer than 2**20 functions each share a number with probability 2**-40.
    """
    try:
        from numba.core.bytecode import FunctionIdentity

        ids = FunctionIdentity._unique_ids
    except Exception:  # numba internals moved: keep its counter
        return False
    if getattr(ids, "__powerbalance__", False):
        return True
    import secrets

    used = next(ids)
    FunctionIdentity._unique_ids = _OffsetIds(used + 1 + (secrets.randbits(40) << 20))
    return True


def _load_cython_blas():
    """``scipy.linalg.cython_blas`` loaded from its file and registered, without running ``scipy.linalg``."""
    import importlib.machinery
    import importlib.util
    import os

    import scipy

    finder_args = (importlib.machinery.ExtensionFileLoader, importlib.machinery.EXTENSION_SUFFIXES)
    for base in scipy.__path__:
        spec = importlib.machinery.FileFinder(os.path.join(base, "linalg"), finder_args).find_spec(_BLAS)
        if spec is not None:
            mod = importlib.util.module_from_spec(spec)
            sys.modules[_BLAS] = mod
            try:
                spec.loader.exec_module(mod)
            except BaseException:
                sys.modules.pop(_BLAS, None)
                raise
            _KEPT.append(mod)
            return mod
    return None


@contextlib.contextmanager
def llvm_opt(level: int):
    """Compile with LLVM's optimisation pipeline at ``level`` (``NUMBA_OPT``'s scale) inside the block.

    Lowers ``numba.config.OPT`` (what ``NUMBA_OPT`` sets) for the duration, never raises it: a process run with
    ``NUMBA_OPT`` below ``level``, or ``max``, keeps its setting. Nothing is changed if numba moved it. The
    setting is the process's: a compile in another thread during the block gets the level too.
    """
    from numba.core import config

    old = getattr(config, "OPT", None)
    try:
        lower = isinstance(old, int) and not getattr(old, "is_opt_max", False) and old > level
        new = type(old)(level) if lower else None
    except Exception:  # numba moved its setting: compile at the process's own level
        new = None
    if new is None:
        yield
        return
    config.OPT = new
    try:
        yield
    finally:
        config.OPT = old


def cache_wrapper_address(disp, sig) -> bool:
    """Give ``disp`` a ``__wrapper_address__`` for ``sig``; False (numba's own lookup kept) if numba moved it."""
    try:
        from numba.experimental.function_type import _get_wrapper_address

        addr = _get_wrapper_address(disp, sig)
    except Exception:  # numba internals moved: keep numba's own (slower) lookup
        return False
    disp.__wrapper_address__ = lambda: addr
    return True


def cache_compile_result(disp, sig) -> bool:
    """Answer ``disp.get_compile_result(sig)`` from a cache; False (numba's own lookup kept) if numba moved it.

    Why: a first-class function argument is unboxed at every call of the receiving function with
    ``numba.experimental.function_type._get_jit_address(disp, sig)``, which ignores ``__wrapper_address__``
    and asks the dispatcher for its compile result (typing the signature's return type again: measured
    ~10 us of the ~18 us it costs a run of the compiled engine). The result for ``sig`` cannot change once
    compiled (an explicit signature, never recompiled); every other signature goes to numba's method.
    The address it then asks the library for (``get_pointer_to_function``, an LLVM symbol lookup: measured
    9 us a call) is kept too: a finalized library's symbols do not move.
    """
    try:
        cres = disp.get_compile_result(sig)
        lookup = disp.get_compile_result
        library = cres.library
        if getattr(cres, "fndesc", None) is None or not callable(getattr(library, "get_pointer_to_function", None)):
            return False
    except Exception:  # numba internals moved: keep numba's own lookup
        return False

    def get_compile_result(other):
        return cres if other is sig or other == sig else lookup(other)

    if getattr(library, "_powerbalance_addresses", None) is None:     # (an empty memo is wrapped already)
        find, found = library.get_pointer_to_function, {}

        def get_pointer_to_function(name):
            addr = found.get(name)
            if addr is None:
                addr = find(name)
                if addr:
                    found[name] = addr
            return addr

        try:
            library.get_pointer_to_function = get_pointer_to_function
            library._powerbalance_addresses = found
            library._powerbalance_lookup = find
        except (AttributeError, TypeError):  # a library without instance attributes: numba's lookup every time
            pass
    disp.get_compile_result = get_compile_result
    return True


def direct_entry(disp):
    """The compiled entry of ``disp``'s one explicit signature, called without the dispatcher's type resolution;
    ``disp`` itself if numba moved it.

    Why: the dispatcher types every argument at every call, and a named tuple's fields are typed in Python,
    not by the C fast path it uses for arrays: measured 45-55 us a run of the compiled loop, whose arguments
    are named tuples of ~80 arrays (:mod:`powerbalance.compiled.layout`), ~2 % of a 2.5 ms run. The entry
    does not check its arguments' types: the caller must pass exactly the types of that signature (the loop's
    are fixed by the code that builds them; ``tests/test_engine_layout.py`` checks that they do not vary
    between models). The first call of a run goes through the dispatcher (:func:`powerbalance.compiled.driver._driver`).
    """
    try:
        (sig,) = disp.signatures
        entry = disp.overloads[sig].entry_point
    except Exception:  # numba internals moved (or several signatures): keep the dispatcher
        return disp
    return entry if callable(entry) else disp


#: name of the lock file :func:`lock_cache_writes` creates in each numba cache directory it writes to
CACHE_LOCK_NAME = ".powerbalance-cache.lock"


def lock_cache_writes() -> bool:
    """Serialise numba's cache writes across processes (see the module's docstring); False if numba moved them.

    ``numba.core.caching.IndexDataCacheFile.save(key, data)`` is replaced by a wrapper that takes an exclusive
    ``flock`` (``msvcrt.locking`` on Windows) on ``CACHE_LOCK_NAME`` in the cache directory, then calls the
    original. Idempotent. A directory where the lock file cannot be created is written without the lock, as
    numba does.
    """
    try:
        from numba.core.caching import IndexDataCacheFile

        original = IndexDataCacheFile.save
    except Exception:  # numba internals moved: keep numba's own (unlocked) writes
        return False
    if getattr(original, "__powerbalance_locked__", False):
        return True

    def save(self, key, data):
        with _directory_lock(getattr(self, "_cache_path", None)):
            return original(self, key, data)

    save.__powerbalance_locked__ = True
    save.__wrapped__ = original
    save.__doc__ = original.__doc__
    IndexDataCacheFile.save = save
    return True


class _directory_lock:
    """Context manager: an exclusive lock on ``CACHE_LOCK_NAME`` in ``path`` (no lock if it cannot be had)."""

    def __init__(self, path):
        self._path = path
        self._fd = None

    def __enter__(self):
        import os

        if not self._path:
            return self
        try:
            self._fd = os.open(os.path.join(self._path, CACHE_LOCK_NAME), os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            return self
        try:
            _lock_fd(self._fd, True)
        except OSError:
            os.close(self._fd)
            self._fd = None
        return self

    def __exit__(self, *exc):
        import os

        if self._fd is not None:
            try:
                _lock_fd(self._fd, False)
            finally:
                os.close(self._fd)
                self._fd = None
        return False


def _lock_fd(fd: int, lock: bool) -> None:
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        msvcrt.locking(fd, msvcrt.LK_LOCK if lock else msvcrt.LK_UNLCK, 1)
        return
    fcntl.flock(fd, fcntl.LOCK_EX if lock else fcntl.LOCK_UN)


def native_address(disp, argtypes) -> tuple[int, object]:
    """``(address, return type)`` of ``disp`` compiled (or loaded from numba's cache) for exactly ``argtypes``:
    the entry that :func:`native_caller` calls. Raises ``RuntimeError`` if numba moved what this reads."""
    argtypes = tuple(argtypes)
    if argtypes not in disp.overloads:      # a dispatcher with explicit signatures compiles nothing more
        disp.compile(argtypes)
    try:
        cres = disp.overloads[argtypes]
        addr = cres.library.get_pointer_to_function(cres.fndesc.llvm_func_name)
        restype = cres.signature.return_type
    except Exception as exc:  # numba internals moved
        raise RuntimeError(f"the compiled entry of {disp.py_func.__name__} cannot be found: {exc}") from exc
    if not isinstance(addr, int) or addr == 0:
        raise RuntimeError(f"the compiled entry of {disp.py_func.__name__} has no address")
    return addr, restype


def native_caller(name: str, signature):
    """An intrinsic ``call(address, args)`` calling the compiled function at ``address`` (from
    :func:`native_address`) with the tuple ``args``, in numba's calling convention.

    ``signature()`` gives ``(argument types, return type)`` of the compiled function (called when a caller is
    typed, not before: the types may come from modules that import this one's users). The call's argument types
    must be those, up to literal values (cast here): anything else is a ``TypingError`` naming ``name``, since a
    function called with other types than it was compiled for would read its arguments wrongly.
    """
    from numba.core import cgutils, types
    from numba.extending import intrinsic

    @intrinsic
    def call(typingctx, address, args):
        if not isinstance(address, types.Integer) or not isinstance(args, types.BaseTuple):
            return None
        argtypes, restype = signature()
        argtypes = tuple(argtypes)
        _require_types(args.types, argtypes, f"{name} called with {{got}} arguments, compiled for {{want}}",
                       "argument {i}: {g} (compiled for {e})")

        def codegen(context, builder, sig, llargs):
            vals = _cast_elements(context, builder, llargs[1], args.types, argtypes)
            fnty = context.call_conv.get_function_type(restype, argtypes)
            fnptr = builder.inttoptr(llargs[0], fnty.as_pointer())
            status, res = context.call_conv.call_function(builder, fnptr, restype, argtypes, vals)
            with cgutils.if_unlikely(builder, status.is_error):
                context.call_conv.return_status_propagate(builder, status)
            return res

        return restype(address, args), codegen

    call.__name__ = f"call{name}"
    return call


def _require_types(given, want, head: str, item: str) -> None:
    """``TypingError`` unless ``given`` (a call's or a pin's element types) are ``want`` up to literal values;
    ``head`` and ``item`` format the message (``{got}``/``{want}`` counts; ``{i}``, ``{g}``, ``{e}`` per element)."""
    from numba.core import types
    from numba.core.errors import TypingError

    got = tuple(types.unliteral(t) for t in given)
    if got != tuple(want):
        diff = [item.format(i=i, g=g, e=e) for i, (g, e) in enumerate(zip(got, want)) if g != e]
        raise TypingError(head.format(got=len(got), want=len(want)) + ": "
                          + ("; ".join(diff) or "the counts differ"))


def _cast_elements(context, builder, tup, given, want) -> list:
    """The elements of the LLVM tuple ``tup`` (numba types ``given``) cast to ``want`` (literal -> plain)."""
    from numba.core import cgutils

    vals = cgutils.unpack_tuple(builder, tup, len(want))
    return [context.cast(builder, v, t, e) for v, t, e in zip(vals, given, want)]


def native_pin(name: str, types_of):
    """An intrinsic ``pin(values) -> int64``: the tuple ``values`` stored in the calling function's stack frame
    and its address, valid until that function returns; read back with :func:`native_unpin`.

    ``types_of()`` gives the tuple's element types (up to literal values, cast here); others are a
    ``TypingError`` naming ``name``.
    """
    from numba.core import cgutils, types
    from numba.extending import intrinsic

    @intrinsic
    def pin(typingctx, values):
        if not isinstance(values, types.BaseTuple):
            return None
        want = tuple(types_of())
        _require_types(values.types, want, f"{name}: pinned {{got}} values, expected {{want}}",
                       "element {i}: {g} (expected {e})")
        target = types.Tuple(want)

        def codegen(context, builder, sig, args):
            vals = _cast_elements(context, builder, args[0], values.types, want)
            packed = context.make_tuple(builder, target, vals)
            slot = cgutils.alloca_once_value(builder, packed)
            return builder.ptrtoint(slot, context.get_value_type(types.int64))

        return types.int64(values), codegen

    pin.__name__ = f"pin{name}"
    return pin


def native_unpin(name: str, types_of):
    """An intrinsic ``unpin(address)``: the tuple of ``types_of()`` stored at ``address`` by :func:`native_pin`
    (the caller's frame must still be live: the function reading it is called from there)."""
    from numba.core import types
    from numba.extending import intrinsic

    @intrinsic
    def unpin(typingctx, address):
        if not isinstance(address, types.Integer):
            return None
        target = types.Tuple(tuple(types_of()))

        def codegen(context, builder, sig, args):
            ptr = builder.inttoptr(args[0], context.get_value_type(target).as_pointer())
            return builder.load(ptr)

        return target(address), codegen

    unpin.__name__ = f"unpin{name}"
    return unpin
