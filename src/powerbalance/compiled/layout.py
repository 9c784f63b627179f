"""The named layout of one compiled run: sizes and offsets, options, tableau, outputs and work arrays.

The compiled loop receives these named tuples (numba types each as a tuple whose fields are read by
name, at no cost at run time) instead of packed index arrays: :class:`Dims` (sizes and offsets of the
generated model's arrays), :class:`Opts` (tolerances and step control), :class:`Tableau` (the
Rosenbrock method's and Radau IIA's constants), :class:`Outputs` (the output grid and the arrays the run
writes) and the work arrays of the smooth block (:class:`Smooth`: :class:`Block`, :class:`Linear`,
:class:`Ends`) and of the first stage (:class:`FirstStage`: :class:`Coupling`, :class:`History`,
:class:`Collocation`, :class:`RadauWork`), allocated in Python by :func:`work_arrays` so that nothing
compiled allocates.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# indices of Outputs.counters
NSTEPS, NREJ, NFEV, NJEV, NLU, KOUT, STATUS, NCORR = range(8)


class Dims(NamedTuple):
    """Sizes and offsets of one loop (see :func:`.model._generate` for ``P`` and ``W``)."""

    n: int          # smooth states before the filters: plant x and a dynamic controller's xc
    nz: int         # integrated filter states
    ne: int         # estimator states in the smooth block
    nb: int         # first-stage states (0 inside the block)
    p: int          # rows of Omega
    q: int          # estimated parameters
    m: int          # control inputs
    my: int         # columns of Omega (outputs of the regression)
    q_used: int     # parameters the controller receives
    nch: int        # integrated filter channels
    r: int          # filter order
    max_steps: int
    o_u: int        # offsets in W: u, theta_used, Y, Omega, the filter inputs v
    o_thu: int
    o_Y: int
    o_Om: int
    o_v: int
    nv: int         # filter inputs (all channels)
    o_est: int      # offsets in P: the estimator's constants, the filter matrix A_F
    o_A: int
    fs: int         # first stage: 0 inside the block, 1 G+D's, 2 the estimator's own (ops 7, 8), 3 normalised G+D's
    o_out: int      # the first o_out estimator states feed only the estimate's rows


class Opts(NamedTuple):
    """Tolerances and step control of one run."""

    gam: float          # the Rosenbrock method's gamma
    rtol: float
    atol: float
    h_first: float
    h_max: float
    h_min: float
    dt_fixed: float     # > 0: fixed step
    corr_tol: float
    U1: float           # Radau IIA's real eigenvalue (error estimate)
    expo: float         # step-size exponent 1 / (order of the error estimate + 1)
    autonomous: bool    # the model does not depend on t
    n_pred_max: int     # points of the first-stage predictor
    check_start: bool = False   # stop with status _START_NONFINITE when a signal at t = 0 is non-finite
    refresh_first_stage: bool = True   # a redone smooth pass integrates the first stage again (driver._trial_step)


class Tableau(NamedTuple):
    """The Rosenbrock method's coefficients and Radau IIA's (nodes, matrix, error weights)."""

    a: np.ndarray       # stage arguments (s, s)
    C: np.ndarray       # stage couplings C_sj / h (s, s)
    m: np.ndarray       # solution weights (s,)
    e: np.ndarray       # error weights (s,)
    c: np.ndarray       # stage times (s,)
    d: np.ndarray       # time-derivative weights (s,)
    H: np.ndarray       # dense output (k, s)
    radau_c: np.ndarray
    radau_a: np.ndarray
    radau_dd: np.ndarray


class Outputs(NamedTuple):
    """The output grid ``t_eval`` and what a run writes: the output rows, ``counters`` (indices ``NSTEPS`` ...)
    and ``fstate`` (``t``, the smallest and largest step, the last accepted smooth state)."""

    t_eval: np.ndarray
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    est: np.ndarray
    thu: np.ndarray
    delta: np.ndarray
    y: np.ndarray
    om: np.ndarray
    counters: np.ndarray
    fstate: np.ndarray


# The work arrays come in small groups, each kernel receiving the groups it uses: numba's compile time grows
# with the number of arrays a function receives (measured ~9 ms per array per function, a tuple's as much as
# separate arguments'), so one tuple of every work array passed to each kernel cost 20 s more of the first
# compile than the flat argument lists it replaced.

class Block(NamedTuple):
    """The smooth block ``a = (x, xc, z, estimate)`` over one step: states, fields, stages, error."""

    a: np.ndarray           # state at the start of the step
    a1: np.ndarray          # ... at its end
    F0: np.ndarray          # fields at the start and end, of a stage, scratch
    F1: np.ndarray
    Fs: np.ndarray
    Ft: np.ndarray
    Ys: np.ndarray          # stage argument, output state
    U: np.ndarray           # stages (s, na)
    err: np.ndarray


class Linear(NamedTuple):
    """The smooth block's Jacobian columns and the factors of its iteration matrix."""

    core: np.ndarray        # indices of the core (x, estimate) columns
    ch_src: np.ndarray      # filter input of each integrated channel
    J: np.ndarray           # core and time columns (na, nc + 1)
    Jz: np.ndarray          # d(estimate)/dz (gradient scheme)
    S: np.ndarray           # factors of the iteration matrix (and inverses of its blocks)
    piv: np.ndarray
    wk: np.ndarray


