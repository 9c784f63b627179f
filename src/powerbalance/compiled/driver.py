"""The scheme-agnostic integration loop (step control, dense output, statuses) and its compiled entry point."""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit, typeof, types
from numba.core.errors import NumbaExperimentalFeatureWarning

from . import warm as _warm
from .first_stage import _delta_calY, _first_stage_step, _radau_work
from .jit import _FASTMATH, _hot
from .kernels import _dense, _dense_prepare, _lagrange_first, _newton_eval
from .rosenbrock import _err_norm, _iteration_matrix, _jacobian, _ros_pass


@_hot
def _write_outputs(model, gd, t, h, t_new, k_out, t_eval, a, a1, F0, F1, U, Hd, Kd, P, W,
                   dims, n_hist, hz, hcoef, sgbuf, cts, cdc, bd, u_end, thu_end, sig_end, Ys, Ft,
                   out_t, out_x, out_u, out_est, out_thu, out_delta, out_y, out_om):
    """Outputs in ``(t, t_new]``: continuous extension of a, Hermite signals, collocation polynomial of b."""
    n, nz, ne, p, m, my, q_used = dims[0], dims[1], dims[2], dims[4], dims[6], dims[7], dims[8]
    o_u, o_thu = dims[12], dims[13]
    na = a.shape[0]
    nsg = my + p * my
    N = t_eval.shape[0]
    nk = Hd.shape[0]
    prepared = False
    tol = 1e-12 * max(1.0, abs(t_new))
    while k_out < N and t_eval[k_out] <= t_new + tol:
        to = t_eval[k_out]
        if to >= t_new - 0.1 * tol:
            for i in range(na):
                Ys[i] = a1[i]
            for i in range(m):
                out_u[k_out, i] = u_end[i]
            for i in range(q_used):
                out_thu[k_out, i] = thu_end[i]
            for i in range(nsg):
                sgbuf[i] = sig_end[i]
            if gd:
                out_delta[k_out] = bd[0]
            else:
                model(6, t_new, Ys, P, W, W, Ft)
                out_delta[k_out] = Ft[0]
        else:
            if not prepared:
                _dense_prepare(Hd, U, na, Kd)
                prepared = True
            _dense(nk, Kd, a, a1, F0, F1, h, (to - t) / h, na, Ys)
            model(5, to, Ys, P, W, W, W)
            for i in range(m):
                out_u[k_out, i] = W[o_u + i]
            for i in range(q_used):
                out_thu[k_out, i] = W[o_thu + i]
            if gd:
                _newton_eval(hz, hcoef, 2 * (n_hist + 1), to - t, sgbuf)
                out_delta[k_out] = _lagrange_first(cts, cdc, to)
            else:
                model(1, to, Ys, P, W, W, Ft)
                model(2, 0.0, Ys, P, W, W, Ft)
                for i in range(nsg):
                    sgbuf[i] = W[dims[14] + i]
                model(6, to, Ys, P, W, W, Ft)
                out_delta[k_out] = Ft[0]
        out_t[k_out] = to
        for i in range(n):
            out_x[k_out, i] = Ys[i]
        for i in range(ne):
            out_est[k_out, i] = Ys[n + nz + i]
        for i in range(my):
            out_y[k_out, i] = sgbuf[i]
        for i in range(p * my):
            out_om[k_out, i] = sgbuf[my + i]
        k_out += 1
    return k_out

