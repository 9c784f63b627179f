"""Small allocation-free kernels of the driver: in-place LU and inverse, dense output, Hermite and Newton
interpolation."""

from __future__ import annotations

import numpy as np

from .jit import _hot, _inline


# ----------------------------------------------------------------------------
# Generic compiled pieces (no user code)
# ----------------------------------------------------------------------------
@_inline
def _pivot_row(A, o, k, nn, piv, po):
    """Partial pivoting at step ``k`` of an elimination on the block ``A[o:o + nn, :nn]``: the row of the largest
    ``|A[o + i, k]|``, ``i >= k``, swapped with row ``k`` and recorded in ``piv[po + k]``; False when that entry is
    exactly zero (the matrix is singular)."""
    pk = k
    amax = abs(A[o + k, k])
    for i in range(k + 1, nn):
        v = abs(A[o + i, k])
        if v > amax:
            amax = v
            pk = i
    piv[po + k] = pk
    if amax == 0.0:
        return False
    if pk != k:
        for j in range(nn):
            tmp = A[o + k, j]
            A[o + k, j] = A[o + pk, j]
            A[o + pk, j] = tmp
    return True


@_inline
def _lu_factor_at(A, o, nn, piv):
    """:func:`powerbalance.linalg.lu_factor_inplace` of the block ``A[o:o + nn, :nn]``, pivots in ``piv[o:o + nn]``.

    Addressed by offset rather than through a view, so that it inlines into
    the per-stage code; returns False when a pivot is exactly zero.
    """
    for k in range(nn):
        if not _pivot_row(A, o, k, nn, piv, o):
            return False
        inv = 1.0 / A[o + k, k]
        for i in range(k + 1, nn):
            A[o + i, k] *= inv
            lik = A[o + i, k]
            if lik != 0.0:
                for j in range(k + 1, nn):
                    A[o + i, j] -= lik * A[o + k, j]
    return True


@_inline
def _lu_solve_at(A, o, nn, piv, b, bo):
    """Solve with the factors of :func:`_lu_factor_at` (block at row ``o``), in place on ``b[bo:bo + nn]``."""
    for k in range(nn):
        pk = piv[o + k]
        if pk != k:
            tmp = b[bo + k]
            b[bo + k] = b[bo + pk]
            b[bo + pk] = tmp
    for i in range(nn):
        acc = b[bo + i]
        for j in range(i):
            acc -= A[o + i, j] * b[bo + j]
        b[bo + i] = acc
    for i in range(nn - 1, -1, -1):
        acc = b[bo + i]
        for j in range(i + 1, nn):
            acc -= A[o + i, j] * b[bo + j]
        b[bo + i] = acc / A[o + i, i]


@_inline
def _inverse_at(A, o, nn, Ai, oi, piv):
    """``Ai[oi:oi + nn, :nn]`` = inverse of ``A[o:o + nn, :nn]`` by Gauss-Jordan elimination with partial pivoting
    (the pivot rows in ``piv[o:o + nn]``); False when a pivot is exactly zero. ``Ai`` may be ``A`` at other rows.

    ``nn^3`` multiply-adds and ``nn`` divisions, against an LU factorisation and ``nn`` triangular solves with
    their ``nn^2`` divisions: measured 213 -> 73 ns for 4 x 4, 874 -> 350 ns for 8 x 8, the same error against
    ``numpy.linalg.inv``. Where only the inverse is wanted (the iteration matrix's blocks, the Radau step's).
    """
    for i in range(nn):
        for j in range(nn):
            Ai[oi + i, j] = A[o + i, j]
    for k in range(nn):
        if not _pivot_row(Ai, oi, k, nn, piv, o):
            return False
        d = 1.0 / Ai[oi + k, k]
        Ai[oi + k, k] = 1.0
        for j in range(nn):
            Ai[oi + k, j] *= d
        for i in range(nn):
            if i != k:
                f = Ai[oi + i, k]
                if f != 0.0:
                    Ai[oi + i, k] = 0.0
                    for j in range(nn):
                        Ai[oi + i, j] -= f * Ai[oi + k, j]
    for k in range(nn - 1, -1, -1):      # the row swaps of the elimination are column swaps of the inverse
        pk = piv[o + k]
        if pk != k:
            for i in range(nn):
                tmp = Ai[oi + i, k]
                Ai[oi + i, k] = Ai[oi + i, pk]
                Ai[oi + i, pk] = tmp
    return True


