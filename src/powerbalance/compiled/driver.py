"""The scheme-agnostic integration loop (step control, dense output, statuses) and its compiled entry point."""

from __future__ import annotations

import os
import warnings

import numpy as np
from numba import njit, typeof, types
from numba.core.errors import NumbaExperimentalFeatureWarning

from .._numba_compat import direct_entry, llvm_opt
from . import calls
from . import warm as _warm
from .calls import (K_DELTA_CALY, K_ITERATION_MATRIX, K_JACOBIAN, K_OWN, K_RADAU, K_ROS_PASS, K_WRITE_OUTPUTS,
                    delta_calY, iteration_matrix, jacobian, own_first_stage, pin_iteration_matrix, pin_jacobian,
                    pin_own, pin_radau, pin_ros_pass, pin_write_outputs, radau_first_stage, ros_pass, write_outputs)
from .jit import _FASTMATH, _inline
from .kernels import _all_finite, _hermite_newton, _newton_eval
from .layout import KOUT, NCORR, NFEV, NJEV, NLU, NREJ, NSTEPS, STATUS, give_back_work_arrays, take_work_arrays
from .outputs import _write_row
from .rosenbrock import _err_norm, _stage_poly
from .status import _MAX_STEPS, _NONFINITE, _SINGULAR, _START_NONFINITE, _STEP_TOO_SMALL


#: positions in the loop's tuple ``rf`` of pinned arguments
R_ROS_PASS, R_JACOBIAN, R_ITERATION_MATRIX, R_WRITE_OUTPUTS, R_RADAU, R_OWN = range(6)

# The pieces of the loop below are inlined into it at numba IR level (``_inline``): as separate functions each
# would be compiled on its own and receive its work arrays as arguments, measured 8 s more of the first compile.



@_inline
def _pins(model, P, W, dims, opts, tab, out, ws, fw):
    """``rf``: the addresses of the kernels' arguments that stay the same for the run (:mod:`.calls`), stored in
    the frame of the function this is inlined into -- the loop, which the kernels run inside. Never a compiled
    function of its own: its frame, and the values, would be gone when it returns."""
    gd = dims.fs != 0
    blk, lin, ends, cpl, hist, col = ws.blk, ws.lin, ws.ends, fw.cpl, fw.hist, fw.col
    return (pin_ros_pass((model, gd, P, W, tab, dims, blk, lin, cpl)),
            pin_jacobian((model, gd, opts.autonomous, P, W, dims, blk, lin, cpl, ends.v_cur)),
            pin_iteration_matrix((gd, P, dims, lin)),
            pin_write_outputs((model, P, W, dims, tab.H, blk, ends, cpl, hist, out)),
            pin_radau((tab.radau_a, tab.radau_dd, col, fw.rw)),
            pin_own((model, P, W, col)))