def _work_arrays(y0, b0, P, dims, opts, tv, Hd):
    """The work arrays of one run of :func:`_loop`, allocated here so that the compiled loop allocates nothing
    and is the only compiled entry (a counted wrapper around it would re-optimise the whole loop once more:
    measured 6-9 s of the first compile)."""
    n, nz, ne, nb, p, q = (int(v) for v in dims[:6])
    m, my, q_used, nv, r = int(dims[6]), int(dims[7]), int(dims[8]), int(dims[17]), int(dims[10])
    o_est = int(dims[18])
    fs = int(dims[20])
    ns = tv.shape[1]
    na = n + nz + ne
    o_out = int(dims[21 + dims[9]])       # the first o_out estimator states feed only the estimate's rows
    nc = n + ne - o_out
    theta_g0 = P[o_est + 2 + q * p:o_est + 2 + q * p + p].copy() if fs == 1 or fs == 3 else np.zeros(p)
    nsg = my + p * my
    core = np.concatenate([np.arange(n), n + nz + o_out + np.arange(ne - o_out)]).astype(np.int64)
    e, z = np.empty, np.zeros
    n_pred_max = int(opts[12])
    nb1 = max(nb, 1)
    return (theta_g0, core, y0.copy(), b0.copy(), e(na), e(na), e(na), e(na), e(na), e((ns, na)), e(na), e(na),
            z((na, nc + 1)), z((max(ne, 1), max(nz, 1))), e((max(na, 2 * (nc + r)), max(na, nc))),
            e(max(na, nc + r), dtype=np.int64), e(nc + r), e(nv), z(1 + p), z(1 + p), z(1 + p), e((2 * p, p)),
            e((max(Hd.shape[0], 1), na)), z(n_pred_max + 3), z((n_pred_max + 3, 1 + p)), z(4), z((4, nb1)),
            z((4, 1 + p)), z((p, my)), z(my), z((3, p, my)), z((3, my)), z((3, nb1)), _radau_work(p, my), z(nb1),
            z(3), z((3, nsg)), z((3, nsg)), e(6), e((6, nsg)), e(6), e(nsg), e(nsg), e(m), e(q_used), e(nv),
            e(4 * p * my + 4 * my), e(4 * nb1))


