"""Exact, compiled filtering of sampled records (a rig's logs) by a bank of identical filters.

The regressions of Proposition 1 (eq. (dynext)) and Proposition 2 need, for
every logged signal ``v_j``, either ``F[v_j]`` (low-pass channel) or
``pF[v_j]`` (high-pass channel), where ``F(p)`` is the filter of eq. (f) or,
by remark P8, any strictly proper stable LTI filter with realisation
``z' = A z + B v`` (see :mod:`powerbalance.filters`; remark P6 is the
first-order case):

* low-pass:  ``F[v]  = C z``,            started at ``z(0) = 0``;
* high-pass: ``pF[v] = C (A z + B v)``,  started at the DC steady state
  ``z(0) = -A^{-1} B v(0)``,

so that ``pF[S] = F[dS/dt]`` and ``Y = Omega^T G(theta)`` hold from the first
sample.

Between two samples the inputs are taken linear in time (first-order hold),
and the filter state is advanced *exactly* for such inputs::

    z_{k+1} = Ad_k z_k + B0_k v_k + B1_k v_{k+1},
    Ad_k = e^{A h_k},
    B1_k = int_0^{h_k} e^{A (h_k - s)} B (s / h_k) ds,
    B0_k = int_0^{h_k} e^{A s} B ds - B1_k,          h_k = t_{k+1} - t_k,

the recursion of :class:`powerbalance.regression.SampledRegression`. The
triple ``(Ad, B0, B1)`` is read off ``expm`` of the augmented matrix
``[[A h, B h, 0], [0, 0, 1], [0, 0, 0]]``. For uniform stamps one triple
serves every step (computed by ``scipy.linalg.expm``); for irregular stamps
one triple per step is computed for all steps at once by a compiled
scaling-and-squaring Pade(13) exponential (Higham 2005) of the augmented
matrix, balanced by an exact power-of-two diagonal similarity. This works
for any pole configuration, including repeated poles such as
``100 / (p + 10)^2`` (companion matrices with repeated poles are defective,
so modal closed forms are not used). The recursion over the samples is one
compiled loop for all channels.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numba import njit

from ._validation import real_array
from .filters import LTIFilter, as_filter
from .linalg import norm1

__all__ = ["filter_bank", "foh_matrices"]

#: Steps whose per-step matrices are computed and consumed together (bounds the memory to
#: ``_CHUNK * (r^2 + 2 r)`` floats whatever the length of the record).
_CHUNK = 1 << 15

#: Relative tolerance on the steps for the one-step-matrix path.
UNIFORM_RTOL = 1e-12

#: Stamps within this many units in the last place of ``max |t|`` of the uniform grid
#: ``t_0 + k h`` are also treated as uniform (their differences jitter only by rounding).
UNIFORM_ULPS = 4.0


# ---------------------------------------------------------------------------------------------
# argument checks


def _first_bad_row(mask: np.ndarray) -> tuple[int, int | None]:
    """Row (and column for 2-D masks) of the first True entry of ``mask``."""
    flat = int(np.flatnonzero(mask.ravel())[0])
    if mask.ndim == 1:
        return flat, None
    return divmod(flat, mask.shape[1])


def check_times(name: str, t) -> np.ndarray:
    """``t`` as a finite, strictly increasing float vector of >= 2 samples.

    Errors name ``name`` and the first offending row.
    """
    arr = real_array(name, t)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D vector of sample times, got an array of shape {arr.shape}")
    if arr.shape[0] < 2:
        raise ValueError(f"{name}: expected at least 2 samples (N >= 2), got N = {arr.shape[0]}")
    bad = ~np.isfinite(arr)
    if bad.any():
        k, _ = _first_bad_row(bad)
        raise ValueError(f"{name}: expected finite sample times, got {name}[{k}] = {float(arr[k])!r} (first offending row {k})")
    dt = np.diff(arr)
    bad = ~(dt > 0.0)
    if bad.any():
        k = int(np.flatnonzero(bad)[0]) + 1
        kind = "duplicated stamp" if arr[k] == arr[k - 1] else "decreasing stamp"
        raise ValueError(
            f"{name}: expected strictly increasing sample times, got {name}[{k}] = {float(arr[k])!r} <= "
            f"{name}[{k - 1}] = {float(arr[k - 1])!r} ({kind}, first offending row {k})"
        )
    return np.ascontiguousarray(arr)


def check_rows(name: str, value, N: int, what: str = "sample time in t") -> np.ndarray:
    """``value`` as a finite float array with ``N`` rows (C-contiguous); errors give the first bad row."""
    arr = real_array(name, value)
    if arr.ndim == 0 or arr.shape[0] != N:
        raise ValueError(f"{name}: expected {N} rows (one per {what}), got an array of shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        k, j = _first_bad_row(bad.reshape(N, -1))
        col = "" if arr.ndim == 1 else f", column {j}"
        val = float(arr.reshape(N, -1)[k, j or 0])
        raise ValueError(f"{name}: expected finite values, got {val!r} at row {k}{col} (first offending row {k})")
    return np.ascontiguousarray(arr)


def _check_highpass(highpass, c: int) -> np.ndarray:
    arr = np.asarray(highpass)
    if arr.dtype != np.bool_:
        if arr.dtype.kind in "iu" and np.all((arr == 0) | (arr == 1)):
            arr = arr.astype(bool)
        else:
            raise TypeError(f"highpass: expected a boolean array of shape ({c},), got dtype {arr.dtype}")
    if arr.ndim == 0:
        arr = np.full(c, bool(arr))
    if arr.shape != (c,):
        raise ValueError(f"highpass: expected shape ({c},) (one flag per column of v), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def is_uniform(t: np.ndarray) -> bool:
    """True if one step length serves all of ``t``.

    Either all steps equal ``h = (t[-1] - t[0]) / (N - 1)`` to within
    :data:`UNIFORM_RTOL` (relative), or every stamp lies within
    :data:`UNIFORM_ULPS` units in the last place (of ``max |t|``) of the grid
    ``t_0 + k h``: then the differences jitter only because the stamps are
    rounded (``np.linspace(0, 400, 40001)`` has step jitter ~5e-12; Unix-time
    stamps ~1e-5) and the stamps carry no information beyond the grid.
    """
    N = t.shape[0]
    h = (t[-1] - t[0]) / (N - 1)
    dt = np.diff(t)
    if np.max(np.abs(dt - h)) <= UNIFORM_RTOL * h:
        return True
    grid = t[0] + np.arange(N) * h
    ulp = np.spacing(max(abs(t[0]), abs(t[-1])))
    return bool(np.max(np.abs(t - grid)) <= UNIFORM_ULPS * ulp)


# ---------------------------------------------------------------------------------------------
# step matrices


def foh_matrices(A, B, h: float):
    """Exact first-order-hold step ``z+ = Ad z + B0 v_k + B1 v_{k+1}`` over ``h`` (``scipy.linalg.expm``).

    Returns
    -------
    Ad : ndarray (r, r)
    B0, B1 : ndarray (r,)
    """
    r = A.shape[0]
    M = np.zeros((r + 2, r + 2))
    M[:r, :r] = A * h
    M[:r, r] = B * h
    M[r, r + 1] = 1.0
    E = scipy.linalg.expm(M)
    Ad = E[:r, :r]
    G1 = E[:r, r]        # int_0^h e^{A s} ds B
    G2 = E[:r, r + 1]    # int_0^h e^{A (h - s)} (s / h) ds B
    return Ad, G1 - G2, G2


_PADE13 = np.array([64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
                    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
                    40840800.0, 960960.0, 16380.0, 182.0, 1.0])
_THETA13 = 5.371920351148152


@njit(cache=True)
def _matmul(X, Y, out):
    n = X.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += X[i, k] * Y[k, j]
            out[i, j] = s


@njit(cache=True)
def _expm_pade13(X, b, E, X2, X4, X6, T1, T2, U, V):
    """``E = expm(X)`` by scaling and squaring with the [13/13] Pade approximant (Higham 2005)."""
    n = X.shape[0]
    norm = norm1(X)
    sq = 0
    if norm > _THETA13:
        sq = int(math.ceil(math.log2(norm / _THETA13)))
    scale = 2.0 ** (-sq)                     # exact
    for i in range(n):
        for j in range(n):
            T1[i, j] = X[i, j] * scale
    _matmul(T1, T1, X2)
    _matmul(X2, X2, X4)
    _matmul(X4, X2, X6)
    # U = X [X6 (b13 X6 + b11 X4 + b9 X2) + b7 X6 + b5 X4 + b3 X2 + b1 I]
    # V =    X6 (b12 X6 + b10 X4 + b8 X2) + b6 X6 + b4 X4 + b2 X2 + b0 I
    for i in range(n):
        for j in range(n):
            T2[i, j] = b[13] * X6[i, j] + b[11] * X4[i, j] + b[9] * X2[i, j]
    _matmul(X6, T2, U)
    for i in range(n):
        for j in range(n):
            U[i, j] += b[7] * X6[i, j] + b[5] * X4[i, j] + b[3] * X2[i, j]
        U[i, i] += b[1]
    # T2 <- X U (the odd part); reuse U for it afterwards
    _matmul(T1, U, T2)
    for i in range(n):
        for j in range(n):
            U[i, j] = b[12] * X6[i, j] + b[10] * X4[i, j] + b[8] * X2[i, j]
    _matmul(X6, U, V)
    for i in range(n):
        for j in range(n):
            V[i, j] += b[6] * X6[i, j] + b[4] * X4[i, j] + b[2] * X2[i, j]
        V[i, i] += b[0]
    # solve (V - U) E = (V + U), U = T2, by Gaussian elimination with partial pivoting
    for i in range(n):
        for j in range(n):
            X2[i, j] = V[i, j] - T2[i, j]
            E[i, j] = V[i, j] + T2[i, j]
    for k in range(n):
        p = k
        big = abs(X2[k, k])
        for i in range(k + 1, n):
            if abs(X2[i, k]) > big:
                big = abs(X2[i, k])
                p = i
        if p != k:
            for j in range(n):
                tmp = X2[k, j]
                X2[k, j] = X2[p, j]
                X2[p, j] = tmp
                tmp = E[k, j]
                E[k, j] = E[p, j]
                E[p, j] = tmp
        piv = X2[k, k]
        for i in range(k + 1, n):
            f = X2[i, k] / piv
            if f != 0.0:
                for j in range(k + 1, n):
                    X2[i, j] -= f * X2[k, j]
                for j in range(n):
                    E[i, j] -= f * E[k, j]
    for k in range(n - 1, -1, -1):
        for j in range(n):
            s = E[k, j]
            for l in range(k + 1, n):
                s -= X2[k, l] * E[l, j]
            E[k, j] = s / X2[k, k]
    for _ in range(sq):
        _matmul(E, E, T1)
        for i in range(n):
            for j in range(n):
                E[i, j] = T1[i, j]


@njit(cache=True)
def _foh_batch(A, B, h, d, b):
    """Per-step ``(Ad, B0, B1)`` for the steps ``h`` (see :func:`foh_matrices`).

    ``d`` (r + 2,) is a power-of-two diagonal similarity: ``expm`` is taken of
    ``D^{-1} M D`` and scaled back exactly.
    """
    r = A.shape[0]
    n = r + 2
    K = h.shape[0]
    Ad = np.empty((K, r, r))
    B0 = np.empty((K, r))
    B1 = np.empty((K, r))
    X = np.zeros((n, n))
    E = np.empty((n, n))
    X2 = np.empty((n, n))
    X4 = np.empty((n, n))
    X6 = np.empty((n, n))
    T1 = np.empty((n, n))
    T2 = np.empty((n, n))
    U = np.empty((n, n))
    V = np.empty((n, n))
    X[r, r + 1] = d[r + 1] / d[r]
    for k in range(K):
        hk = h[k]
        for i in range(r):
            for j in range(r):
                X[i, j] = A[i, j] * hk * (d[j] / d[i])
            X[i, r] = B[i] * hk * (d[r] / d[i])
        _expm_pade13(X, b, E, X2, X4, X6, T1, T2, U, V)
        for i in range(r):
            for j in range(r):
                Ad[k, i, j] = E[i, j] * (d[i] / d[j])
            g1 = E[i, r] * (d[i] / d[r])
            g2 = E[i, r + 1] * (d[i] / d[r + 1])
            B0[k, i] = g1 - g2
            B1[k, i] = g2
    return Ad, B0, B1


def _balancing(A, B, h: float) -> np.ndarray:
    """Power-of-two diagonal ``d`` balancing the augmented matrix at the step ``h`` (exact similarity)."""
    r = A.shape[0]
    M = np.zeros((r + 2, r + 2))
    M[:r, :r] = A * h
    M[:r, r] = B * h
    M[r, r + 1] = 1.0
    _, (scale, _) = scipy.linalg.matrix_balance(M, permute=False, separate=True)
    d = np.asarray(scale, dtype=float)
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0):  # pragma: no cover - LAPACK guarantees this
        d = np.ones(r + 2)
    return np.exp2(np.round(np.log2(d)))                  # keep it exact: powers of two


def step_matrices(filter: LTIFilter, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step ``(Ad (K, r, r), B0 (K, r), B1 (K, r))`` for the steps ``dt`` (K,), all at once, compiled."""
    F = as_filter(filter)
    dt = np.ascontiguousarray(dt, dtype=float)
    d = _balancing(F.A, F.B, float(np.median(dt)))
    return _foh_batch(np.ascontiguousarray(F.A), np.ascontiguousarray(F.B), dt, d, _PADE13)


