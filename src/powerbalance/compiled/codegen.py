"""Code generation: the source of the generated model, the user functions it calls, and their probes."""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
from numba import njit
from numba.core.errors import NumbaError
from numba.core.registry import CPUDispatcher

from .._gencache import distinct_name as _distinct_name
from .._gencache import generated_file as _generated_file
from .._into import into_variant
from .status import FastCompileError

try:   # numba's refusal of a construct it cannot compile (an import inside the function, ...): not a NumbaError
    from numba.core.errors import UnsupportedBytecodeError as _Unsupported
except ImportError:  # pragma: no cover - older numba
    _Unsupported = NumbaError


# ----------------------------------------------------------------------------
# Build time: compile and probe the user's functions, generate the model code
# ----------------------------------------------------------------------------
def _label(func) -> str:
    py = getattr(func, "py_func", func)
    mod = getattr(py, "__module__", None)
    qn = getattr(py, "__qualname__", None) or type(py).__name__
    return f"{mod}.{qn}" if mod else qn


def _compile_error(name, func, exc) -> FastCompileError:
    lines = [ln.strip() for ln in str(exc).strip().splitlines()]
    detail = next((ln for ln in lines if ln and not ln.startswith("Failed in")), type(exc).__name__)
    return FastCompileError(
        f"engine='fast': {name} ({_label(func)}) cannot be compiled with numba: {detail} "
        f"Make it numba-compilable (e.g. decorate it with @numba.njit and use numpy only), "
        f"or run this model with engine='scipy' (powerbalance.simulate)."
    )


def _as_dispatcher(name: str, func: Callable):
    if isinstance(func, CPUDispatcher):
        return func
    if not callable(func):
        raise FastCompileError(f"engine='fast': {name}: expected a callable, got {type(func).__name__}")
    try:
        return njit(func)
    except Exception as exc:  # njit refuses some callables outright (classes, builtins)
        raise _compile_error(name, func, exc) from exc


def _probe(name: str, disp, args) -> np.ndarray:
    """Compile ``disp`` for ``args`` by calling it; return its value as an array."""
    try:
        out = disp(*args)
    except (NumbaError, _Unsupported) as exc:
        raise _compile_error(name, disp, exc) from exc
    except Exception as exc:
        raise FastCompileError(
            f"engine='fast': {name} ({_label(disp)}) raised {type(exc).__name__} at the initial point: {exc}"
        ) from exc
    arr = np.asarray(out)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise FastCompileError(f"engine='fast': {name} ({_label(disp)}) returned {arr.dtype}; expected real numbers")
    return arr


def _probes(args: tuple) -> list[tuple]:
    """``args`` and three seeded perturbations of it (the points where a rewritten function is checked)."""
    rng = np.random.default_rng(20261213)
    out = [args]
    for _ in range(3):
        pert = []
        for a in args:
            if isinstance(a, np.ndarray):
                pert.append(a * (1.0 + 0.1 * rng.standard_normal(a.shape)) + 0.5 * rng.standard_normal(a.shape))
            else:
                pert.append(float(a) + abs(rng.standard_normal()))
        out.append(tuple(pert))
    return out


