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
"""

from __future__ import annotations

import sys

__all__ = ["cache_compile_result", "cache_wrapper_address", "direct_entry", "import_numba_lean"]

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
    """
    try:
        cres = disp.get_compile_result(sig)
        lookup = disp.get_compile_result
        if getattr(cres, "fndesc", None) is None or getattr(cres, "library", None) is None:
            return False
    except Exception:  # numba internals moved: keep numba's own lookup
        return False

    def get_compile_result(other):
        return cres if other == sig else lookup(other)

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
