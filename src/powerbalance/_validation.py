"""Argument checks shared by every layer.

Each check raises ``ValueError`` (or ``TypeError``) whose message names the
argument, what was expected and what was given, so that malformed input is
rejected where it enters the library and never travels on as NaN.
"""

from __future__ import annotations

import math
import numbers
from typing import Callable

import numpy as np

__all__ = [
    "real_array",
    "as_vector",
    "as_matrix",
    "positive_scalar",
    "nonnegative_scalar",
    "finite_array",
    "positive_definite",
    "call_checked",
    "reject_unknown",
    "as_sources",
    "integer_arg",
    "output_times",
    "tolerance_arg",
    "max_step_arg",
    "bound_arg",
    "time_first",
    "positive_int",
    "same_values",
]


def _describe(value) -> str:
    arr = np.asarray(value) if not callable(value) else None
    if arr is None:
        return type(value).__name__
    if arr.ndim == 0:
        return f"{arr.item()!r}"
    return f"array of shape {arr.shape}"


def real_array(name: str, value) -> np.ndarray:
    """Return ``value`` as a float array; text, bools, complex numbers and ragged nests refused (NaN/inf kept).

    numpy would turn ``"1.5"`` into 1.5, ``True`` into 1.0 and drop the imaginary
    part of a complex number with only a warning: each is a clear ``TypeError`` here.
    """
    if value is None:
        raise TypeError(f"{name}: expected a real number or array, got None")
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name}: expected a real number or array, got the string {value!r}")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:   # ragged nested sequences
        raise TypeError(f"{name}: expected a real number or a rectangular array, got {type(value).__name__} "
                        f"({exc})") from None
    kind = raw.dtype.kind
    if kind == "O":
        items = raw.ravel().tolist()
        for v in items:
            if isinstance(v, (str, bytes, bool, np.bool_, complex, np.complexfloating)) or v is None:
                return real_array(name, v)
        try:
            return raw.astype(float)
        except OverflowError:
            raise ValueError(f"{name}: expected finite values, got an integer too large for a float") from None
        except (TypeError, ValueError):
            bad = next((v for v in items if not isinstance(v, (int, float, np.number))), items[:1])
            raise TypeError(f"{name}: expected real numbers, got {type(bad).__name__} {bad!r}") from None
    if kind in "US":
        raise TypeError(f"{name}: expected real numbers, got text {raw.ravel()[:3].tolist()!r}")
    if kind == "b":
        raise TypeError(f"{name}: expected real numbers, got booleans {raw.ravel()[:3].tolist()!r}")
    if kind == "c":
        raise TypeError(f"{name}: expected real numbers, got complex values (dtype {raw.dtype}); "
                        "pass the real part explicitly if that is what is meant")
    if kind not in "iuf":
        raise TypeError(f"{name}: expected real numbers, got dtype {raw.dtype}")
    return raw.astype(float, copy=False)


#: arrays up to this size are checked for NaN/inf element by element in Python (~0.3 us against ~1.8 us for
#: ``np.isfinite(a).all()``, whose two ufunc calls dominate for the small vectors and matrices users pass)
_SMALL = 32


def all_finite(arr: np.ndarray) -> bool:
    """Whether every entry of the float array ``arr`` is finite (no NaN, no inf)."""
    if arr.size <= _SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def finite_array(name: str, value, dtype=float) -> np.ndarray:
    """Return ``value`` as a float array, rejecting text, bools, complex values, NaN and inf."""
    arr = real_array(name, value)
    if not all_finite(arr):
        bad = np.argwhere(~np.isfinite(arr))
        where = "" if arr.ndim == 0 else f" at index {tuple(int(i) for i in bad[0])}"
        raise ValueError(f"{name}: expected finite values, got {arr.ravel()[~np.isfinite(arr.ravel())][0]!r}{where} "
                         "(contains NaN or inf)")
    return arr


