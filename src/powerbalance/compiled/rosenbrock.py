"""One Rosenbrock step of the smooth block: Jacobian columns, iteration matrix, stages and error estimate."""

from __future__ import annotations

import numpy as np

from .jit import _entry, _inline, _unpin
from .kernels import _all_finite, _inverse_at, _lu_factor_at, _lu_solve_at, _newton_divided, _newton_eval


@_inline
def _stage_poly(src, npts, cpl):
    """The polynomial :func:`_stage_bd` evaluates, in Newton form (``cpl.pz``, ``cpl.pcoef``): the current (src 2)
    or previous (src 1, its last ``npts`` nodes) first-stage collocation polynomial of ``(Delta, calY)``; returns
    its number of nodes, 0 for ``(Delta, calY)`` held (src 0). Built by the driver once a trial step (again for a
    redone pass), read by the step's Jacobian and Rosenbrock pass at each of its stages by Horner's rule
    (measured against the Lagrange form at each stage: the circuit's warm LS+D run 0.958 -> 0.946 ms, A/B in
    fresh processes)."""
    if src == 0:
        return 0
    if src == 2:
        _newton_divided(cpl.cts, cpl.cdc, 4, cpl.pz, cpl.pcoef)
        return 4
    _newton_divided(cpl.pts_all, cpl.pdc_all, npts, cpl.pz, cpl.pcoef)
    return npts


@_inline
def _stage_bd(tau, k, cpl, bd_out):
    """``(Delta, calY)`` at ``tau`` from the polynomial of :func:`_stage_poly` (``k`` nodes), held for ``k = 0``."""
    if k == 0:
        for i in range(bd_out.shape[0]):
            bd_out[i] = cpl.bd[i]
    else:
        _newton_eval(cpl.pz, cpl.pcoef, k, tau, bd_out)


_unpin_iteration_matrix = _unpin("_iteration_matrix")
_unpin_jacobian = _unpin("_jacobian")
_unpin_ros_pass = _unpin("_ros_pass")


@_entry
def _iteration_matrix_at(ref, ig):
    """Factors of ``I/(h gamma) - J`` (``ig = 1/(h gamma)``) for the smooth block into ``lin.S``; False if singular
    (``ref``: the run's ``(gd, P, dims, lin)``, :mod:`.calls`).

    G+D: neither the plant rows nor the estimate's rows depend on the filter
    states, so the matrix is block lower triangular ``[[W_cc, 0], [W_zc, I (x) W_F]]``:
    ``S[:nc, :nc]`` gets the LU of the core block ``(x, theta_hat)``,
    ``S[nc:nc + r, :r]`` that of the filter's ``W_F = I/(h gamma) - A_F`` and
    the next ``nc + r`` rows their inverses (a stage then costs two small
    matrix-vector products instead of two dependent triangular solves).
    Gradient: the estimate's rows depend on ``z`` (through ``(Y, Omega)``);
    ``S`` is the dense matrix (core and filter columns from ``J``, ``Jz``).
    """
    gd, P, dims, lin = _unpin_iteration_matrix(ref)
    S, J, core, piv, wk = lin.S, lin.J, lin.core, lin.piv, lin.wk
    r, o_A = dims.r, dims.o_A
    na = J.shape[0]
    nc = core.shape[0]
    if gd:
        for i in range(nc):
            for k in range(nc):
                S[i, k] = -J[core[i], k]
            S[i, i] += ig
        for i in range(r):
            for k in range(r):
                S[nc + i, k] = -P[o_A + i * r + k]
            S[nc + i, i] += ig
    else:
        _dense_matrix(ig, P, dims, lin)
    # one call site each for the factorisation and the inverse (inlined at numba IR level: a second site
    # compiles their code again): the blocks [0, nc) and [nc, nc + r) for G+D, the whole matrix otherwise
    for ib in range(2 if gd else 1):
        o = 0 if ib == 0 else nc
        nn = r if ib == 1 else (nc if gd else na)
        if gd:
            if not _inverse_at(S, o, nn, S, nc + r + o, piv):
                return False
        elif not _lu_factor_at(S, o, nn, piv):
            return False
    return True