class Ends(NamedTuple):
    """Values kept at the end of a trial step, and the dense output's coefficients."""

    v_cur: np.ndarray       # filter inputs at the start and end
    v_end: np.ndarray
    u_end: np.ndarray       # u, theta_used and the signals (Y, Omega) at the end of the step
    thu_end: np.ndarray
    sig_end: np.ndarray
    Kd: np.ndarray


class Smooth(NamedTuple):
    """Work arrays of the smooth block."""

    blk: Block
    lin: Linear
    ends: Ends


class Coupling(NamedTuple):
    """What the smooth block reads of the first stage: ``(Delta, calY)`` held, at a stage, at the Jacobian's time,
    and the collocation polynomials it is interpolated from (the predictor's last nodes, this step's)."""

    bd: np.ndarray
    bd_s: np.ndarray
    bd_t: np.ndarray
    pts_all: np.ndarray     # predictor: times and (Delta, calY) of the last collocation nodes
    pdc_all: np.ndarray
    cts: np.ndarray         # this step's collocation polynomial: times, (Delta, calY)
    cdc: np.ndarray
    pz: np.ndarray          # the polynomial a Rosenbrock pass reads, in Newton form: nodes, divided differences
    pcoef: np.ndarray


class History(NamedTuple):
    """The last three accepted signal points (times, values, derivatives) and their Hermite interpolant."""

    hist_t: np.ndarray
    hist_v: np.ndarray
    hist_d: np.ndarray
    hz: np.ndarray          # Newton form
    hcoef: np.ndarray
    sgbuf: np.ndarray       # the interpolated signals (Y, Omega)


class Collocation(NamedTuple):
    """The first stage's state, its data at the collocation nodes and the step's stage values."""

    b: np.ndarray
    theta_g0: np.ndarray
    mwork: np.ndarray
    cvals: np.ndarray       # b at this step's collocation times
    Om0: np.ndarray         # signals at the start and at the nodes
    Y0: np.ndarray
    Om_nodes: np.ndarray
    Y_nodes: np.ndarray
    Bst: np.ndarray         # stage values and error of the Radau step
    err_b: np.ndarray
    nodebuf: np.ndarray     # flat buffers of the estimator's own step (ops 8, 7)
    fsout: np.ndarray


class RadauWork(NamedTuple):
    """Scratch of G+D's Radau IIA step (:func:`.first_stage._radau_first_stage`) for ``p`` parameters and ``m``
    outputs; ``nK = 3 m``, ``nc = p + 1`` columns (``theta_g`` and ``Phi``'s)."""

    Wc: np.ndarray          # (p, nc) the step's start, by columns
    Gr: np.ndarray          # (nK, nK) Gram blocks of the node data
    K: np.ndarray           # (nK, nK) collocation matrix, its inverse
    Ki: np.ndarray
    Rv: np.ndarray          # (nK, nc) right-hand sides
    Sv: np.ndarray          # (nK, nc) c Y - s
    Bc: np.ndarray          # (3, p, nc) stage values by columns
    Wm: np.ndarray          # (m, m) the error estimate's matrix, its inverse
    Wmi: np.ndarray
    pv: np.ndarray          # pivots
    pw: np.ndarray
    E: np.ndarray           # (p, nc) error, its base term, field, scratch
    base: np.ndarray
    T: np.ndarray
    Cw: np.ndarray          # (m, nc)
    x: np.ndarray           # (nK,)


def radau_work(p: int, m: int) -> RadauWork:
    """:class:`RadauWork` for ``p`` parameters and ``m`` outputs."""
    nK, nc = 3 * m, p + 1
    e = np.empty
    return RadauWork(Wc=e((p, nc)), Gr=e((nK, nK)), K=e((nK, nK)), Ki=e((nK, nK)), Rv=e((nK, nc)), Sv=e((nK, nc)),
                     Bc=e((3, p, nc)), Wm=e((m, m)), Wmi=e((m, m)), pv=e(nK, dtype=np.int64),
                     pw=e(m, dtype=np.int64), E=e((p, nc)), base=e((p, nc)), T=e((p, nc)), Cw=e((m, nc)), x=e(nK))


class FirstStage(NamedTuple):
    """Work arrays of the partitioned first stage ``b``."""

    cpl: Coupling
    hist: History
    col: Collocation
    rw: RadauWork


