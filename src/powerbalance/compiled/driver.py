"""The scheme-agnostic integration loop (step control, dense output, statuses) and its compiled entry point."""

from __future__ import annotations

import os
import warnings

import numpy as np
from numba import njit, typeof, types
from numba.core.errors import NumbaExperimentalFeatureWarning

from .._numba_compat import direct_entry
from . import warm as _warm
from .first_stage import _delta_calY, _first_stage_step
from .jit import _FASTMATH, _hot, _inline
from .kernels import _dense, _dense_prepare, _lagrange_first, _newton_eval
from .layout import KOUT, NCORR, NFEV, NJEV, NLU, NREJ, NSTEPS, STATUS, give_back_work_arrays, take_work_arrays
from .rosenbrock import _err_norm, _iteration_matrix, _jacobian, _ros_pass
from .status import _MAX_STEPS, _NONFINITE, _SINGULAR, _START_NONFINITE, _STEP_TOO_SMALL


# The pieces of the loop below are inlined into it at numba IR level (``_inline``): as separate functions each
# would be compiled on its own and receive its work arrays as arguments, measured 8 s more of the first compile.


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


@_hot
def _write_outputs(model, t, h, t_new, k_out, n_hist, P, W, dims, H, blk, ends, cpl, hist, out):
    """Outputs in ``(t, t_new]``: continuous extension of ``a`` (dense-output matrix ``H`` of the tableau),
    Hermite signals, collocation polynomial of ``b``; returns the next output index.

    Receives only the groups it reads (not the whole tableau nor the linear algebra's work): every array
    passed is copied into the call's arguments at each step (measured: a call passing ~60 arrays cost
    ~0.5 us)."""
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
                prepared = True
            _dense(nk, ends.Kd, blk.a, blk.a1, blk.F0, blk.F1, h, (to - t) / h, na, Ys)
            model(5, to, Ys, P, W, W, W)
            _write_row(k_out, to, Ys, W[dims.o_u:], W[dims.o_thu:], dims, out)
            if gd:
                _newton_eval(hist.hz, hist.hcoef, 2 * (n_hist + 1), to - t, sgbuf)
                out.delta[k_out] = _lagrange_first(cpl.cts, cpl.cdc, to)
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


@_inline
def _start(t, model, P, W, dims, blk, ends, cpl, hist, col, out):
    """The first stage's mixing and the field at ``t``, the signal history's first point and output row 0."""
    p, my, fs = dims.p, dims.my, dims.fs
    nsg = my + p * my
    if fs == 1 or fs == 3:
        _delta_calY(col.b, p, col.theta_g0, cpl.bd, col.mwork)
    elif fs == 2:
        model(7, 0.0, col.b, P, W, W, cpl.bd)
    model(0, t, blk.a, P, cpl.bd, W, blk.F0)
    for i in range(dims.nv):
        ends.v_cur[i] = W[dims.o_v + i]
    for i in range(nsg):
        hist.hist_v[1, i] = W[dims.o_Y + i]
    model(4, 0.0, blk.a, P, blk.F0, W, hist.hist_d[1])
    hist.hist_t[1] = t
    for i in range(my):
        col.Y0[i] = W[dims.o_Y + i]
        out.y[0, i] = W[dims.o_Y + i]
    for i in range(p):
        for k in range(my):
            col.Om0[i, k] = W[dims.o_Om + i * my + k]
    for i in range(p * my):
        out.om[0, i] = W[dims.o_Y + my + i]
    _write_row(0, t, blk.a, W[dims.o_u:], W[dims.o_thu:], dims, out)
    out.delta[0] = cpl.bd[0]


@_inline
def _start_finite(W, dims, blk, cpl):
    """Whether the signals at the start (``u``, ports, outputs, plant field, every filter input, ``theta_used``,
    ``Y``, ``Omega`` in ``W``), the field ``blk.F0`` and ``(Delta, calY)`` are finite (``Opts.check_start``)."""
    for i in range(dims.o_Om + dims.p * dims.my):
        if not np.isfinite(W[i]):
            return False
    for i in range(blk.F0.shape[0]):
        if not np.isfinite(blk.F0[i]):
            return False
    for i in range(cpl.bd.shape[0]):
        if not np.isfinite(cpl.bd[i]):
            return False
    return True