def _loop(t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, RC, RA, RDD, out_t, out_x, out_u, out_est, out_thu,
          out_delta, out_y, out_om, counters, fstate, model,
          theta_g0, core, a, b, F0, F1, Fs, Ft, Ys, U, a1, err, J, Jz, S, piv, wk, v_cur, bd, bd_s, bd_t, mwork, Kd,
          pts_all, pdc_all, cts, cvals, cdc, Om0, Y0, Om_nodes, Y_nodes, Bst, rwork, err_b, hist_t, hist_v, hist_d,
          hz, hcoef, hQ, sgbuf, sig_end, u_end, thu_end, v_end, nodebuf, fsout):
    """The integration loop (see :func:`simulate_fast`); the work arrays come from :func:`_work_arrays`.
    Allocates nothing; returns the status."""
    n, nz, ne, nb, p, q = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]
    m, my, q_used, nch = dims[6], dims[7], dims[8], dims[9]
    max_steps = dims[11]
    o_u, o_thu, o_Y, o_Om, o_v, nv = dims[12], dims[13], dims[14], dims[15], dims[16], dims[17]
    o_est, o_A = dims[18], dims[19]
    r = dims[10]
    fs = dims[20]               # first stage: 0 inside the block, 1 G+D's, 2 the estimator's (ops 7, 8), 3 nG+D's
    gd = fs != 0                # partitioned scheme
    tm, tme, tct, tgs = tv[0], tv[1], tv[2], tv[3]
    gam = opts[0]
    rtol, atol, h_first, h_max, h_min, dt_fixed = opts[1], opts[2], opts[3], opts[4], opts[5], opts[6]
    corr_tol = opts[8]
    U1 = opts[9]
    expo = opts[10]
    autonomous = opts[11] != 0.0
    na = n + nz + ne
    nc = core.shape[0]
    N = t_eval.shape[0]
    gamma_g = P[o_est]
    mu = P[o_est + 2 + q * p + p] if fs == 3 else 0.0
    nsg = my + p * my
    n_pred_max = int(opts[12])
    n_pred = 0
    pts = pts_all[:4]
    pdc = pdc_all[:4]
    n_hist = np.int64(1)          # not the literal 1: a literal argument compiles its callees twice
    have_poly = False
    nfev = 0
    njev = 0
    nlu = 0
    nsteps = 0
    nrej = 0
    ncorr = 0
    status = 0
    hmin_used = np.inf
    hmax_used = 0.0

    t = t_eval[0]
    if fs == 1 or fs == 3:
        _delta_calY(b, p, theta_g0, bd, mwork)
    elif fs == 2:
        model(7, 0.0, b, P, W, W, bd)
    model(0, t, a, P, bd, W, F0)
    nfev += 1
    for i in range(nv):
        v_cur[i] = W[o_v + i]
    for i in range(nsg):
        hist_v[1, i] = W[o_Y + i]
    model(4, 0.0, a, P, F0, W, hist_d[1])
    hist_t[1] = t
    for i in range(my):
        Y0[i] = W[o_Y + i]
    for i in range(p):
        for k in range(my):
            Om0[i, k] = W[o_Om + i * my + k]
    out_t[0] = t
    for i in range(n):
        out_x[0, i] = a[i]
    for i in range(m):
        out_u[0, i] = W[o_u + i]
    for i in range(q_used):
        out_thu[0, i] = W[o_thu + i]
    for i in range(ne):
        out_est[0, i] = a[n + nz + i]
    out_delta[0] = bd[0]
    for i in range(nsg):
        if i < my:
            out_y[0, i] = W[o_Y + i]
        else:
            out_om[0, i - my] = W[o_Y + i]
    k_out = np.int64(1)           # not the literal 1 (see n_hist)
    counters[5] = 1

    h = dt_fixed if dt_fixed > 0.0 else h_first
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
            status = -2
            break
        src = 1 if (gd and have_poly) else 0
        if not jac_valid:
            nfev += _jacobian(model, gd, t, a, F0, P, bd, W, J, Jz, core, v_cur, dims, autonomous,
                              src, pts, pdc, cts, cdc, bd_t, Ys, Ft)
            njev += 1
            jac_valid = True
            h_lu = -1.0
        if h_try != h_lu:
            if not _iteration_matrix(S, J, core, nc, n, nz, ne, nch, r, P, o_A, Jz, gd, 1.0 / (h_try * gam),
                                     piv, wk):
                status = -4
                break
            nlu += 1
            h_lu = h_try
        # ---- smooth block, then first stage; redo the smooth step if the prediction was poor --------
        errn = 0.0
        n_pass = 0
        while True:
            n_pass += 1
            k, ok = _ros_pass(model, gd, t, h_try, a, F0, P, W, ta, tc, tm, tme, tct, tgs, S, piv, J, U, Ys, Fs, a1,
                              err, F1, src, pts, pdc, cts, cdc, bd, bd_s, core, n, nch, r, wk)
            nfev += k
            if not ok:
                errn = 1e300
                break
            errn = _err_norm(err, a, a1, atol, rtol, 0, na)
            for i in range(m):
                u_end[i] = W[o_u + i]
            for i in range(q_used):
                thu_end[i] = W[o_thu + i]
            for i in range(nv):
                v_end[i] = W[o_v + i]
            for i in range(nsg):
                sig_end[i] = W[o_Y + i]
            if not gd:
                break
            for i in range(nsg):
                hist_v[2, i] = sig_end[i]
            model(4, 0.0, a1, P, F1, W, hist_d[2])
            hist_t[2] = t + h_try
            eb = _first_stage_step(b, bd, t, h_try, hist_t, hist_v, hist_d, n_hist, RC, RA, RDD, U1, gamma_g, mu,
                                   Om0, Y0, Om_nodes, Y_nodes, p, my, hz, hcoef, hQ, sgbuf, Bst, rwork, err_b, cts,
                                   cvals, cdc, theta_g0, mwork, atol, rtol, model, fs, P, W, nodebuf, fsout)
            errn = max(errn, eb)
            if eb >= 1e300:
                break
            # the estimate's rows at the end, with the new first stage
            for i in range(1 + p):
                bd_s[i] = cdc[3, i]
            for i in range(na):
                Ft[i] = F1[i]
            model(3, 0.0, a1, P, bd_s, W, Ft)
            if n_pass == 1:
                ec = 0.0
                for i in range(ne):
                    ii = n + nz + i
                    sc = atol + rtol * max(abs(a[ii]), abs(a1[ii]))
                    ec += (0.5 * h_try * (Ft[ii] - F1[ii]) / sc) ** 2
                ec = np.sqrt(ec / ne)
                if ec > corr_tol:
                    src = 2          # redo with this step's first-stage polynomial
                    ncorr += 1
                    continue
            for i in range(ne):
                F1[n + nz + i] = Ft[n + nz + i]
            break
        if dt_fixed > 0.0:
            if errn >= 1e300:
                status = -1
                break
            errn = 0.0
        if errn > 1.0:
            nrej += 1
            reject_streak += 1
            jac_valid = reject_streak < 2   # re-evaluate the Jacobian after two rejections in a row
            fac = 0.2 if errn >= 1e300 else max(0.2, 0.9 * errn ** (-expo))
            h = h_try * fac
            if h < h_min:
                status = -1 if errn >= 1e300 else -2   # -1: the step collapsed on a non-finite field
                break
            continue
        reject_streak = 0
        # ---- accept -----------------------------------------------------------------------------
        t_new = t + h_try if not landing else t_end
        if gd:
            for i in range(nb):
                b[i] = Bst[2, i]
            for i in range(1 + p):
                bd[i] = cdc[3, i]
            # predictor history: append this step's nodes, keep the last n_pred_max points
            k0 = 0 if n_pred == 0 else 1
            for k in range(k0, 4):
                pts_all[n_pred] = cts[k]
                for i in range(1 + p):
                    pdc_all[n_pred, i] = cdc[k, i]
                n_pred += 1
            if n_pred > n_pred_max:
                sh = n_pred - n_pred_max
                for k in range(n_pred_max):
                    pts_all[k] = pts_all[k + sh]
                    for i in range(1 + p):
                        pdc_all[k, i] = pdc_all[k + sh, i]
                n_pred = n_pred_max
            pts = pts_all[:n_pred]
            pdc = pdc_all[:n_pred]
            have_poly = True
        k_out = _write_outputs(model, gd, t, h_try, t_new, k_out, t_eval, a, a1, F0, F1, U,
                               Hd, Kd, P, W, dims, n_hist, hz,
                              hcoef, sgbuf, cts, cdc, bd, u_end, thu_end, sig_end,
                              Ys, Ft, out_t, out_x, out_u, out_est, out_thu, out_delta, out_y, out_om)
        counters[5] = k_out
        for i in range(na):
            a[i] = a1[i]
            F0[i] = F1[i]
        for i in range(nv):
            v_cur[i] = v_end[i]
        for i in range(my):
            Y0[i] = sig_end[i]
        for i in range(p):
            for k in range(my):
                Om0[i, k] = sig_end[my + i * my + k]
        if gd:
            for k in range(2):
                hist_t[k] = hist_t[k + 1]
                for i in range(nsg):
                    hist_v[k, i] = hist_v[k + 1, i]
                    hist_d[k, i] = hist_d[k + 1, i]
            n_hist = 2
        t = t_new
        nsteps += 1
        jac_valid = False
        hmin_used = min(hmin_used, h_try)
        hmax_used = max(hmax_used, h_try)
        if nsteps >= max_steps and k_out < N:
            status = -5
            break
        if dt_fixed > 0.0:
            h = dt_fixed
        else:
            fac = 5.0 if errn == 0.0 else min(5.0, max(0.2, 0.9 * errn ** (-expo)))
            if gd:
                fac = min(fac, 3.0)   # the first-stage prediction extrapolates over the next step
            h = h_try * fac
    counters[0] = nsteps
    counters[1] = nrej
    counters[2] = nfev
    counters[3] = njev
    counters[4] = nlu
    counters[6] = status
    counters[7] = ncorr
    fstate[0] = t
    fstate[1] = hmin_used
    fstate[2] = hmax_used
    if fstate.shape[0] >= 3 + na:   # the last accepted smooth state, for the caller's diagnosis of a failure
        for i in range(na):
            fstate[3 + i] = a[i]
    return status


