"""Compile sympy expressions once into numeric kernels (numba when possible).

Everything symbolic happens at build time; the functions produced here are
plain numeric code that the simulation loop calls (style: "symbolic at build
time, numeric in the loop"). The source is generated with common
subexpression elimination (``sympy.cse``) and printed with sympy's Python
code printer (``math`` functions, so that numba can compile it). The same
source is executed as a plain Python/numpy function; it is then compiled
with ``numba.njit(error_model="numpy")`` and probed once at a sample point.
If numba refuses it, the Python function is used instead and the reason is
recorded in :class:`CompileInfo` -- the result is the same function either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from .values import to_expr

__all__ = ["CompileInfo", "compile_function", "count_ops_cse"]


@dataclass
class CompileInfo:
    """What :func:`compile_function` produced.

    Attributes
    ----------
    name : str
    backend : {"numba", "python"}
    reason : str or None      why numba was not used (None when it was)
    source : str              the generated source
    ops : int                 operation count of the expressions after CSE
    """

    name: str
    backend: str
    reason: str | None
    source: str
    ops: int


class _Printer(PythonCodePrinter):
    """Python printer whose numbers are floats (no integer division surprises in numba)."""

    def _print_Rational(self, expr):
        return f"({float(expr.p)!r}/{float(expr.q)!r})"

    def _print_Integer(self, expr):
        return repr(float(expr))

    def _print_Float(self, expr):
        return repr(float(expr))

    def _print_Pow(self, expr, rational=False):
        base, ex = expr.as_base_exp()
        if ex.is_Integer:
            # integer powers print as ``b**k`` with an integer exponent (exact repeated product in numba)
            return f"({self._print(base)})**{int(ex)}"
        if ex == sp.S.Half:
            return f"math.sqrt({self._print(base)})"
        return f"({self._print(base)})**({self._print(ex)})"


_PRINTER = _Printer({"fully_qualified_modules": True, "standard": "python3"})


def count_ops_cse(exprs: Sequence[sp.Expr]) -> int:
    """Operation count of a list of expressions after common subexpression elimination."""
    exprs = [to_expr("expression", e) for e in exprs]
    exprs = [e for e in exprs if e != 0]
    if not exprs:
        return 0
    repl, red = sp.cse(exprs)
    return int(sum(sp.count_ops(r) for _, r in repl) + sum(sp.count_ops(r) for r in red))


def compile_function(name: str, exprs, args: Sequence[tuple[str, Sequence[sp.Symbol] | sp.Symbol]], *,
                     shape: tuple[int, ...] = (), solve: tuple | None = None, numba: bool = True,
                     into: bool = False):
    """Generate, compile and probe a numeric function of array arguments.

    Parameters
    ----------
    name : str
        Function name (used in the source and in messages).
    exprs : sympy expression, Matrix or nested list
        The value; flattened row-major into an array of ``shape`` (``()``: a float).
    args : sequence of ``(arg_name, symbols)``
        Positional arguments in order. ``symbols`` a sequence means the
        argument is an array whose entry ``k`` is ``symbols[k]``; a single
        Symbol means a scalar argument (e.g. time ``t``).
    shape : tuple
        Shape of the returned array; ``()`` returns a float.
    solve : (Mass, n) or None
        If given, the function returns ``np.linalg.solve(Mass, value)`` with
        ``Mass`` an ``(n, n)`` sympy matrix (dynamics in mass-matrix form);
        ``shape`` is then the shape of ``value``.
    numba : bool
        Try ``numba.njit``; False keeps the Python function.
    into : bool
        Generate ``name(*args, out)`` that writes the flat value into ``out``
        (a 1-D array of ``prod(shape)`` entries) and returns nothing: no
        allocation per call. Not with ``solve``.

    Returns
    -------
    func : callable
        A numba dispatcher when compilation succeeded, else the Python function.
    info : CompileInfo
    """
    flat = _flatten(exprs)
    size = int(np.prod(shape)) if shape else 1
    if into and (solve is not None or not shape):
        raise ValueError(f"{name}: into=True needs an array value and no mass-matrix solve")
    if len(flat) != size:
        raise ValueError(f"{name}: expected {size} expression(s) for shape {shape}, got {len(flat)}")
    mass = []
    if solve is not None:
        M, nm = solve
        mass = _flatten(M)
        if len(mass) != nm * nm:
            raise ValueError(f"{name}: mass matrix must be ({nm}, {nm})")
    # safe names for every argument entry
    subs = {}
    header = []
    arg_names = []
    for a_name, syms in args:
        arg_names.append(a_name)
        if isinstance(syms, sp.Symbol):
            safe = sp.Symbol(f"_s_{a_name}")
            subs[syms] = safe
            header.append(f"    {safe.name} = {a_name}")
            continue
        for k, s in enumerate(syms):
            safe = sp.Symbol(f"_{a_name}_{k}")
            subs[s] = safe
    all_exprs = [to_expr("expression", e).xreplace(subs) for e in flat + mass]
    used = set().union(*[e.free_symbols for e in all_exprs]) if all_exprs else set()
    for a_name, syms in args:
        if isinstance(syms, sp.Symbol):
            continue
        for k, s in enumerate(syms):
            safe = subs[s]
            if safe in used:
                header.append(f"    {safe.name} = {a_name}[{k}]")
    try:
        return _generate(name, flat, mass, all_exprs, header, arg_names, args, shape, solve, numba, into)
    except Exception as exc:  # the code printer does not know a function: evaluate through lambdify instead
        first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        fn, info = _lambdified(name, flat, mass, args, shape, solve, f"code generation failed ({first.strip()}); "
                                                                     "sympy.lambdify (numpy/scipy) used")
        if into:
            def fn_into(*vals, _fn=fn):
                vals[-1][:] = np.ravel(_fn(*vals[:-1]))

            return fn_into, info
        return fn, info


def _lambdified(name, flat, mass, args, shape, solve, reason):
    syms = []
    for a_name, s in args:
        syms.append(s if isinstance(s, sp.Symbol) else list(s))
    lam = sp.lambdify(syms, flat + mass, modules=["scipy", "numpy"], cse=True)
    n_val = len(flat)

    def fn(*vals):
        out = np.array([float(v) for v in lam(*vals)])
        val = out[:n_val].reshape(shape if shape else ())
        if solve is not None:
            val = np.linalg.solve(out[n_val:].reshape(solve[1], solve[1]), val)
        return val if shape else float(val)

    fn.__name__ = name
    fn.__doc__ = f"Generated from sympy by powerbalance.symbolic via lambdify ({reason})."
    ops = count_ops_cse(flat + mass)
    return fn, CompileInfo(name, "python", reason, "<lambdify>", ops)


def _generate(name, flat, mass, all_exprs, header, arg_names, args, shape, solve, numba, into=False):
    nonzero = [(k, e) for k, e in enumerate(all_exprs) if e != 0]
    repl, red = sp.cse([e for _, e in nonzero], symbols=sp.numbered_symbols("_c"))
    ops = int(sum(sp.count_ops(r) for _, r in repl) + sum(sp.count_ops(r) for r in red))
    body = list(header)
    for s, r in repl:
        body.append(f"    {s.name} = {_PRINTER.doprint(r)}")
    values = dict(zip([k for k, _ in nonzero], red))
    n_val = len(flat)
    if into:
        body.insert(0, f"    for _k in range({n_val}):\n        _out[_k] = 0.0")
        for k in range(n_val):
            if k in values:
                body.append(f"    _out[{k}] = {_PRINTER.doprint(values[k])}")
        arg_names = [*arg_names, "_out"]
    elif solve is None and not shape:
        body.append(f"    return {_PRINTER.doprint(values[0]) if 0 in values else '0.0'}")
    else:
        val_shape = shape if shape else (1,)
        body.append(f"    _out = np.zeros({tuple(val_shape)!r})")
        for k in range(n_val):
            if k in values:
                idx = np.unravel_index(k, val_shape)
                body.append(f"    _out[{', '.join(str(int(i)) for i in idx)}] = {_PRINTER.doprint(values[k])}")
        if solve is not None:
            nm = solve[1]
            body.append(f"    _M = np.zeros(({nm}, {nm}))")
            for k in range(nm * nm):
                if n_val + k in values:
                    body.append(f"    _M[{k // nm}, {k % nm}] = {_PRINTER.doprint(values[n_val + k])}")
            body.extend(_SOLVE.format(n=nm, ncols=max(n_val // nm, 1)).splitlines())
        body.append("    return _out")
    src = f"def {name}({', '.join(arg_names)}):\n" + "\n".join(body) + "\n"
    ns = {"np": np, "math": math}
    exec(compile(src, f"<powerbalance.symbolic {name}>", "exec"), ns)
    py = ns[name]
    py.__doc__ = f"Generated from sympy by powerbalance.symbolic (cse, {ops} operations)."
    if not numba:
        return py, CompileInfo(name, "python", "numba disabled by the caller", src, ops)
    probe = _probe_args(args) + ([np.zeros(n_val)] if into else [])
    try:
        from numba import njit

        disp = njit(error_model="numpy")(py)
        with np.errstate(all="ignore"):
            disp(*probe)
    except Exception as exc:  # numba could not type or compile the generated source
        first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        return py, CompileInfo(name, "python", f"numba failed: {first.strip()}", src, ops)
    return disp, CompileInfo(name, "numba", None, src, ops)


# Gaussian elimination with partial pivoting, generated inline: numba compiles this loop in a
# fraction of the time np.linalg.solve takes, and the systems are small (mass matrices).
_SOLVE = """    _B = _out.reshape(({n}, {ncols}))
    for _k in range({n}):
        _piv = _k
        _big = abs(_M[_k, _k])
        for _i in range(_k + 1, {n}):
            if abs(_M[_i, _k]) > _big:
                _big = abs(_M[_i, _k])
                _piv = _i
        if _piv != _k:
            for _j in range({n}):
                _tmp = _M[_k, _j]
                _M[_k, _j] = _M[_piv, _j]
                _M[_piv, _j] = _tmp
            for _j in range({ncols}):
                _tmp = _B[_k, _j]
                _B[_k, _j] = _B[_piv, _j]
                _B[_piv, _j] = _tmp
        for _i in range(_k + 1, {n}):
            _fac = _M[_i, _k] / _M[_k, _k]
            for _j in range(_k, {n}):
                _M[_i, _j] -= _fac * _M[_k, _j]
            for _j in range({ncols}):
                _B[_i, _j] -= _fac * _B[_k, _j]
    for _k in range({n} - 1, -1, -1):
        for _j in range({ncols}):
            _acc = _B[_k, _j]
            for _i in range(_k + 1, {n}):
                _acc -= _M[_k, _i] * _B[_i, _j]
            _B[_k, _j] = _acc / _M[_k, _k]"""


def _flatten(exprs) -> list:
    if isinstance(exprs, (sp.MatrixBase, np.ndarray)):
        return [to_expr("expression", e) for e in np.asarray(exprs.tolist() if isinstance(exprs, sp.MatrixBase) else exprs,
                                                   dtype=object).ravel()]
    if isinstance(exprs, (list, tuple)):
        out = []
        for e in exprs:
            out.extend(_flatten(e) if isinstance(e, (list, tuple, sp.MatrixBase, np.ndarray)) else [to_expr("expression", e)])
        return out
    return [to_expr("expression", exprs)]


def _probe_args(args):
    out = []
    for a_name, syms in args:
        if isinstance(syms, sp.Symbol):
            out.append(0.3)
        else:
            out.append(np.linspace(0.3, 0.7, max(len(syms), 1))[: len(syms)].copy() if len(syms) else np.zeros(0))
    return out
