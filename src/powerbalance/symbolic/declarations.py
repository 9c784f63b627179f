"""What a symbolic model is given, checked: symbol lists, constants, scalar expressions, and each symbol's role.

The states, ports and parameters of eq. (sys) and A2 are declared as sympy
Symbols; every expression must use only the symbols its role allows
(:func:`_check_symbols`). Text is never evaluated (:mod:`.values`).
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from .errors import ModelDefinitionError
from .values import check_model_expr, to_expr, to_number


def _matrix(v):
    """A column vector of ``v`` (shape ``(0, 1)`` when empty)."""
    return sp.Matrix(list(v)) if v else sp.zeros(0, 1)


def _symbols(name: str, value, allow_empty: bool) -> list:
    """The distinct sympy Symbols of ``value`` (a Symbol, a sequence or a Matrix of them)."""
    if value is None:
        value = []
    if isinstance(value, sp.Symbol):
        value = [value]
    if isinstance(value, sp.MatrixBase):
        value = list(value)
    try:
        out = list(value)
    except TypeError:
        raise TypeError(f"{name}: expected a sequence of sympy Symbols, got {type(value).__name__}") from None
    for s in out:
        if not isinstance(s, sp.Symbol):
            raise TypeError(f"{name}: expected sympy Symbols, got {s!r} ({type(s).__name__}); "
                            "use sympy.symbols(...) and write expressions in terms of them")
    if not out and not allow_empty:
        raise ModelDefinitionError(f"{name}: expected at least one symbol, got none")
    if len(set(out)) != len(out):
        dup = sorted({str(s) for s in out if out.count(s) > 1})
        raise ModelDefinitionError(f"{name}: symbol(s) {dup} listed twice")
    return out


def _constants(constants) -> dict:
    """The ``constants`` table ``{Symbol: number}`` with each value a real number (text refused, :mod:`.values`)."""
    out = {}
    for k, v in (constants or {}).items():
        if not isinstance(k, sp.Symbol):
            raise TypeError(f"constants: expected Symbol keys, got {k!r}")
        try:
            out[k] = to_number(f"constants[{k}]", v)
        except ValueError as exc:
            raise ModelDefinitionError(str(exc)) from None
    return out


def _expr(name: str, value):
    """One scalar sympy expression of a model (a 1 x 1 matrix is unwrapped), checked by :mod:`.values`."""
    e = to_expr(name, value)
    if isinstance(e, sp.MatrixBase):
        if e.shape == (1, 1):
            return e[0, 0]
        raise ModelDefinitionError(f"{name}: expected a scalar expression, got a matrix of shape {e.shape}")
    if not isinstance(e, sp.Expr):
        raise TypeError(f"{name}: expected a sympy expression, got {type(e).__name__}")
    try:
        return check_model_expr(name, e)
    except ValueError as exc:
        raise ModelDefinitionError(str(exc)) from None


def _as_list(name, v):
    """The entries of a sequence, a sympy Matrix or a numpy array, as a list."""
    if isinstance(v, sp.MatrixBase):
        return list(v)
    if isinstance(v, (list, tuple)):
        return list(v)
    if isinstance(v, np.ndarray):
        return list(v.ravel())
    raise TypeError(f"{name}: expected a sequence or sympy Matrix, got {type(v).__name__}")


def _check_symbols(name, expr, allowed, forbidden, why):
    """Refuse ``expr`` when it uses a ``forbidden`` symbol (``why`` says its role) or one outside ``allowed``."""
    free = expr.free_symbols
    bad = free & forbidden
    if bad:
        raise ModelDefinitionError(f"{name}: depends on {sorted(map(str, bad))}, but {why}")
    unknown = free - allowed - forbidden
    if unknown:
        raise ModelDefinitionError(
            f"{name}: symbol(s) {sorted(map(str, unknown))} are neither states, controls, sources, outputs "
            f"nor parameters of the model; declare them (params=, sources=, ...) or give their values "
            f"in constants=")