@_inline
def _start(t, model, P, W, dims, blk, ends, cpl, hist, col, out, ka):
    """The first stage's mixing and the field at ``t``, the signal history's first point and output row 0."""
    p, my, fs = dims.p, dims.my, dims.fs
    nsg = my + p * my
    if fs == 1 or fs == 3:
        delta_calY(ka[K_DELTA_CALY], (col.b, p, col.theta_g0, cpl.bd, col.mwork))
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
def _first_stage_step(t, h, n_hist, model, P, W, dims, opts, tab, cpl, hist, col, ka, rf):
    """Radau IIA step of the first stage with ``(Y, Omega)`` interpolated from the signal history (the Hermite
    interpolant ``hist.hz``, ``hist.hcoef`` that :func:`_trial_step` builds).

    Inlined into the loop (IR level): as a compiled function of its own, the ~55 arrays it receives were copied
    into its arguments at every trial step (measured ~0.55 us a call, 0.28 ms of a 2.9 ms LS+D run on the
    circuit), for no measurable change of the driver's first compile.

    ``hist.hist_*[2]`` holds the end of the step. Fills the collocation polynomial
    ``(cts, cvals)`` and ``(Delta, calY)`` at its nodes (``cdc``, the start ``bd``
    given); returns the scaled error estimate (1e300 on failure). ``dims.fs = 1, 3``:
    G+D's first stage, normalised for ``fs = 3`` (:func:`_radau_first_stage`,
    eq. (aydelt)); ``fs = 2``: the estimator's own step and mixing, ops 8 and 7 of
    the generated model (``col.nodebuf``, ``col.fsout`` their flat buffers).
    """
    p, my, fs = dims.p, dims.my, dims.fs
    gamma_g = P[dims.o_est]
    mu = P[dims.o_est + 2 + dims.q * p + p] if fs == 3 else 0.0
    b, Bst, err_b, cvals = col.b, col.Bst, col.err_b, col.cvals
    bd, cts, cdc = cpl.bd, cpl.cts, cpl.cdc
    Om_nodes, Y_nodes, hist_v, sgbuf = col.Om_nodes, col.Y_nodes, hist.hist_v, hist.sgbuf
    RC = tab.radau_c
    nb = b.shape[0]
    mm = 2 * (n_hist + 1)
    for node in range(2):
        _newton_eval(hist.hz, hist.hcoef, mm, RC[node] * h, sgbuf)
        for i in range(my):
            Y_nodes[node, i] = sgbuf[i]
        for i in range(p):
            for k in range(my):
                Om_nodes[node, i, k] = sgbuf[my + i * my + k]
    for i in range(my):
        Y_nodes[2, i] = hist_v[2, i]
    for i in range(p):
        for k in range(my):
            Om_nodes[2, i, k] = hist_v[2, my + i * my + k]
    if fs != 2:
        if not radau_first_stage(ka[K_RADAU], (rf[R_RADAU], h, gamma_g, mu, opts.U1, opts.atol, opts.rtol)):
            return 1e300
    else:
        own_first_stage(ka[K_OWN], (rf[R_OWN], h, p, my))
    if not _all_finite(Bst[2]):
        return 1e300
    cts[0] = t
    for i in range(nb):
        cvals[0, i] = b[i]
    for i in range(bd.shape[0]):
        cdc[0, i] = bd[i]
    for node in range(3):
        cts[1 + node] = t + RC[node] * h
        for i in range(nb):
            cvals[1 + node, i] = Bst[node, i]
        if fs != 2:
            delta_calY(ka[K_DELTA_CALY], (Bst[node], p, col.theta_g0, cdc[1 + node], col.mwork))
        else:
            model(7, 0.0, Bst[node], P, W, W, cdc[1 + node])
    return _err_norm(err_b, b, Bst[2], opts.atol, opts.rtol, 0, nb)


@_inline
def _trial_step(model, t, h, k_poly, n_hist, P, W, dims, opts, tab, ws, fw, ka, rf):
    """One trial step: the smooth block, then the first stage; the smooth step is redone once with this step's
    first-stage polynomial when the prediction was poor (error on the estimate's rows above ``corr_tol``).
    Returns (scaled error, 1e300 on failure; field evaluations; redone).

    The redone pass moves the signals that drive the first stage. With ``opts.refresh_first_stage`` (G+D: its
    first stage has the gain ``gamma_g``, ~100 on the circuit) the first stage is integrated again on them;
    without (LS+D, DREM: integrals and filters of the signals, rate ~1) the first pass's is kept, the end of
    the redone pass already being its end, and only the signals' interpolant is rebuilt. Measured on the
    circuit (BENCHMARKS.md): G+D kept would move ``theta_hat`` by up to 1.6e-7 (4.5e-7 -> 6.0e-7 from the
    reference); LS+D's stays at 5.6e-7 and DREM's goes 3.1e-7 -> 2.0e-7, 5-6 % faster."""
    n, nz, ne = dims.n, dims.nz, dims.ne
    gd = dims.fs != 0
    na = n + nz + ne
    blk, cpl, hist = ws.blk, fw.cpl, fw.hist
    a, a1, F1, Ft = blk.a, blk.a1, blk.F1, blk.Ft
    sig_end = ws.ends.sig_end
    nfev = 0
    n_pass = 0
    redone = False
    eb_first = 0.0
    while True:
        n_pass += 1
        k, ok = ros_pass(ka[K_ROS_PASS], (rf[R_ROS_PASS], t, h, k_poly))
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
        # the signals' interpolant over the history and this pass's end (the first stage's node data, the outputs)
        _hermite_newton(hist.hist_t, t, hist.hist_v, hist.hist_d, 2 - n_hist, n_hist + 1, hist.hz, hist.hcoef)
        if n_pass == 2 and not opts.refresh_first_stage:
            return max(errn, eb_first), nfev, redone
        eb = _first_stage_step(t, h, n_hist, model, P, W, dims, opts, tab, cpl, hist, fw.col, ka, rf)
        eb_first = eb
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
                k_poly = _stage_poly(2, 4, cpl)      # redo with this step's first-stage polynomial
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