@_inline
def _end_of_step(W, dims, ends):
    """Keep ``u``, ``theta_used``, the filter inputs and the signals at the end of a trial step."""
    for i in range(dims.m):
        ends.u_end[i] = W[dims.o_u + i]
    for i in range(dims.q_used):
        ends.thu_end[i] = W[dims.o_thu + i]
    for i in range(dims.nv):
        ends.v_end[i] = W[dims.o_v + i]
    for i in range(ends.sig_end.shape[0]):
        ends.sig_end[i] = W[dims.o_Y + i]


@_inline
def _trial_step(model, gd, t, h, src, npts, n_hist, P, W, dims, opts, tab, ws, fw):
    """One trial step: the smooth block, then the first stage; the smooth step is redone once with this step's
    first-stage polynomial when the prediction was poor (error on the estimate's rows above ``corr_tol``).
    Returns (scaled error, 1e300 on failure; field evaluations; redone)."""
    n, nz, ne = dims.n, dims.nz, dims.ne
    na = n + nz + ne
    blk, cpl, hist = ws.blk, fw.cpl, fw.hist
    a, a1, F1, Ft = blk.a, blk.a1, blk.F1, blk.Ft
    sig_end = ws.ends.sig_end
    nfev = 0
    n_pass = 0
    redone = False
    while True:
        n_pass += 1
        k, ok = _ros_pass(model, gd, t, h, src, npts, P, W, tab, dims, blk, ws.lin, cpl)
        nfev += k
        if not ok:
            return 1e300, nfev, redone
        errn = _err_norm(blk.err, a, a1, opts.atol, opts.rtol, 0, na)
        _end_of_step(W, dims, ws.ends)
        if not gd:
            return errn, nfev, redone
        for i in range(sig_end.shape[0]):
            hist.hist_v[2, i] = sig_end[i]
        model(4, 0.0, a1, P, F1, W, hist.hist_d[2])
        hist.hist_t[2] = t + h
        eb = _first_stage_step(t, h, n_hist, model, P, W, dims, opts, tab, cpl, hist, fw.col, fw.rw)
        errn = max(errn, eb)
        if eb >= 1e300:
            return errn, nfev, redone
        # the estimate's rows at the end, with the new first stage
        for i in range(cpl.bd_s.shape[0]):
            cpl.bd_s[i] = cpl.cdc[3, i]
        for i in range(na):
            Ft[i] = F1[i]
        model(3, 0.0, a1, P, cpl.bd_s, W, Ft)
        if n_pass == 1:
            ec = 0.0
            for i in range(ne):
                ii = n + nz + i
                sc = opts.atol + opts.rtol * max(abs(a[ii]), abs(a1[ii]))
                ec += (0.5 * h * (Ft[ii] - F1[ii]) / sc) ** 2
            ec = np.sqrt(ec / ne)
            if ec > opts.corr_tol:
                src = 2          # redo with this step's first-stage polynomial
                redone = True
                continue
        for i in range(ne):
            F1[n + nz + i] = Ft[n + nz + i]
        return errn, nfev, redone


@_inline
def _accept_first_stage(n_pred, n_pred_max, dims, cpl, col):
    """Take the first stage's step: ``b``, ``(Delta, calY)`` at the end, and the step's nodes appended to the
    predictor's history (the last ``n_pred_max`` points kept); returns the history's length."""
    p1 = dims.p + 1
    for i in range(dims.nb):
        col.b[i] = col.Bst[2, i]
    for i in range(p1):
        cpl.bd[i] = cpl.cdc[3, i]
    k0 = 0 if n_pred == 0 else 1
    for k in range(k0, 4):
        cpl.pts_all[n_pred] = cpl.cts[k]
        for i in range(p1):
            cpl.pdc_all[n_pred, i] = cpl.cdc[k, i]
        n_pred += 1
    if n_pred > n_pred_max:
        sh = n_pred - n_pred_max
        for k in range(n_pred_max):
            cpl.pts_all[k] = cpl.pts_all[k + sh]
            for i in range(p1):
                cpl.pdc_all[k, i] = cpl.pdc_all[k + sh, i]
        n_pred = n_pred_max
    return n_pred


