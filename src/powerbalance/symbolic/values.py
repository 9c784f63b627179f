"""User values into sympy objects, without ever evaluating text.

``sympy.sympify`` (and ``sympy.Matrix`` of a nested list, which sympifies each
entry) *parses strings by evaluating them as Python*: ``sympify("__import__('os')
.system('...')")`` runs the command. Every user-supplied expression, matrix or
constant of the symbolic front-end goes through :func:`to_expr` /
:func:`to_matrix` instead: sympy objects and real numbers are accepted, text is
refused with a pointer to the safe parser (:func:`powerbalance.parse_expression`,
:func:`powerbalance.load_model`), which reads a whitelist of the Python AST.
"""

from __future__ import annotations

import numbers

import numpy as np
import sympy as sp

__all__ = ["to_expr", "to_matrix", "to_number", "rationalise", "check_model_expr"]

_TEXT_HINT = ("text is never evaluated; build the expression from sympy symbols, or parse it with "
              "powerbalance.parse_expression(text, symbols, key=...) / write a model file for powerbalance.load_model")


def _refuse(name: str, value) -> None:
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name}: expected a sympy expression or a real number, got the string {value!r}; "
                        + _TEXT_HINT)
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected a sympy expression or a real number, got the bool {value!r}")
    if isinstance(value, (complex, np.complexfloating)):
        raise TypeError(f"{name}: expected a real expression, got the complex number {value!r}")


def to_expr(name: str, value) -> sp.Basic:
    """``value`` (sympy object, int, float, Fraction, numpy real scalar) as a sympy object; text refused.

    Raises
    ------
    TypeError
        For strings, bytes, bools, complex numbers and any other type, naming ``name``.
    """
    if isinstance(value, sp.Basic):
        return value
    _refuse(name, value)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, numbers.Real):
        if isinstance(value, float) and not np.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        return sp.sympify(value, strict=True)
    raise TypeError(f"{name}: expected a sympy expression or a real number, got {type(value).__name__} {value!r}")


def to_number(name: str, value) -> sp.Basic:
    """A parameter-free real constant (a number, or a sympy expression without free symbols)."""
    e = rationalise(to_expr(name, value))
    if not isinstance(e, sp.Expr) or e.free_symbols:
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if e.is_real is False:
        raise ValueError(f"{name}: expected a real number, got {value!r}")
    return e


def to_matrix(name: str, value, shape: tuple[int, int] | None = None) -> sp.Matrix:
    """A sympy Matrix from a sympy matrix, a nested list/tuple or a numpy array; every entry via :func:`to_expr`.

    A flat list is a column. ``shape`` (optional) is checked.
    """
    if isinstance(value, sp.MatrixBase):
        M = sp.Matrix(value)
        for k, e in enumerate(M):
            to_expr(f"{name}[{k}]", e)
    else:
        _refuse(name, value)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{name}: expected a sympy Matrix or a nested list, got {type(value).__name__} {value!r}")
        rows = list(value)
        if rows and all(isinstance(r, (list, tuple, np.ndarray)) for r in rows):
            rows = [list(r) for r in rows]
            widths = {len(r) for r in rows}
            if len(widths) != 1:
                raise ValueError(f"{name}: expected rows of equal length, got lengths {[len(r) for r in rows]}")
            entries = [[to_expr(f"{name}[{i}][{j}]", e) for j, e in enumerate(r)] for i, r in enumerate(rows)]
        elif any(isinstance(r, (list, tuple, np.ndarray)) for r in rows):
            raise ValueError(f"{name}: expected a flat list or a list of rows, got a mixture")
        else:
            entries = [[to_expr(f"{name}[{i}]", e)] for i, e in enumerate(rows)]
        M = sp.Matrix(entries) if entries else sp.zeros(0, 1)
    if shape is not None and M.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {M.shape}")
    return M


def rationalise(e):
    """Floats to exact decimal rationals, so that identities can be decided exactly (``e`` already sympy)."""
    if isinstance(e, sp.MatrixBase):
        return e.applyfunc(rationalise)
    if not isinstance(e, sp.Basic):
        e = to_expr("expression", e)
    fl = e.atoms(sp.Float)
    if not fl:
        return e
    return e.xreplace({f: sp.Rational(str(f)) for f in fl})


def check_model_expr(name: str, e: sp.Expr) -> sp.Expr:
    """Refuse what a model expression cannot hold: undefined functions, derivatives, integrals, ``I``, ``nan``, ``oo``.

    An undefined ``sympy.Function("h")(x)`` would pass every symbolic step and
    fail much later, in generated code, with a ``NameError``; ``I`` would make
    a real storage or dissipation complex.
    """
    undef = sorted({str(f.func) for f in e.atoms(sp.core.function.AppliedUndef)})
    if undef:
        raise ValueError(f"{name}: uses undefined function(s) {undef}; only sympy's named functions (sin, exp, ...) "
                         "can be compiled: write the function out, or make its values parameters or constants")
    for kind, what in ((sp.Derivative, "a derivative"), (sp.Integral, "an integral")):
        if e.has(kind):
            raise ValueError(f"{name}: contains {what}; expected an explicit expression of the model's symbols")
    if e.has(sp.I):
        raise ValueError(f"{name}: expected a real expression, got one containing the imaginary unit I: {e}")
    if e.has(sp.nan) or e.has(sp.zoo) or e.has(sp.oo) or e.has(-sp.oo):
        raise ValueError(f"{name}: expected a finite expression, got {e}")
    return e