def _loop(P, W, dims, opts, tab, out, model, ws, fw, ka):
    """The integration loop (see :func:`simulate_fast`) over ``out.t_eval``: step control over
    :func:`_trial_step`, outputs by :func:`.outputs._write_outputs_at`; the work arrays ``ws``, ``fw`` come from
    :func:`.layout.work_arrays`. Allocates nothing; returns the status (also ``out.counters[STATUS]``)."""
    gd = dims.fs != 0                # partitioned scheme
    h_max, h_min, dt_fixed = opts.h_max, opts.h_min, opts.dt_fixed
    blk, ends = ws.blk, ws.ends
    cpl, hist, col = fw.cpl, fw.hist, fw.col
    rf = _pins(model, P, W, dims, opts, tab, out, ws, fw)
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
    _start(t, model, P, W, dims, blk, ends, cpl, hist, col, out, ka)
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
        k_poly = _stage_poly(src, npts, cpl) if gd else 0     # (Delta, calY) for the Jacobian and the pass
        if not jac_valid:
            cnt[NFEV] += jacobian(ka[K_JACOBIAN], (rf[R_JACOBIAN], t, k_poly))
            cnt[NJEV] += 1
            jac_valid = True
            h_lu = -1.0
        if h_try != h_lu:
            if not iteration_matrix(ka[K_ITERATION_MATRIX], (rf[R_ITERATION_MATRIX], 1.0 / (h_try * opts.gam))):
                status = _SINGULAR
                break
            cnt[NLU] += 1
            h_lu = h_try
        errn, k, redone = _trial_step(model, t, h_try, k_poly, n_hist, P, W, dims, opts, tab, ws, fw, ka, rf)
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
        k_out = write_outputs(ka[K_WRITE_OUTPUTS], (rf[R_WRITE_OUTPUTS], t, h_try, t_new, k_out, n_hist))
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


_LOOP_DISPATCHER = []     # [the compiled loop, its direct entry]
#: environment variable: "1" types the loop's arguments at every call (the dispatcher's check), not only the first
ENV_CHECK_TYPES = "POWERBALANCE_CHECK_DRIVER_TYPES"


def compile_loop(dims, opts, tab, out, smooth, first):
    """The loop's dispatcher, compiled (or loaded from numba's cache) on the first call in a process for the
    types of these named tuples (the same for every model: ``tests/test_engine_layout.py``). The kernels it
    calls are not compiled here (:mod:`.calls`)."""
    if not _LOOP_DISPATCHER:
        calls.kernel_calls()          # the table the calls are typed against, built before the loop's typing
        v1 = types.float64[::1]
        sig = types.int64(v1, v1, typeof(dims), typeof(opts), typeof(tab), typeof(out), calls.model_type(),
                          typeof(smooth), typeof(first), types.int64[::1])
        with warnings.catch_warnings():
            # numba flags first-class function types as experimental; they are what lets the driver be cached
            warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
            with llvm_opt(calls.OPT_LEVEL):
                _LOOP_DISPATCHER.append(njit(sig, cache=True, error_model="numpy", fastmath=_FASTMATH,
                                             _nrt=False)(_loop))
    return _LOOP_DISPATCHER[0]


def _driver():
    """The compiled driver ``run(y0, b0, P, W, dims, opts, tab, out, model, ch_src)``: takes the work arrays
    (:func:`.layout.take_work_arrays`: allocated, or an earlier run's reset) and calls :func:`_loop` (see
    :func:`compile_loop`) with the kernels' addresses (:func:`.calls.addresses`). The first call goes
    through numba's dispatcher, which checks the arguments against the loop's signature; later calls through its
    direct entry (:func:`powerbalance._numba_compat.direct_entry`: the argument types are fixed by the code
    that builds them, and the dispatcher's typing of ~80 arrays in named tuples cost ~50 us a run)."""
    def run(y0, b0, P, W, dims, opts, tab, out, model, ch_src):
        key, smooth, first = take_work_arrays(y0, b0, P, dims, opts, tab, ch_src)
        ka = calls.addresses(dims.fs)
        if len(_LOOP_DISPATCHER) == 2 and not os.environ.get(ENV_CHECK_TYPES):
            loop = _LOOP_DISPATCHER[1]
        else:
            loop = compile_loop(dims, opts, tab, out, smooth, first)
        status = loop(P, W, dims, opts, tab, out, model, smooth, first, ka)
        if len(_LOOP_DISPATCHER) == 1:
            _LOOP_DISPATCHER.append(direct_entry(_LOOP_DISPATCHER[0]))
        if calls.scheme_group(dims.fs) not in _warm._LOADED:
            _warm.mark_driver_ready(_LOOP_DISPATCHER[0], dims.fs)
        give_back_work_arrays(key, smooth, first)    # not after an exception: the next run allocates its own
        return status
    return run