@_inline
def _dense_matrix(ig, P, dims, lin):
    """``S = I/(h gamma) - J`` of :func:`_iteration_matrix` outside G+D's partitioned scheme (dense: core and
    filter columns from ``J``, ``Jz``)."""
    S, J, core = lin.S, lin.J, lin.core
    n, nz, ne, r, o_A = dims.n, dims.nz, dims.ne, dims.r, dims.o_A
    na = J.shape[0]
    nc = core.shape[0]
    for i in range(na):
        for k in range(na):
            S[i, k] = 0.0
    for i in range(na):
        for k in range(nc):
            S[i, core[k]] = -J[i, k]
    for c in range(dims.nch):
        base = n + c * r
        for i in range(r):
            for k in range(r):
                S[base + i, base + k] = -P[o_A + i * r + k]
    for i in range(ne):
        for j in range(nz):
            S[n + nz + i, n + j] = -lin.Jz[i, j]
    for i in range(na):
        S[i, i] += ig


@_inline
def _stage_argument(a, ta, s, U, Ys):
    na = a.shape[0]
    for i in range(na):
        Ys[i] = a[i]
    for j in range(s):      # the state's components innermost: contiguous rows of U, vectorised
        w = ta[s, j]
        for i in range(na):
            Ys[i] += w * U[j, i]


@_inline
def _stage_solve(s, h, d_s, tc, gd, dims, blk, lin):
    """``U[s] = (I/(h gamma) - J)^-1 (F_s + d_s h f_t + sum_j C_sj/h U_j)``, ``f_t = J[:, nc]``, ``F_s = blk.Fs``.

    With the factors of :func:`_iteration_matrix` (for G+D block forward
    substitution with the blocks' inverses); ``blk.err`` and ``lin.wk`` are scratch.
    """
    Fs, U, R = blk.Fs, blk.U, blk.err
    J, S, core, wk = lin.J, lin.S, lin.core, lin.wk
    n, r = dims.n, dims.r
    na = Fs.shape[0]
    nc = core.shape[0]
    hd = d_s * h
    for i in range(na):
        R[i] = Fs[i] + hd * J[i, nc]
    for j in range(s):
        w = tc[s, j] / h
        for i in range(na):
            R[i] += w * U[j, i]
    if not gd:
        _lu_solve_at(S, 0, na, lin.piv, R, 0)
        for i in range(na):
            U[s, i] = R[i]
        return
    # core block, then each filter channel: W_F u_z = R_z + J_zc u_c (inverses from _iteration_matrix)
    oc, of = nc + r, 2 * nc + r
    for k in range(nc):
        acc = 0.0
        for j in range(nc):
            acc += S[oc + k, j] * R[core[j]]
        wk[k] = acc
        U[s, core[k]] = acc
    if r == 1:      # first-order filters (the usual F(p) = lam / (p + lam)): one scalar a channel
        sf = S[of, 0]
        for c in range(dims.nch):
            acc = R[n + c]
            for k in range(nc):
                acc += J[n + c, k] * wk[k]
            U[s, n + c] = sf * acc
        return
    for c in range(dims.nch):
        base = n + c * r
        for i in range(r):
            acc = R[base + i]
            for k in range(nc):
                acc += J[base + i, k] * wk[k]
            wk[nc + i] = acc
        for i in range(r):
            acc = 0.0
            for k in range(r):
                acc += S[of + i, k] * wk[nc + k]
            U[s, base + i] = acc


@_inline
def _combine(a, U, tm, tme, a1, err):
    na = a.shape[0]
    for i in range(na):
        a1[i] = a[i]
        err[i] = 0.0
    for s in range(U.shape[0]):
        w, we = tm[s], tme[s]
        for i in range(na):
            a1[i] += w * U[s, i]
            err[i] += we * U[s, i]


@_inline
def _err_norm(err, y0, y1, atol, rtol, lo, hi):
    """RMS of ``err / (atol + rtol max(|y0|, |y1|))`` over components ``lo:hi``."""
    acc = 0.0
    for i in range(lo, hi):
        sc = atol + rtol * max(abs(y0[i]), abs(y1[i]))
        acc += (err[i] / sc) ** 2
    return np.sqrt(acc / max(hi - lo, 1))


