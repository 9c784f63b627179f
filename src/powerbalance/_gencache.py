"""Generated source files keyed by content, so numba's disk cache can keep what is compiled from them.

numba caches a function only when its source is a real file; the compiled
engine's model code (:mod:`powerbalance.fast`) and the allocation-free variants
of user functions (:mod:`powerbalance._into`) are generated at run time, so
each is written once to a file named by the hash of its text and of every
global it uses (:func:`fingerprint`), and compiled from there with
``cache=True``: a later process finds both the file and numba's entry.
"""

from __future__ import annotations

import inspect
import os

import numpy as np

__all__ = ["CACHE_FORMAT", "cache_root", "distinct_name", "fingerprint", "generated_file"]


#: the flags of a code object that change what it does (``co_flags`` also carries ``CO_OPTIMIZED``,
#: ``CO_NEWLOCALS`` and the ``__future__`` features, which numba rewrites: see :func:`_code_key`)
_CODE_FLAGS = (inspect.CO_VARARGS | inspect.CO_VARKEYWORDS | inspect.CO_NESTED | inspect.CO_GENERATOR
               | inspect.CO_COROUTINE | inspect.CO_ITERABLE_COROUTINE | inspect.CO_ASYNC_GENERATOR)


def _code_key(code) -> str:
    """A text of a code object that is the same in every process (``marshal.dumps`` is not: it records
    which objects happen to be shared, measured to differ for the same source compiled in two processes).

    Of ``co_flags`` only :data:`_CODE_FLAGS` count: numba sets a jitted function's ``co_flags`` to
    ``CO_NEWLOCALS`` alone, for good, the first time the dispatcher is called under a profiler or tracer
    (measured with numba 0.68 on Python 3.11: 0x1000003 -> 0x2 after one call under ``cProfile``), which
    otherwise gave the loop a new key -- the default call then ran on scipy, and ``engine="fast"`` compiled
    its model again.
    """
    consts = [_code_key(c) if hasattr(c, "co_code") else repr(c) for c in code.co_consts]
    return "|".join([code.co_code.hex(), repr(code.co_names), repr(code.co_varnames), repr(code.co_freevars),
                     repr(code.co_cellvars), str(code.co_argcount), str(code.co_flags & _CODE_FLAGS), *consts])


def fingerprint(obj, _depth: int = 0) -> str:
    """What a global of the generated code contributes to its cache key (code and data, not identity).

    A function counts by its code, its defining file's stamp, the numeric globals it reads, and the values
    its closure captures and its defaults hold (numba compiles those in as constants: two closures of one
    factory differ only there); a captured function by its own fingerprint, three levels deep at most.
    """
    import hashlib

    if isinstance(obj, np.ndarray):
        return f"array{obj.dtype}{obj.shape}:{hashlib.sha256(np.ascontiguousarray(obj).tobytes()).hexdigest()}"
    if isinstance(obj, (bool, int, float, complex, str, bytes, type(None), np.generic)):
        return repr(obj)
    py = getattr(obj, "py_func", obj)
    code = getattr(py, "__code__", None)
    if code is not None:
        parts = [str(getattr(py, "__module__", "") or ""), py.__qualname__, hashlib.sha256(_code_key(code).encode()).hexdigest()]
        try:      # an edit anywhere in the defining file (a helper it calls) changes the key too
            st = os.stat(inspect.getfile(py))
            parts.append(f"{st.st_mtime_ns}:{st.st_size}")
        except (TypeError, OSError):
            pass
        for name in code.co_names:             # the values of the globals it reads (constants, other functions)
            g = getattr(py, "__globals__", {}).get(name)
            if isinstance(g, (np.ndarray, bool, int, float)) and not isinstance(g, type):
                parts.append(f"{name}={fingerprint(g)}")
        held = []
        for name, cell in zip(code.co_freevars, getattr(py, "__closure__", None) or ()):
            try:
                held.append((name, cell.cell_contents))
            except ValueError:                 # a cell not filled yet
                pass
        held += [(f"default{i}", d) for i, d in enumerate(getattr(py, "__defaults__", None) or ())]
        held += sorted((getattr(py, "__kwdefaults__", None) or {}).items())
        for name, value in held:
            parts.append(f"{name}:={fingerprint(value, _depth + 1) if _depth < 3 else type(value).__qualname__}")
        return "|".join(parts)
    return type(obj).__qualname__


#: Part of every generated file's key: bump it when the way the file is written or loaded changes.
CACHE_FORMAT = "pbfast-5"


def cache_root() -> str:
    """The directory of the generated files: ``NUMBA_CACHE_DIR``'s ``powerbalance-fast/`` when that is set,
    else ``~/.cache/powerbalance/fast`` (``XDG_CACHE_HOME`` honoured)."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        return os.path.join(base, "powerbalance-fast")
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "powerbalance", "fast")


def generated_file(src: str, globals_: dict) -> str | None:
    """Write the generated source to a file keyed by its content and its globals, for numba's disk cache.

    numba caches a function only if its source is a real file. The key covers
    the generated text, every global it uses (the user's functions by their
    byte code, defining file's stamp and the constants they read; arrays by
    content), and the versions of numba, numpy and powerbalance, so a model seen
    before (in any process) loads its compiled entry point instead of compiling
    it (BENCHMARKS.md, "cold start"). The directory is ``NUMBA_CACHE_DIR``'s
    ``powerbalance-fast/`` when that is set, else ``~/.cache/powerbalance/fast``
    (``XDG_CACHE_HOME`` honoured); None (no disk cache) if it cannot be written.
    """
    import hashlib

    import numba

    from . import __version__
    from .io import write_atomic

    h = hashlib.sha256()
    for part in (CACHE_FORMAT, src, numba.__version__, np.__version__, __version__,
                 *(f"{k}:{fingerprint(v)}" for k, v in sorted(globals_.items()))):
        h.update(part.encode())
        h.update(b"\0")
    root = cache_root()
    path = os.path.join(root, f"pbfast_{h.hexdigest()[:32]}.py")
    try:
        if not os.path.exists(path):
            os.makedirs(root, exist_ok=True)
            write_atomic(path, src.encode())
    except OSError:
        return None
    return path


def distinct_name(func, text: str, path: str | None):
    """Give ``func``, defined by the generated ``text`` (written to ``path``), a qualified name of its own.

    numba names a compiled function's machine code by its module, qualified name and a counter of the
    process that compiled it, and one process loading two cache entries compiled elsewhere under the same
    name runs one body for both (numba issue #10486). Every generated model is ``model`` in the same
    module, and processes that compile in the same order give it the same counter: measured, a DREM run
    after a G+D model was loaded returned its initial estimate with status 0. The name gets the digest of
    the file (of ``text`` where there is no file), which differs wherever the code does.
    """
    import hashlib

    digest = (os.path.basename(path)[len("pbfast_"):-len(".py")] if path
              else hashlib.sha256(text.encode()).hexdigest()[:32])
    func.__qualname__ = f"{func.__qualname__}_{digest[:20]}"
    return func