@_inline
def _advance(gd, dims, blk, ends, hist, col):
    """Make the step's end its start: state, field, filter inputs, signals, and the signal history."""
    my, p = dims.my, dims.p
    for i in range(blk.a.shape[0]):
        blk.a[i] = blk.a1[i]
        blk.F0[i] = blk.F1[i]
    for i in range(dims.nv):
        ends.v_cur[i] = ends.v_end[i]
    for i in range(my):
        col.Y0[i] = ends.sig_end[i]
    for i in range(p):
        for k in range(my):
            col.Om0[i, k] = ends.sig_end[my + i * my + k]
    if gd:
        nsg = ends.sig_end.shape[0]
        for k in range(2):
            hist.hist_t[k] = hist.hist_t[k + 1]
            for i in range(nsg):
                hist.hist_v[k, i] = hist.hist_v[k + 1, i]
                hist.hist_d[k, i] = hist.hist_d[k + 1, i]


@_inline
def _finish(t, hmin_used, hmax_used, blk, out):
    """The last time reached, the step sizes used and the last accepted smooth state (for the caller's
    diagnosis of a failure)."""
    out.fstate[0] = t
    out.fstate[1] = hmin_used
    out.fstate[2] = hmax_used
    na = blk.a.shape[0]
    if out.fstate.shape[0] >= 3 + na:
        for i in range(na):
            out.fstate[3 + i] = blk.a[i]


def _loop(P, W, dims, opts, tab, out, model, ws, fw):
    """The integration loop (see :func:`simulate_fast`) over ``out.t_eval``: step control over
    :func:`_trial_step`, outputs by :func:`_write_outputs`; the work arrays ``ws``, ``fw`` come from
    :func:`.layout.work_arrays`. Allocates nothing; returns the status (also ``out.counters[STATUS]``)."""
    gd = dims.fs != 0                # partitioned scheme
    h_max, h_min, dt_fixed = opts.h_max, opts.h_min, opts.dt_fixed
    blk, lin, ends = ws.blk, ws.lin, ws.ends
    cpl, hist, col = fw.cpl, fw.hist, fw.col
    t_eval = out.t_eval
    N = t_eval.shape[0]
    cnt = out.counters
    for i in range(cnt.shape[0]):
        cnt[i] = 0
    n_pred = 0
    n_hist = np.int64(1)          # not the literal 1: a literal argument compiles its callees twice
    status = 0
    hmin_used = np.inf
    hmax_used = 0.0
    t = t_eval[0]
    _start(t, model, P, W, dims, blk, ends, cpl, hist, col, out)
    cnt[NFEV] = 1
    k_out = np.int64(1)           # not the literal 1 (see n_hist)
    cnt[KOUT] = 1
    if opts.check_start and not _start_finite(W, dims, blk, cpl):
        cnt[STATUS] = _START_NONFINITE
        _finish(t, hmin_used, hmax_used, blk, out)
        return _START_NONFINITE
    h = dt_fixed if dt_fixed > 0.0 else opts.h_first
    h_lu = -1.0
    jac_valid = False
    reject_streak = 0
    t_end = t_eval[N - 1]
    while k_out < N:
        h_try = min(h, h_max)
        landing = False
        if t + h_try >= t_end - 1e-12 * max(1.0, abs(t_end)):
            h_try = t_end - t
            landing = True
        elif t + 1.5 * h_try > t_end and dt_fixed <= 0.0:
            h_try = 0.5 * (t_end - t)   # avoid a sliver step at the end
        if h_try < h_min and not landing:
            status = _STEP_TOO_SMALL
            break
        src = 1 if (gd and n_pred > 0) else 0
        npts = n_pred if n_pred > 0 else 4
        if not jac_valid:
            cnt[NFEV] += _jacobian(model, gd, t, src, npts, opts.autonomous, P, W, dims, blk, lin, cpl, ends.v_cur)
            cnt[NJEV] += 1
            jac_valid = True
            h_lu = -1.0
        if h_try != h_lu:
            if not _iteration_matrix(1.0 / (h_try * opts.gam), gd, P, dims, lin):
                status = _SINGULAR
                break
            cnt[NLU] += 1
            h_lu = h_try
        errn, k, redone = _trial_step(model, gd, t, h_try, src, npts, n_hist, P, W, dims, opts, tab, ws, fw)
        cnt[NFEV] += k
        if redone:
            cnt[NCORR] += 1
        if dt_fixed > 0.0:
            if errn >= 1e300:
                status = _NONFINITE
                break
            errn = 0.0
        if errn > 1.0:
            cnt[NREJ] += 1
            reject_streak += 1
            jac_valid = reject_streak < 2   # re-evaluate the Jacobian after two rejections in a row
            h = h_try * (0.2 if errn >= 1e300 else max(0.2, 0.9 * errn ** (-opts.expo)))
            if h < h_min:
                status = _NONFINITE if errn >= 1e300 else _STEP_TOO_SMALL   # non-finite: the step collapsed on it
                break
            continue
        reject_streak = 0
        t_new = t + h_try if not landing else t_end
        if gd:
            n_pred = _accept_first_stage(n_pred, opts.n_pred_max, dims, cpl, col)
        k_out = _write_outputs(model, t, h_try, t_new, k_out, n_hist, P, W, dims, tab.H, blk, ends, cpl, hist,
                               out)
        cnt[KOUT] = k_out
        _advance(gd, dims, blk, ends, hist, col)
        if gd:
            n_hist = 2
        t = t_new
        cnt[NSTEPS] += 1
        jac_valid = False
        hmin_used = min(hmin_used, h_try)
        hmax_used = max(hmax_used, h_try)
        if cnt[NSTEPS] >= dims.max_steps and k_out < N:
            status = _MAX_STEPS
            break
        if dt_fixed > 0.0:
            h = dt_fixed
        else:
            fac = 5.0 if errn == 0.0 else min(5.0, max(0.2, 0.9 * errn ** (-opts.expo)))
            if gd:
                fac = min(fac, 3.0)   # the first-stage prediction extrapolates over the next step
            h = h_try * fac
    cnt[STATUS] = status
    _finish(t, hmin_used, hmax_used, blk, out)
    return status