class _Codegen:
    """Source lines of generated functions and the dispatchers they call (as globals)."""

    def __init__(self):
        self.lines: list[str] = []
        self.globals: dict = {"np": np}
        self._names: dict = {}
        self._into: dict = {}
        self._scratch: dict = {}
        self._flat: dict = {}
        self.scratch_size = 0
        #: a call in the generated code returns a new array (no allocation-free variant): the model then
        #: needs numba's reference counting to free it
        self.allocating = False

    def scratch(self, key, size: int) -> int:
        """Offset (from ``_SCR0``, the end of the work array's fixed layout) of a buffer of ``size`` floats."""
        if key not in self._scratch:
            self._scratch[key] = self.scratch_size
            self.scratch_size += int(size)
        return self._scratch[key]

    def buffer(self, key, size: int) -> str:
        """Source of the flat scratch buffer ``key`` of ``size`` floats (a slice of ``_S``, the work array).

        Never reshaped: a ``reshape`` anywhere in the model function costs ~50 ns
        per call of it (measured), more than the allocation it would save.
        """
        o = self.scratch(key, size)
        return f"_S[_SCR0 + {o}:_SCR0 + {o + int(size)}]"

    def ix(self, var: str, *idx: str) -> str:
        """Source of ``var[idx]``, row-major flattened when ``var`` holds a flat buffer of a matrix value."""
        shape = self._flat.get(var)
        if shape is None or len(idx) == 1:
            return f"{var}[{', '.join(idx)}]"
        flat = f"({idx[0]})"
        for i, nk in zip(idx[1:], shape[1:]):
            flat = f"({flat} * {int(nk)} + {i})"
        return f"{var}[{flat}]"

    def value(self, var: str, label: str, disp, args: str, probes, val: np.ndarray, indent: int = 1):
        """Emit ``var = disp(args)``; allocation-free through :func:`~powerbalance._into.into_variant` when it applies.

        ``probes``: argument tuples at which a rewritten variant must agree with ``disp``;
        ``val``: ``disp``'s value at the first of them. Returns True if the call is allocation-free.
        """
        key = id(disp)
        if val.ndim >= 1 and val.size and key not in self._into:
            # the entry keeps ``disp`` alive: keyed by ``id``, a freed dispatcher's id could be reused by the
            # next function's, which would then be handed this one's variant and buffer
            self._into[key] = (disp, into_variant(disp, probes, val.shape))
        into = self._into.get(key, (None, None))[1]
        self._flat.pop(var, None)
        if into is None:
            self.allocating |= val.ndim >= 1
            self.emit(f"{var} = {self.fn(label, disp)}({args})", indent)
            return False
        if val.ndim > 1:
            self._flat[var] = val.shape
        self.emit(f"{var} = {self.buffer(key, val.size)}", indent)
        self.emit(f"{self.fn(label + '__into', into)}({args}, {var})", indent)
        return True

    def fn(self, label: str, disp) -> str:
        key = id(disp)
        if key not in self._names:
            nm = f"_f{len(self._names)}_{label}"
            self._names[key] = nm
            self.globals[nm] = disp
        return self._names[key]

    def const(self, name: str, value):
        self.globals[name] = value
        return name

    def emit(self, line: str, indent: int = 1):
        self.lines.append("    " * indent + line)

    def copy(self, dst: str, offset, var: str, arr: np.ndarray, sign: float = 1.0, indent: int = 1):
        """``dst[offset + i] = sign * var.ravel()[i]`` for a value shaped like ``arr``."""
        sg = "" if sign == 1.0 else f"{sign!r} * "
        if arr.ndim == 0:
            self.emit(f"{dst}[{offset}] = {sg}{var}", indent)
        elif arr.ndim == 1:
            self.emit(f"for _i in range({arr.shape[0]}):", indent)
            self.emit(f"{dst}[{offset} + _i] = {sg}{var}[_i]", indent + 1)
        elif arr.ndim == 2:
            self.emit(f"for _i in range({arr.shape[0]}):", indent)
            self.emit(f"for _j in range({arr.shape[1]}):", indent + 1)
            self.emit(f"{dst}[{offset} + _i * {arr.shape[1]} + _j] = {sg}{self.ix(var, '_i', '_j')}", indent + 2)
        else:
            raise FastCompileError(f"engine='fast': cannot use a {arr.ndim}-d value here")

    @staticmethod
    def scalar(var: str, arr: np.ndarray) -> str:
        if arr.size != 1:
            raise FastCompileError(f"engine='fast': expected a scalar, got shape {arr.shape}")
        return var if arr.ndim == 0 else f"{var}[{', '.join('0' * arr.ndim)}]"

    def compile(self, names, inline=(), signatures=None):
        """Exec the source; njit the functions in ``names`` (dependency order), eagerly for ``signatures``.

        Without reference counting (see ``_hot``) unless a call in the code
        returns a new array, or the code does not compile so (then with it).

        Every function the code calls must already be compiled, with reference
        counting, for the argument types of the call (float64 scalars and
        contiguous float64 vectors: :func:`_probe` and
        :func:`~powerbalance._into.into_variant` do that): one compiled for the
        first time from code without counting inherits that setting, and if it
        allocates, the failed compile leaves its dispatcher unusable for the
        rest of the process.
        """
        src = "\n".join(self.lines)
        signatures = signatures or {}
        disk = {"on": True}

        def build(nrt):
            # one file (hence one disk-cache entry) per reference-counting setting: numba's cache index does
            # not record it, and code compiled with counting must never be loaded into a dispatcher without it
            text = f"{src}\n# _nrt = {nrt.get('_nrt', True)}\n"
            path = _generated_file(text, self.globals) if disk["on"] else None
            ns = dict(self.globals)
            # numba rebuilds a cached function's environment by importing its module: name a real one
            ns["__name__"] = __name__
            exec(compile(text, path or "<powerbalance.fast generated>", "exec"), ns)
            out = {}
            cache = {"cache": True} if path else {}
            for nm in names:  # the functions share ``ns`` as globals: each sees the others' dispatchers
                if nm in inline:
                    out[nm] = njit(inline="always", **nrt)(ns[nm])
                elif nm in signatures:      # the entry point: cached on disk with the generated file
                    out[nm] = njit(signatures[nm], **nrt, **cache)(_distinct_name(ns[nm], text, path))
                else:
                    out[nm] = njit(**nrt)(ns[nm])
                ns[nm] = out[nm]
            return out

        def build_any(nrt):
            try:
                return build(nrt)
            except NumbaError:
                raise
            except Exception as exc:   # an unreadable disk-cache entry: compile without the disk cache
                if not disk["on"]:
                    raise
                warnings.warn(f"engine='fast': a cached compiled model could not be loaded "
                              f"({type(exc).__name__}: {exc}); compiling it again", RuntimeWarning, stacklevel=4)
                disk["on"] = False
                return build(nrt)

        if not self.allocating:
            try:
                return build_any({"_nrt": False}), src
            except NumbaError:      # the generated code itself needs reference counting
                pass
        return build_any({}), src