@_entry
def _jacobian_at(ref, t, k_poly):
    """Finite-difference columns of the core ``(x, estimate)`` and of time into ``lin.J``; ``d(estimate)/dz``
    (gradient) into ``lin.Jz`` (``v_cur`` the filter inputs at ``t``; ``ref``: the run's ``(model, gd, autonomous,
    P, W, dims, blk, lin, cpl, v_cur)``). Returns the number of field evaluations."""
    model, gd, autonomous, P, W, dims, blk, lin, cpl, v_cur = _unpin_jacobian(ref)
    a, F0, Ys, Ft = blk.a, blk.F0, blk.Ys, blk.Ft
    J, core = lin.J, lin.core
    n, nz, ne, r, o_A = dims.n, dims.nz, dims.ne, dims.r, dims.o_A
    bd = cpl.bd
    na = a.shape[0]
    nc = core.shape[0]
    nfev = 0
    for i in range(na):
        Ys[i] = a[i]
    for k in range(nc):
        jj = core[k]
        dl = 1.4901161193847656e-08 * max(abs(a[jj]), 1e-3)
        Ys[jj] = a[jj] + dl
        dl = Ys[jj] - a[jj]
        model(0, t, Ys, P, bd, W, Ft)
        nfev += 1
        Ys[jj] = a[jj]
        for i in range(na):
            J[i, k] = (Ft[i] - F0[i]) / dl
    dl = 1.4901161193847656e-08 * max(abs(t), 1e-3)
    bd_t = cpl.bd_t
    if gd:
        _stage_bd(t + dl, k_poly, cpl, bd_t)
    else:
        for i in range(bd.shape[0]):
            bd_t[i] = bd[i]
    if autonomous:
        # the model does not depend on t: only the estimate's rows move, through (Delta, calY)(t)
        for i in range(na):
            Ft[i] = F0[i]
        if gd:
            model(3, 0.0, a, P, bd_t, W, Ft)
    else:
        model(0, t + dl, a, P, bd_t, W, Ft)
        nfev += 1
    for i in range(na):
        J[i, nc] = (Ft[i] - F0[i]) / dl
    if not gd:
        # the gradient estimate's rows depend on z through (Y, Omega): differences of the assembly
        for j in range(nz):
            jj = n + j
            dl = 1.4901161193847656e-08 * max(abs(a[jj]), 1e-3)
            Ys[jj] = a[jj] + dl
            dl = Ys[jj] - a[jj]
            for i in range(na):
                Ft[i] = F0[i]
            for c in range(dims.nch):
                base = n + c * r
                vc = v_cur[lin.ch_src[c]]
                for i in range(r):
                    s_ = P[o_A + r * r + i] * vc
                    for k in range(r):
                        s_ += P[o_A + i * r + k] * Ys[base + k]
                    Ft[base + i] = s_
            model(2, 0.0, Ys, P, W, W, Ft)
            model(3, 0.0, Ys, P, bd, W, Ft)
            Ys[jj] = a[jj]
            for i in range(ne):
                lin.Jz[i, j] = (Ft[n + nz + i] - F0[n + nz + i]) / dl
    return nfev


@_entry
def _ros_pass_at(ref, t, h, k_poly):
    """One Rosenbrock step of the smooth block from ``blk.a`` to ``blk.a1`` (error ``blk.err``), first stage
    from the ``k_poly`` nodes of :func:`_stage_poly`'s polynomial (see :func:`_stage_bd`); ``blk.F1`` = field at the end (``ref``: the run's ``(model, gd, P, W,
    tab, dims, blk, lin, cpl)``). Returns (evaluations, finite)."""
    model, gd, P, W, tab, dims, blk, lin, cpl = _unpin_ros_pass(ref)
    a, a1, U, Ys, Fs, F1 = blk.a, blk.a1, blk.U, blk.Ys, blk.Fs, blk.F1
    bd_s = cpl.bd_s
    ns = tab.m.shape[0]
    nfev = 0
    for s in range(ns):
        ts_ = t + tab.c[s] * h
        if s == 0:   # (Delta, calY)(t) is the polynomials' common node value bd, so F0 is the stage field
            for i in range(a.shape[0]):
                Fs[i] = blk.F0[i]
        else:
            _stage_argument(a, tab.a, s, U, Ys)
            if gd:
                _stage_bd(ts_, k_poly, cpl, bd_s)
                model(0, ts_, Ys, P, bd_s, W, Fs)
            else:
                model(0, ts_, Ys, P, cpl.bd, W, Fs)
            nfev += 1
        _stage_solve(s, h, tab.d[s], tab.C, gd, dims, blk, lin)
    _combine(a, U, tab.m, tab.e, a1, blk.err)
    if not _all_finite(a1):
        return nfev, False
    if gd:
        _stage_bd(t + h, k_poly, cpl, bd_s)
        model(0, t + h, a1, P, bd_s, W, F1)
    else:
        model(0, t + h, a1, P, cpl.bd, W, F1)
    nfev += 1
    return nfev, _all_finite(F1)