def _model_type():
    """numba type of the generated model ``model(op, t, y, P, bd, W, out)`` (see :func:`.model._generate`): one
    first-class function argument of the driver, so that the driver is compiled once and kept in numba's on-disk
    cache for every model."""
    f8, i8, v1 = types.float64, types.int64, types.float64[::1]
    return types.FunctionType(types.void(i8, f8, v1, v1, v1, v1, v1))


_LOOP_DISPATCHER = []     # [the compiled loop, its direct entry]
#: environment variable: "1" types the loop's arguments at every call (the dispatcher's check), not only the first
ENV_CHECK_TYPES = "POWERBALANCE_CHECK_DRIVER_TYPES"


def _driver():
    """The compiled driver ``run(y0, b0, P, W, dims, opts, tab, out, model, ch_src)``: takes the work arrays
    (:func:`.layout.take_work_arrays`: allocated, or an earlier run's reset) and calls :func:`_loop`, compiled
    (or loaded from numba's cache) on first use, with the signature of these named tuples. The first call goes
    through numba's dispatcher, which checks the arguments against that signature; later calls through its
    direct entry (:func:`powerbalance._numba_compat.direct_entry`: the argument types are fixed by the code
    that builds them, and the dispatcher's typing of ~80 arrays in named tuples cost ~50 us a run)."""
    def run(y0, b0, P, W, dims, opts, tab, out, model, ch_src):
        key, smooth, first = take_work_arrays(y0, b0, P, dims, opts, tab, ch_src)
        if len(_LOOP_DISPATCHER) == 2 and not os.environ.get(ENV_CHECK_TYPES):
            status = _LOOP_DISPATCHER[1](P, W, dims, opts, tab, out, model, smooth, first)
            give_back_work_arrays(key, smooth, first)    # not after an exception: the next run allocates its own
            return status
        if not _LOOP_DISPATCHER:
            v1 = types.float64[::1]
            sig = types.int64(v1, v1, typeof(dims), typeof(opts), typeof(tab), typeof(out), _model_type(),
                              typeof(smooth), typeof(first))
            with warnings.catch_warnings():
                # numba flags first-class function types as experimental; they are what lets the driver be cached
                warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
                _LOOP_DISPATCHER.append(njit(sig, cache=True, error_model="numpy", fastmath=_FASTMATH,
                                             _nrt=False)(_loop))
        status = _LOOP_DISPATCHER[0](P, W, dims, opts, tab, out, model, smooth, first)
        if len(_LOOP_DISPATCHER) == 1:
            _LOOP_DISPATCHER.append(direct_entry(_LOOP_DISPATCHER[0]))
        if not _warm._LOADED:
            _warm.mark_driver_ready(_LOOP_DISPATCHER[0])
        give_back_work_arrays(key, smooth, first)
        return status
    return run