# ---------------------------------------------------------------------------------------------
# the recursion


@njit(cache=True)
def _emit(z, vk, hp, A, B, C, out_row):
    c, r = z.shape
    for j in range(c):
        s = 0.0
        if hp[j]:
            for i in range(r):
                w = B[i] * vk[j]
                for l in range(r):
                    w += A[i, l] * z[j, l]
                s += C[i] * w
        else:
            for i in range(r):
                s += C[i] * z[j, i]
        out_row[j] = s


@njit(cache=True)
def _run(Ad, B0, B1, A, B, C, v, hp, z, out, k0, k1, emit_first):
    """Advance the bank from sample ``k0`` to ``k1`` writing ``out[k0 + 1 .. k1]`` (and ``out[k0]``).

    ``Ad, B0, B1`` hold one step (leading size 1, used for every step) or one
    per step (``k1 - k0`` of them). ``z`` (c, r) is the state at ``k0`` on entry
    and at ``k1`` on return.
    """
    c, r = z.shape
    per_step = Ad.shape[0] > 1
    tmp = np.empty(r)
    if emit_first:
        _emit(z, v[k0], hp, A, B, C, out[k0])
    for k in range(k0 + 1, k1 + 1):
        m = k - k0 - 1 if per_step else 0
        for j in range(c):
            va = v[k - 1, j]
            vb = v[k, j]
            for i in range(r):
                s = 0.0
                for l in range(r):
                    s += Ad[m, i, l] * z[j, l]
                tmp[i] = s + B0[m, i] * va + B1[m, i] * vb
            for i in range(r):
                z[j, i] = tmp[i]
        _emit(z, v[k], hp, A, B, C, out[k])