def _driver_signature():
    """Explicit signature of the inputs of :func:`_loop` (the work arrays follow). The model is one
    first-class function argument ``model(op, t, y, P, bd, W, out)`` (see :func:`_generate`), so the driver
    is compiled once and kept in numba's on-disk cache for every model."""
    f8, i8, vd = types.float64, types.int64, types.void
    v1, v2 = types.float64[::1], types.float64[:, ::1]
    model_t = types.FunctionType(vd(i8, f8, v1, v1, v1, v1, v1))
    args = (v1, v1, v1, v1, v1, types.int64[::1], v1, v2, v2, v2, v2, v1, v2, v1,
            v1, v2, v2, v2, v2, v1, v2, v2, types.int64[::1], v1, model_t)
    return args, model_t


_LOOP_DISPATCHER = []


def _driver():
    """The compiled driver ``run(*inputs)``: allocates the work arrays (:func:`_work_arrays`) and calls
    :func:`_loop`, compiled (or loaded from numba's cache) on first use."""
    def run(t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, *rest):
        work = _work_arrays(y0, b0, P, dims, opts, tv, Hd)
        if not _LOOP_DISPATCHER:
            args, _ = _driver_signature()
            sig = types.int64(*args, *(typeof(w) for w in work))
            with warnings.catch_warnings():
                # numba flags first-class function types as experimental; they are what lets the driver be cached
                warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
                _LOOP_DISPATCHER.append(njit(sig, cache=True, error_model="numpy", fastmath=_FASTMATH,
                                             _nrt=False)(_loop))
        status = _LOOP_DISPATCHER[0](t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, *rest, *work)
        if not _warm._LOADED:
            _warm.mark_driver_ready(_LOOP_DISPATCHER[0])
        return status
    return run