def work_arrays(y0, b0, P, dims: Dims, opts: Opts, tab: Tableau, ch_src) -> tuple[Smooth, FirstStage]:
    """The work arrays of one run of :func:`.driver._loop`, allocated here so that the compiled loop allocates
    nothing and is the only compiled entry (a counted wrapper around it would re-optimise the whole loop once
    more: measured 6-9 s of the first compile)."""
    n, nz, ne, nb, p, q = dims.n, dims.nz, dims.ne, dims.nb, dims.p, dims.q
    m, my, nv, r = dims.m, dims.my, dims.nv, dims.r
    ns = tab.m.shape[0]
    na = n + nz + ne
    nc = n + ne - dims.o_out
    o = dims.o_est + 2 + q * p
    theta_g0 = P[o:o + p].copy() if dims.fs in (1, 3) else np.zeros(p)
    nsg = my + p * my
    core = np.concatenate([np.arange(n), n + nz + dims.o_out + np.arange(ne - dims.o_out)]).astype(np.int64)
    e, z = np.empty, np.zeros
    npm = opts.n_pred_max
    nb1 = max(nb, 1)
    smooth = Smooth(
        blk=Block(a=y0.copy(), a1=e(na), F0=e(na), F1=e(na), Fs=e(na), Ft=e(na), Ys=e(na), U=e((ns, na)), err=e(na)),
        lin=Linear(core=core, ch_src=np.ascontiguousarray(ch_src, dtype=np.int64), J=z((na, nc + 1)),
                   Jz=z((max(ne, 1), max(nz, 1))), S=e((max(na, 2 * (nc + r)), max(na, nc))),
                   piv=e(max(na, nc + r), dtype=np.int64), wk=e(nc + r)),
        ends=Ends(v_cur=e(nv), v_end=e(nv), u_end=e(m), thu_end=e(dims.q_used), sig_end=e(nsg),
                  Kd=e((max(tab.H.shape[0], 1), na))))
    first = FirstStage(
        cpl=Coupling(bd=z(1 + p), bd_s=z(1 + p), bd_t=z(1 + p), pts_all=z(npm + 3), pdc_all=z((npm + 3, 1 + p)),
                     cts=z(4), cdc=z((4, 1 + p)), pz=z(max(npm + 3, 4)), pcoef=z((max(npm + 3, 4), 1 + p))),
        hist=History(hist_t=z(3), hist_v=z((3, nsg)), hist_d=z((3, nsg)), hz=e(6), hcoef=e((6, nsg)),
                     sgbuf=e(nsg)),
        col=Collocation(b=b0.copy(), theta_g0=theta_g0, mwork=e((2 * p + 2, p)), cvals=z((4, nb1)), Om0=z((p, my)),
                        Y0=z(my), Om_nodes=z((3, p, my)), Y_nodes=z((3, my)), Bst=z((3, nb1)), err_b=z(nb1),
                        nodebuf=e(4 * p * my + 4 * my), fsout=e(4 * nb1)),
        rw=radau_work(p, my))
    return smooth, first


#: work arrays of finished runs, by :func:`_work_key` (taken out while a run uses them, so two threads never share)
_WORK_CACHE: dict = {}
_WORK_CACHE_MAX = 16


def _work_key(dims: Dims, opts: Opts, tab: Tableau, ch_src) -> tuple:
    return dims, opts.n_pred_max, tab.m.shape[0], tab.H.shape[0], np.asarray(ch_src, dtype=np.int64).tobytes()


def take_work_arrays(y0, b0, P, dims: Dims, opts: Opts, tab: Tableau, ch_src):
    """``(key, smooth, first)``: :func:`work_arrays`, or those of an earlier run of the same layout (given back by
    :func:`give_back_work_arrays`) set to the state :func:`work_arrays` makes: measured ~25 us less a run.

    What :func:`work_arrays` zeroes is zeroed again and the start (``a``, ``b``, ``theta_g0``) copied in; the
    arrays it leaves uninitialised the loop writes before it reads. The outputs are never among them.
    """
    key = _work_key(dims, opts, tab, ch_src)
    hit = _WORK_CACHE.pop(key, None)
    if hit is None:
        return (key, *work_arrays(y0, b0, P, dims, opts, tab, ch_src))
    smooth, first = hit
    smooth.blk.a[:] = y0
    smooth.lin.J.fill(0.0)
    smooth.lin.Jz.fill(0.0)
    for arr in first.cpl:
        arr.fill(0.0)
    hist, col = first.hist, first.col
    hist.hist_t.fill(0.0)
    hist.hist_v.fill(0.0)
    hist.hist_d.fill(0.0)
    col.b[:] = b0
    p = dims.p
    if dims.fs in (1, 3):
        o = dims.o_est + 2 + dims.q * p
        col.theta_g0[:] = P[o:o + p]
    else:
        col.theta_g0.fill(0.0)
    for arr in (col.cvals, col.Om0, col.Y0, col.Om_nodes, col.Y_nodes, col.Bst, col.err_b):
        arr.fill(0.0)
    return key, smooth, first


def give_back_work_arrays(key, smooth: Smooth, first: FirstStage) -> None:
    """Keep a finished run's work arrays for the next run of the same layout (:func:`take_work_arrays`)."""
    if len(_WORK_CACHE) >= _WORK_CACHE_MAX:
        _WORK_CACHE.clear()
    _WORK_CACHE[key] = (smooth, first)
