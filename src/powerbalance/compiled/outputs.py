"""The loop's outputs: a row of ``t``, ``x``, the estimate, ``u`` and ``theta_used``, and the rows of a step's
continuous extension (:func:`_write_outputs_at`, a kernel called by its address, :mod:`.calls`)."""

from __future__ import annotations

from .jit import _entry, _inline, _unpin
from .kernels import _dense, _dense_prepare, _newton_divided, _newton_eval


@_inline
def _write_row(k, t, y, u, thu, dims, out):
    """Output row ``k``: ``t``, ``x`` and the estimate from ``y``, ``u``, ``theta_used``; the signals and
    ``Delta`` are written by the caller."""
    n, nz = dims.n, dims.nz
    out.t[k] = t
    for i in range(n):
        out.x[k, i] = y[i]
    for i in range(dims.ne):
        out.est[k, i] = y[n + nz + i]
    for i in range(dims.m):
        out.u[k, i] = u[i]
    for i in range(dims.q_used):
        out.thu[k, i] = thu[i]


_unpin_write_outputs = _unpin("_write_outputs")


@_entry
def _write_outputs_at(ref, t, h, t_new, k_out, n_hist):
    """Outputs in ``(t, t_new]``: continuous extension of ``a`` (dense-output matrix ``H`` of the tableau),
    Hermite signals, collocation polynomial of ``(Delta, calY)`` (its Newton form in ``cpl.pz``, ``cpl.pcoef``,
    which the next Rosenbrock pass rebuilds for its own); returns the next output index (``ref``: the run's
    ``(model, P, W, dims, H, blk, ends, cpl, hist, out)``, only the groups it reads)."""
    model, P, W, dims, H, blk, ends, cpl, hist, out = _unpin_write_outputs(ref)
    gd = dims.fs != 0
    my, p = dims.my, dims.p
    Ys, sgbuf, Ft = blk.Ys, hist.sgbuf, blk.Ft
    t_eval = out.t_eval
    na = blk.a.shape[0]
    nsg = my + p * my
    N = t_eval.shape[0]
    nk = H.shape[0]
    prepared = False
    tol = 1e-12 * max(1.0, abs(t_new))
    while k_out < N and t_eval[k_out] <= t_new + tol:
        to = t_eval[k_out]
        if to >= t_new - 0.1 * tol:
            for i in range(na):
                Ys[i] = blk.a1[i]
            for i in range(nsg):
                sgbuf[i] = ends.sig_end[i]
            _write_row(k_out, to, Ys, ends.u_end, ends.thu_end, dims, out)
            if gd:
                out.delta[k_out] = cpl.bd[0]
            else:
                model(6, t_new, Ys, P, W, W, Ft)
                out.delta[k_out] = Ft[0]
        else:
            if not prepared:
                _dense_prepare(H, blk.U, na, ends.Kd)
                if gd:      # Delta's rows from the step's collocation polynomial, in Newton form once a step
                    _newton_divided(cpl.cts, cpl.cdc, 4, cpl.pz, cpl.pcoef)
                prepared = True
            _dense(nk, ends.Kd, blk.a, blk.a1, blk.F0, blk.F1, h, (to - t) / h, na, Ys)
            model(5, to, Ys, P, W, W, W)
            _write_row(k_out, to, Ys, W[dims.o_u:], W[dims.o_thu:], dims, out)
            if gd:
                _newton_eval(hist.hz, hist.hcoef, 2 * (n_hist + 1), to - t, sgbuf)
                acc = cpl.pcoef[3, 0]
                for j in range(2, -1, -1):
                    acc = acc * (to - cpl.pz[j]) + cpl.pcoef[j, 0]
                out.delta[k_out] = acc
            else:
                model(1, to, Ys, P, W, W, Ft)
                model(2, 0.0, Ys, P, W, W, Ft)
                for i in range(nsg):
                    sgbuf[i] = W[dims.o_Y + i]
                model(6, to, Ys, P, W, W, Ft)
                out.delta[k_out] = Ft[0]
        for i in range(my):
            out.y[k_out, i] = sgbuf[i]
        for i in range(p * my):
            out.om[k_out, i] = sgbuf[my + i]
        k_out += 1
    return k_out
