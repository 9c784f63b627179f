"""The named layout of one compiled run: sizes and offsets, options, tableau, outputs and work arrays.

The compiled loop receives these named tuples (numba types each as a tuple whose fields are read by
name, at no cost at run time) instead of packed index arrays: :class:`Dims` (sizes and offsets of the
generated model's arrays), :class:`Opts` (tolerances and step control), :class:`Tableau` (the
Rosenbrock method's and Radau IIA's constants), :class:`Outputs` (the arrays the run writes) and the
work arrays of the smooth block (:class:`Smooth`) and of the first stage (:class:`FirstStage`), both
allocated in Python by :func:`work_arrays` so that nothing compiled allocates.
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
    """What a run writes: the output rows, ``counters`` (indices ``NSTEPS`` ...) and ``fstate``
    (``t``, the smallest and largest step, the last accepted smooth state)."""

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


class Smooth(NamedTuple):
    """Work arrays of the smooth block ``a = (x, xc, z, estimate)``: state, fields, stages, Jacobian, factors."""

    core: np.ndarray        # indices of the core (x, estimate) columns
    ch_src: np.ndarray      # filter input of each integrated channel
    a: np.ndarray           # state at the start of the step
    a1: np.ndarray          # ... at its end
    F0: np.ndarray          # fields at the start and end, of a stage, scratch
    F1: np.ndarray
    Fs: np.ndarray
    Ft: np.ndarray
    Ys: np.ndarray          # stage argument, output state
    U: np.ndarray           # stages (s, na)
    err: np.ndarray
    J: np.ndarray           # core and time columns (na, nc + 1)
    Jz: np.ndarray          # d(estimate)/dz (gradient scheme)
    S: np.ndarray           # factors of the iteration matrix (and inverses of its blocks)
    piv: np.ndarray
    wk: np.ndarray
    Kd: np.ndarray          # dense-output coefficients
    v_cur: np.ndarray       # filter inputs at the start and end
    v_end: np.ndarray
    u_end: np.ndarray       # u, theta_used and the signals (Y, Omega) at the end of the step
    thu_end: np.ndarray
    sig_end: np.ndarray


class FirstStage(NamedTuple):
    """Work arrays of the partitioned first stage ``b``: its state, collocation, predictor and signal history."""

    theta_g0: np.ndarray
    b: np.ndarray
    bd: np.ndarray          # (Delta, calY) at the start of the step, at a stage, at the Jacobian's time
    bd_s: np.ndarray
    bd_t: np.ndarray
    mwork: np.ndarray
    pts_all: np.ndarray     # predictor: times and (Delta, calY) of the last collocation nodes
    pdc_all: np.ndarray
    cts: np.ndarray         # this step's collocation polynomial: times, b, (Delta, calY)
    cvals: np.ndarray
    cdc: np.ndarray
    Om0: np.ndarray         # signals at the start and at the nodes
    Y0: np.ndarray
    Om_nodes: np.ndarray
    Y_nodes: np.ndarray
    Bst: np.ndarray         # stage values and error of the Radau step
    rwork: tuple
    err_b: np.ndarray
    hist_t: np.ndarray      # the last three accepted signal points: times, values, derivatives
    hist_v: np.ndarray
    hist_d: np.ndarray
    hz: np.ndarray          # their Hermite interpolant (Newton form)
    hcoef: np.ndarray
    hQ: np.ndarray
    sgbuf: np.ndarray
    nodebuf: np.ndarray     # flat buffers of the estimator's own step (ops 8, 7)
    fsout: np.ndarray


def work_arrays(y0, b0, P, dims: Dims, opts: Opts, tab: Tableau, ch_src, radau_work) -> tuple[Smooth, FirstStage]:
    """The work arrays of one run of :func:`.driver._loop`, allocated here so that the compiled loop allocates
    nothing and is the only compiled entry (a counted wrapper around it would re-optimise the whole loop once
    more: measured 6-9 s of the first compile). ``radau_work(p, m)`` gives the Radau step's own arrays."""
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
    smooth = Smooth(core=core, ch_src=np.ascontiguousarray(ch_src, dtype=np.int64), a=y0.copy(), a1=e(na),
                    F0=e(na), F1=e(na), Fs=e(na), Ft=e(na), Ys=e(na), U=e((ns, na)), err=e(na),
                    J=z((na, nc + 1)), Jz=z((max(ne, 1), max(nz, 1))),
                    S=e((max(na, 2 * (nc + r)), max(na, nc))), piv=e(max(na, nc + r), dtype=np.int64),
                    wk=e(nc + r), Kd=e((max(tab.H.shape[0], 1), na)), v_cur=e(nv), v_end=e(nv), u_end=e(m),
                    thu_end=e(dims.q_used), sig_end=e(nsg))
    first = FirstStage(theta_g0=theta_g0, b=b0.copy(), bd=z(1 + p), bd_s=z(1 + p), bd_t=z(1 + p),
                       mwork=e((2 * p, p)), pts_all=z(npm + 3), pdc_all=z((npm + 3, 1 + p)), cts=z(4),
                       cvals=z((4, nb1)), cdc=z((4, 1 + p)), Om0=z((p, my)), Y0=z(my), Om_nodes=z((3, p, my)),
                       Y_nodes=z((3, my)), Bst=z((3, nb1)), rwork=radau_work(p, my), err_b=z(nb1), hist_t=z(3),
                       hist_v=z((3, nsg)), hist_d=z((3, nsg)), hz=e(6), hcoef=e((6, nsg)), hQ=e(6), sgbuf=e(nsg),
                       nodebuf=e(4 * p * my + 4 * my), fsout=e(4 * nb1))
    return smooth, first
