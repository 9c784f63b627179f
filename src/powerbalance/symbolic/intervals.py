"""Interval arithmetic on sympy expressions, vectorised over cells and rounded outward.

Each value is a pair ``(lo, hi)`` of arrays, one entry per cell of a box, with
``lo <= f <= hi`` for every point of the cell: sums and products round their
endpoints outward by one ulp (``nextafter``), integer powers ``x**k`` by
``|k|``, library functions (``exp``, ``log``, ``sin``, ``cos``, ``atan``,
``tanh``, non-integer powers) by two.
:func:`_ival` raises :class:`_Unsupported` for any other function. This is
the enclosure of ``dG`` used by the A4 certificate (:mod:`.certify`).
"""

from __future__ import annotations

import numpy as np
import sympy as sp

_EPS = np.finfo(float).eps


class _Unsupported(Exception):
    """An expression with no interval rule (the certificate falls back to sampling)."""


def _down(v, k=1):
    """``v`` moved ``k`` ulps towards -inf."""
    for _ in range(k):
        v = np.nextafter(v, -np.inf)
    return v


def _up(v, k=1):
    """``v`` moved ``k`` ulps towards +inf."""
    for _ in range(k):
        v = np.nextafter(v, np.inf)
    return v


def _ival(expr, env, memo):
    """Enclosure ``(lo, hi)`` of ``expr`` over the cells ``env = {symbol: (lo, hi)}`` (``memo`` shares subterms)."""
    if expr in memo:
        return memo[expr]
    if expr.is_Symbol:
        if expr not in env:
            raise _Unsupported(f"symbol {expr} has no interval")
        out = env[expr]
    elif expr.is_Number:
        v = float(expr)
        n = next(iter(env.values()))[0].shape
        if expr.is_Integer and abs(v) < 2 ** 52:
            out = (np.full(n, v), np.full(n, v))
        else:
            out = (np.full(n, _down(v)), np.full(n, _up(v)))
    elif expr.is_Add:
        lo, hi = _ival(expr.args[0], env, memo)
        for a in expr.args[1:]:
            l2, h2 = _ival(a, env, memo)
            lo, hi = _down(lo + l2), _up(hi + h2)
        out = (lo, hi)
    elif expr.is_Mul:
        lo, hi = _ival(expr.args[0], env, memo)
        for a in expr.args[1:]:
            l2, h2 = _ival(a, env, memo)
            c = np.stack([lo * l2, lo * h2, hi * l2, hi * h2])
            c = np.where(np.isnan(c), 0.0, c)   # 0 * inf
            lo, hi = _down(c.min(axis=0)), _up(c.max(axis=0))
        out = (lo, hi)
    elif expr.is_Pow:
        out = _ipow(expr, env, memo)
    elif isinstance(expr, sp.exp):
        lo, hi = _ival(expr.args[0], env, memo)
        out = (np.maximum(_down(np.exp(lo), 2), 0.0), _up(np.exp(hi), 2))
    elif isinstance(expr, sp.log):
        lo, hi = _ival(expr.args[0], env, memo)
        with np.errstate(all="ignore"):
            out = (np.where(lo > 0, _down(np.log(np.maximum(lo, 1e-300)), 2), -np.inf), _up(np.log(hi), 2))
    elif isinstance(expr, (sp.sin, sp.cos)):
        lo, hi = _ival(expr.args[0], env, memo)
        shift = np.pi / 2 if isinstance(expr, sp.cos) else 0.0
        out = _isin(lo + shift, hi + shift, lo, hi, isinstance(expr, sp.cos))
    elif isinstance(expr, (sp.atan, sp.tanh)):
        lo, hi = _ival(expr.args[0], env, memo)
        f = np.arctan if isinstance(expr, sp.atan) else np.tanh
        out = (_down(f(lo), 2), _up(f(hi), 2))
    elif isinstance(expr, sp.Abs):
        lo, hi = _ival(expr.args[0], env, memo)
        alo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        out = (alo, np.maximum(np.abs(lo), np.abs(hi)))
    else:
        raise _Unsupported(f"no interval rule for {type(expr).__name__}")
    memo[expr] = out
    return out


def _isin(lo_s, hi_s, lo, hi, is_cos):
    """sin on [lo_s, hi_s] (cos x = sin(x + pi/2)); endpoints from the unshifted argument for accuracy."""
    f = np.cos if is_cos else np.sin
    a, b = f(lo), f(hi)
    vlo, vhi = np.minimum(a, b), np.maximum(a, b)
    kmax = np.ceil((lo_s - np.pi / 2) / (2 * np.pi))
    has_max = np.pi / 2 + 2 * np.pi * kmax <= hi_s + 1e-15
    kmin = np.ceil((lo_s + np.pi / 2) / (2 * np.pi))
    has_min = -np.pi / 2 + 2 * np.pi * kmin <= hi_s + 1e-15
    wide = (hi - lo) >= 2 * np.pi
    vhi = np.where(has_max | wide, 1.0, _up(vhi, 2))
    vlo = np.where(has_min | wide, -1.0, _down(vlo, 2))
    return np.maximum(vlo, -1.0), np.minimum(vhi, 1.0)


def _ipow(expr, env, memo):
    """Enclosure of ``base**ex``: integer powers exactly rounded, others by ``exp(ex log base)`` or ``np.power``."""
    base, ex = expr.as_base_exp()
    if ex.free_symbols:
        return _ival(sp.exp(ex * sp.log(base)), env, memo)
    lo, hi = _ival(base, env, memo)
    if ex.is_Integer:
        k = int(ex)
        if k == 0:
            return np.ones_like(lo), np.ones_like(lo)
        kk = abs(k)
        if kk % 2 == 0:
            alo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
            ahi = np.maximum(np.abs(lo), np.abs(hi))
            plo, phi = _down(alo ** kk, kk), _up(ahi ** kk, kk)
            plo = np.maximum(plo, 0.0)
        else:
            plo, phi = _down(lo ** kk, kk), _up(hi ** kk, kk)
        if k > 0:
            return plo, phi
        with np.errstate(all="ignore"):
            zero_in = (plo <= 0) & (phi >= 0)
            rlo = np.where(zero_in, -np.inf, _down(1.0 / phi))
            rhi = np.where(zero_in, np.inf, _up(1.0 / plo))
        return rlo, rhi
    e = float(ex)
    with np.errstate(all="ignore"):
        ok = lo > 0 if e < 0 else lo >= 0
        a, b = np.power(np.maximum(lo, 0.0), e), np.power(np.maximum(hi, 0.0), e)
        vlo, vhi = np.minimum(a, b), np.maximum(a, b)
        return np.where(ok, np.maximum(_down(vlo, 2), 0.0), -np.inf), np.where(ok, _up(vhi, 2), np.inf)


def _imatmul_const(C, lo, hi):
    """Interval product ``C @ [lo, hi]`` for a constant matrix C and interval (B, k, l) matrices."""
    Cp, Cn = np.maximum(C, 0.0), np.minimum(C, 0.0)
    rlo = np.einsum("ik,bkj->bij", Cp, lo) + np.einsum("ik,bkj->bij", Cn, hi)
    rhi = np.einsum("ik,bkj->bij", Cp, hi) + np.einsum("ik,bkj->bij", Cn, lo)
    mag = np.einsum("ik,bkj->bij", np.abs(C), np.maximum(np.abs(lo), np.abs(hi)))
    err = 2.0 * (C.shape[1] + 1) * _EPS * mag      # bound of the floating-point summation error
    return rlo - err, rhi + err