def filter_bank(filter: LTIFilter, t, v, highpass) -> np.ndarray:
    """Filter every column of a sampled record by ``F`` or ``pF``, exactly for first-order-hold inputs.

    Output column ``j`` is ``F[v_j]`` (``highpass[j]`` False) or
    ``pF[v_j] = C (A z + B v_j)`` (``highpass[j]`` True), the signals of
    Proposition 1, eq. (dynext) (realisation of remark P6, any strictly proper
    stable filter by remark P8). Low-pass channels start at ``z = 0``,
    high-pass channels at the DC steady state ``z = -A^{-1} B v_j(t_0)``,
    which makes ``pF[v] = F[dv/dt]`` from the first sample. Between samples
    the inputs are linear in time and the filter is advanced exactly:
    ``z_{k+1} = Ad z_k + B0 v_k + B1 v_{k+1}``, the recursion of
    :class:`powerbalance.regression.SampledRegression`.

    Parameters
    ----------
    filter : LTIFilter
        Or anything :func:`powerbalance.filters.as_filter` accepts (``lam``, ``(num, den)``).
    t : array_like (N,)
        Strictly increasing finite sample times, ``N >= 2``; the steps may be
        irregular (one exact step matrix per step, computed all at once) or
        uniform (one step matrix, see :func:`is_uniform`).
    v : array_like (N, c) or (N,)
        Finite samples of the ``c`` channels (1-D: one channel, 1-D result).
    highpass : array_like (c,) of bool, or a bool for all channels

    Returns
    -------
    ndarray (N, c) (or (N,) for 1-D ``v``)

    Raises
    ------
    ValueError
        Naming ``t``, ``v`` or ``highpass`` and the first offending row.

    Examples
    --------
    >>> import numpy as np
    >>> from powerbalance.filters import first_order
    >>> t = np.linspace(0.0, 1.0, 101)
    >>> out = filter_bank(first_order(10.0), t, np.column_stack([t, t]), [False, True])
    >>> bool(abs(out[-1, 0] - (1.0 - (1.0 - np.exp(-10.0)) / 10.0)) < 1e-12)   # F[t], exact
    True
    """
    F = as_filter(filter)
    t = check_times("t", t)
    N = t.shape[0]
    v = check_rows("v", v, N)
    one_d = v.ndim == 1
    if one_d:
        v = v.reshape(N, 1)
    elif v.ndim != 2:
        raise ValueError(f"v: expected an array of shape (N, c) = ({N}, c), got shape {v.shape}")
    c = v.shape[1]
    hp = _check_highpass(highpass, c)
    A = np.ascontiguousarray(F.A, dtype=float)
    B = np.ascontiguousarray(F.B, dtype=float)
    C = np.ascontiguousarray(F.C, dtype=float)
    r = F.order
    z = np.zeros((c, r))
    z[hp] = np.outer(v[0, hp], F._hp_start)      # DC steady state of the high-pass channels
    out = np.empty((N, c))
    if is_uniform(t):
        Ad, B0, B1 = foh_matrices(A, B, (t[-1] - t[0]) / (N - 1))
        _run(np.ascontiguousarray(Ad).reshape(1, r, r), B0.reshape(1, r).copy(), B1.reshape(1, r).copy(),
             A, B, C, v, hp, z, out, 0, N - 1, True)
    else:
        dt = np.diff(t)
        d = _balancing(A, B, float(np.median(dt)))
        for k0 in range(0, N - 1, _CHUNK):
            k1 = min(k0 + _CHUNK, N - 1)
            Ad, B0, B1 = _foh_batch(A, B, dt[k0:k1], d, _PADE13)
            _run(Ad, B0, B1, A, B, C, v, hp, z, out, k0, k1, k0 == 0)
    return out[:, 0] if one_d else out