def as_vector(name: str, value, size: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array of length ``size``.

    Scalars are accepted when ``size`` is 1 or None.
    """
    arr = finite_array(name, value)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a vector of shape ({size if size is not None else 'k'},), got array of shape {arr.shape}")
    if size is not None and arr.shape[0] != size:
        raise ValueError(f"{name}: expected shape ({size},), got shape {arr.shape}")
    return arr.copy()


def as_matrix(name: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array with the given shape (None: any)."""
    arr = finite_array(name, value)
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("k" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected a matrix of shape {want}, got {_describe(value)}")
    return arr.copy()


def _plain_number(value) -> bool:
    """A Python float, or an int a float holds exactly (not a bool, not a huge int)."""
    return type(value) is float or (type(value) is int and -(1 << 53) <= value <= 1 << 53)


def positive_scalar(name: str, value) -> float:
    """Return ``value`` as a float, requiring it finite and > 0."""
    if _plain_number(value):      # the common case, without building an array
        v = float(value)
        if 0.0 < v < math.inf:
            return v
    arr = finite_array(name, value)
    if arr.ndim != 0 and arr.size != 1:
        raise ValueError(f"{name}: expected a positive scalar, got {_describe(value)}")
    v = float(arr.reshape(()))
    if not v > 0.0:
        raise ValueError(f"{name}: expected a positive scalar, got {v!r}")
    return v


def nonnegative_scalar(name: str, value) -> float:
    """Return ``value`` as a float, requiring it finite and >= 0."""
    if _plain_number(value):
        v = float(value)
        if 0.0 <= v < math.inf:
            return v
    arr = finite_array(name, value)
    if arr.size != 1:
        raise ValueError(f"{name}: expected a non-negative scalar, got {_describe(value)}")
    v = float(arr.reshape(()))
    if v < 0.0:
        raise ValueError(f"{name}: expected a non-negative scalar, got {v!r}")
    return v


def positive_definite(name: str, value, size: int) -> np.ndarray:
    """Return ``value`` as a symmetric positive definite ``size x size`` matrix."""
    arr = finite_array(name, value)
    if arr.ndim == 0 and size == 1:
        arr = arr.reshape(1, 1)
    arr = as_matrix(name, arr, (size, size))
    symmetric = arr.tolist() == arr.T.tolist() if arr.size <= _SMALL else bool((arr == arr.T).all())
    if not symmetric and not np.allclose(arr, arr.T, rtol=1e-12, atol=1e-12):
        raise ValueError(f"{name}: expected a symmetric positive definite ({size}, {size}) matrix, got a non-symmetric one")
    eig = np.linalg.eigvalsh(arr)
    if eig[0] <= 0.0:
        raise ValueError(
            f"{name}: expected a symmetric positive definite ({size}, {size}) matrix, "
            f"got one with smallest eigenvalue {eig[0]:.3g}"
        )
    return arr


def call_checked(name: str, func: Callable, args: tuple, shape: tuple[int, ...] | None, *,
                 finite: bool = True) -> np.ndarray:
    """Call ``func(*args)`` and check the type and shape of what it returns.

    ``shape`` None accepts any shape. Scalars are accepted for shape ``()`` and
    ``(1,)``. ``finite`` (default) also requires finite values: set it False
    when ``args`` is an artificial probe point (e.g. ``x = 0``), where a map
    may legitimately be singular.
    """
    if not callable(func):
        raise TypeError(f"{name}: expected a callable, got {type(func).__name__}")
    try:
        out = func(*args)
    except Exception as exc:  # report the user function that failed and with what
        raise ValueError(f"{name}: calling it at the probe point raised {type(exc).__name__}: {exc}") from exc
    arr = real_array(name, out)
    if finite and not all_finite(arr):
        raise ValueError(f"{name}: expected finite values at the probe point {_probe_text(args)}, got "
                         f"{arr.tolist() if arr.size <= 8 else 'an array'} (NaN or inf)")
    if shape is not None:
        if shape == (1,) and arr.ndim == 0:
            arr = arr.reshape(1)
        if shape == () and arr.shape == (1,):
            arr = arr.reshape(())
        if arr.shape != shape:
            raise ValueError(f"{name}: expected it to return shape {shape}, got shape {arr.shape}")
    return arr


def _probe_text(args) -> str:
    parts = []
    for a in args:
        try:
            parts.append(np.array2string(np.asarray(a, dtype=float), precision=4, threshold=6))
        except (TypeError, ValueError):
            parts.append(type(a).__name__)
    return "(" + ", ".join(parts) + ")"


def reject_unknown(where: str, kwargs: dict) -> None:
    """Raise ``TypeError`` listing unexpected keyword arguments."""
    if kwargs:
        names = ", ".join(sorted(kwargs))
        raise TypeError(f"{where}: unexpected keyword argument(s): {names}")


def as_sources(sources, n_sources: int):
    """External sources ``E`` of ``u_p = col(u, E)`` as a callable ``t -> (n_sources,)``.

    ``sources`` is None (only when the plant has none), a callable, or a constant vector.
    """
    if sources is None:
        if n_sources:
            raise ValueError(f"sources: the plant has {n_sources} external source(s); expected a callable "
                             f"t -> ({n_sources},) or an array")
        return lambda t: np.zeros(0)
    if callable(sources):
        return sources
    E = as_vector("sources", sources, n_sources)
    return lambda t: E


# --- integers and the options of an integration (shared by both simulation engines) ---

def integer_arg(name: str, value, minimum: int) -> int:
    """``value`` as an int >= ``minimum``; bools, strings, non-finite values and floats with a fractional
    part are refused (``TypeError`` for a non-number, ``ValueError`` otherwise)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected an integer >= {minimum}, got {value!r} ({type(value).__name__})")
    if not isinstance(value, numbers.Integral):
        v = float(value)
        if not math.isfinite(v) or v != math.floor(v):
            raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def output_times(t_eval, n_points, t_final: float, *, from_zero: bool = False) -> np.ndarray:
    """Validated output times: ``t_eval`` (finite, strictly increasing, inside ``[0, t_final]``, starting at 0
    when ``from_zero``) or ``n_points`` (an integer >= 2) equally spaced points on ``[0, t_final]``."""
    if t_eval is None:
        return np.linspace(0.0, t_final, integer_arg("n_points", n_points, 2))
    try:
        te = np.array(t_eval, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"t_eval: expected a vector of output times, got {type(t_eval).__name__}") from exc
    if te.ndim != 1 or te.size < 1:
        raise ValueError(f"t_eval: expected a non-empty vector of output times, got an array of shape {te.shape}")
    if not np.all(np.isfinite(te)):
        raise ValueError("t_eval: expected finite output times, got NaN or inf")
    if te.size > 1 and np.any(np.diff(te) <= 0.0):
        k = int(np.argmax(np.diff(te) <= 0.0))
        raise ValueError(f"t_eval: expected strictly increasing output times, got t_eval[{k}] = {float(te[k])!r} "
                         f"followed by t_eval[{k + 1}] = {float(te[k + 1])!r}")
    if te[0] < 0.0 or te[-1] > t_final:
        raise ValueError(f"t_eval: expected output times inside [0, t_final = {t_final:g}], got "
                         f"[{float(te[0])!r}, {float(te[-1])!r}]")
    if from_zero and te[0] != 0.0:
        raise ValueError(f"t_eval: expected the output times to start at 0, got t_eval[0] = {float(te[0])!r}")
    return te


def tolerance_arg(name: str, value, minimum: float = 0.0) -> float:
    """A finite scalar tolerance > ``minimum`` (> 0)."""
    v = positive_scalar(name, value)
    if v < minimum:
        raise ValueError(f"{name}: expected a value >= {minimum:.3g}, got {v!r}")
    return v


def max_step_arg(value) -> float:
    """``max_step`` > 0 (``inf``: unbounded)."""
    if np.ndim(value) == 0 and isinstance(value, numbers.Real) and value == math.inf:
        return math.inf
    return positive_scalar("max_step", value)


def bound_arg(x0, x_bound) -> float | None:
    """``x_bound`` > 0, refusing a start already beyond it."""
    if x_bound is None:
        return None
    x_bound = positive_scalar("x_bound", x_bound)
    x0_max = float(np.max(np.abs(x0)))
    if x0_max > x_bound:
        raise ValueError(f"x0: max |x0_i| = {x0_max:g} already exceeds x_bound = {x_bound:g}; expected a start "
                         "inside the bound (or a larger x_bound)")
    return x_bound


def time_first(t, call: str, old: str) -> None:
    """Raise ``TypeError`` unless ``t`` is a real scalar: the time comes first, as in python-control.

    ``call`` is the new form (e.g. ``"controller(t, x, theta)"``), ``old`` the order it replaced
    (e.g. ``"(x, theta, t)"``); a call in the old order hands an array here and fails loudly
    instead of computing with the arguments swapped.
    """
    if isinstance(t, (float, np.floating)) or (isinstance(t, (int, np.integer)) and not isinstance(t, bool)):
        return
    if isinstance(t, np.ndarray) and t.ndim == 0 and t.dtype.kind in "iuf":
        return
    if isinstance(t, (bool, np.bool_, str, bytes, complex, np.complexfloating)):
        got = f"{type(t).__name__} {t!r}"
    elif isinstance(t, (np.ndarray, list, tuple)):
        got = f"an array of shape {np.shape(t)}"
    else:
        got = type(t).__name__
    raise TypeError(f"t: expected the time (a real scalar) first, as in {call}; got {got} -- the order "
                    f"changed from {old}")


def same_values(a, b) -> bool:
    """Whether ``a`` and ``b`` have one shape and equal entries (relative 1e-12; NaN equals NaN)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.abs(a - b) <= 1e-12 * np.maximum(np.abs(b), 1.0))
                                               | (np.isnan(a) & np.isnan(b))))


def positive_int(name: str, value) -> int:
    """``value`` as an ``int >= 1``; ``ValueError`` naming ``name`` otherwise (``bool`` refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)