@_inline
def _all_finite(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


@_hot
def _dense_prepare(H, U, na, Kd):
    """Vectors ``k_j = sum_i H[j, i] u_i`` of a Rosenbrock step's continuous extension."""
    for j in range(H.shape[0]):
        for i in range(na):
            Kd[j, i] = 0.0
        for st in range(U.shape[0]):
            w = H[j, st]
            if w != 0.0:
                for i in range(na):
                    Kd[j, i] += w * U[st, i]


@_inline
def _dense(nk, Kd, y0, y1, F0, F1, h, sN, nout, out):
    """Continuous extension of a Rosenbrock step at ``t0 + sN h`` (first ``nout`` components).

    ``y(s) = (1-s) y0 + s (y1 + (1-s)(k_1 + s (k_2 + s k_3 ...)))`` with the
    vectors of :func:`_dense_prepare`; a cubic Hermite from the end values and
    fields when the method has no dense output (``nk = 0``).
    """
    if nk == 0:
        h00 = (1.0 + 2.0 * sN) * (1.0 - sN) ** 2
        h10 = sN * (1.0 - sN) ** 2
        h01 = sN * sN * (3.0 - 2.0 * sN)
        h11 = sN * sN * (sN - 1.0)
        for i in range(nout):
            out[i] = h00 * y0[i] + h10 * h * F0[i] + h01 * y1[i] + h11 * h * F1[i]
        return
    s1 = 1.0 - sN
    for i in range(nout):
        acc = Kd[nk - 1, i]
        for j in range(nk - 2, -1, -1):
            acc = Kd[j, i] + sN * acc
        out[i] = s1 * y0[i] + sN * (y1[i] + s1 * acc)


@_inline
def _hermite_newton(ts, t0, vals, ders, k0, npts, z, coef):
    """Newton form of the Hermite interpolant of vector data (values and derivatives at ``npts`` times).

    The data are rows ``k0 ... k0 + npts - 1`` of ``ts`` (shifted by ``t0``),
    ``vals`` and ``ders``. Fills the nodes ``z`` (2 npts,) and coefficients
    ``coef`` (2 npts, nv); evaluate with :func:`_newton_eval`. Linear in the data, so signals interpolated
    this way keep any linear relation they satisfy at the data points (here ``Y = Omega^T G``).

    The divided-difference table is built in place in ``coef``, all columns at once (one reciprocal a node
    pair: measured, a column at a time with a division per entry cost ~3 % of the circuit's LS+D run).
    """
    mm = 2 * npts
    nv = vals.shape[1]
    for i in range(npts):
        z[2 * i] = ts[k0 + i] - t0
        z[2 * i + 1] = ts[k0 + i] - t0
    for i in range(mm):
        for c in range(nv):
            coef[i, c] = vals[k0 + i // 2, c]
    # level j overwrites rows i >= j from the bottom up; row j then holds the coefficient of degree j
    for j in range(1, mm):
        for i in range(mm - 1, j - 1, -1):
            if j == 1 and i % 2 == 1:
                for c in range(nv):
                    coef[i, c] = ders[k0 + i // 2, c]
            else:
                inv = 1.0 / (z[i] - z[i - j])
                for c in range(nv):
                    coef[i, c] = (coef[i, c] - coef[i - 1, c]) * inv


@_inline
def _newton_eval(z, coef, mm, tau, out):
    nv = coef.shape[1]
    for c in range(nv):
        acc = coef[mm - 1, c]
        for j in range(mm - 2, -1, -1):
            acc = acc * (tau - z[j]) + coef[j, c]
        out[c] = acc


@_inline
def _newton_divided(ts, vals, k, z, coef):
    """Newton form of the polynomial through ``(ts[i], vals[i])``, ``i < k`` (rows of ``vals``): nodes ``z[:k]``
    and divided differences ``coef[:k]``, evaluated by :func:`_newton_eval` at ``k`` multiply-adds a value."""
    nv = vals.shape[1]
    for i in range(k):
        z[i] = ts[i]
        for c in range(nv):
            coef[i, c] = vals[i, c]
    for j in range(1, k):
        for i in range(k - 1, j - 1, -1):
            inv = 1.0 / (z[i] - z[i - j])
            for c in range(nv):
                coef[i, c] = (coef[i, c] - coef[i - 1, c]) * inv
