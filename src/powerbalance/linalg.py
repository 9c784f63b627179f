"""Small-matrix kernels: adjugate, determinant, exact gradient steps, small expm.

Everything here is compiled with numba and works on the small dense matrices
of the estimators (p, q of a few units). The kernels are shared by the
continuous-time dynamics and the sampled-data ``update`` of every estimator,
so both faces run the same arithmetic.

The kernels shared with the compiled engine (here, :mod:`.estimators._kernels`,
``_kernels_ext`` and ``_fields``) pin ``fastmath=False``: numba compiles a callee
with its caller's unset options (flags inheritance), so a kernel first compiled
from the engine's ``fastmath`` code would keep that arithmetic for the rest of
the process and in the disk cache, and the scipy engine's numbers would depend
on which ran first (measured: 3e-8 in theta_hat on the circuit, 7718 against
6951 evaluations).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "adjugate",
    "det_adj",
    "det_adj_into",
    "det_adj_lu_into",
    "exact_gradient_step",
    "expm_small",
    "phi1_times",
    "lu_factor_inplace",
    "norm1",
    "lu_solve_inplace",
    "sym_eig_into",
]


@njit(cache=True, fastmath=False)
def det_adj(A):
    """Determinant and adjugate of a square matrix, finite when ``A`` is singular.

    Cofactor formulas for size <= 3; for larger sizes an LU factorisation
    with complete pivoting (:func:`det_adj_lu_into`), which stays finite (and
    exact up to rounding) at rank deficiency, where ``det(A) * inv(A)`` or a
    solve would return NaN or raise.

    Parameters
    ----------
    A : ndarray, shape (p, p)

    Returns
    -------
    det : float
    adj : ndarray, shape (p, p)
        ``adj(A) @ A == A @ adj(A) == det(A) * I``.
    """
    adj = np.empty((A.shape[0], A.shape[0]))
    return det_adj_into(A, adj), adj


@njit(cache=True, fastmath=False)
def det_adj_into(A, adj):
    """:func:`det_adj` writing the adjugate into ``adj`` (p, p); returns the determinant."""
    p = A.shape[0]
    if p <= 3:
        return det_adj_small_into(A, adj)
    lu = np.empty((p + 2, p))
    for i in range(p):
        for j in range(p):
            lu[i, j] = A[i, j]
    return det_adj_lu_into(lu, adj)


@njit(cache=True, _nrt=False, fastmath=False)
def det_adj_lu_into(W, adj):
    """Determinant and adjugate of ``A = W[:p]`` (overwritten) into ``adj`` (p, p); ``W`` is (p + 2, p).

    Complete pivoting gives ``P A Q = L U`` with ``|u_11| >= |u_22| >= ...``
    and a zero trailing block at rank deficiency. From ``adj(XY) = adj(Y) adj(X)``
    and ``adj(X) = det(X) X^-1`` for the permutations and ``L``,

        ``adj(A) = det(P) det(Q) Q adj(U) L^-1 P``,

    where column ``j`` of ``adj(U)`` solves ``U x = det(U) e_j`` with
    ``x_j = prod_{k != j} u_kk`` and back substitution dividing by ``u_ii``
    for ``i < j`` only. That is exact for rank ``p`` and ``p - 1`` (the only
    zero pivot is the last) and ``adj(A) = 0`` below; nothing divides by a
    zero or tiny pivot. The last two rows of ``W`` hold the pivot indices.
    Allocates nothing.
    """
    p = adj.shape[0]
    rows = W[p]
    cols = W[p + 1]
    sign = 1.0
    rank = p
    for k in range(p):
        r, c, amax = k, k, 0.0
        for i in range(k, p):
            for j in range(k, p):
                if abs(W[i, j]) > amax:
                    r, c, amax = i, j, abs(W[i, j])
        rows[k] = r
        cols[k] = c
        if amax == 0.0:
            rank = k
            break
        if r != k:
            sign = -sign
            for j in range(p):
                W[k, j], W[r, j] = W[r, j], W[k, j]
        if c != k:
            sign = -sign
            for i in range(p):
                W[i, k], W[i, c] = W[i, c], W[i, k]
        for i in range(k + 1, p):
            W[i, k] /= W[k, k]
            for j in range(k + 1, p):
                W[i, j] -= W[i, k] * W[k, j]
    for i in range(p):
        for j in range(p):
            adj[i, j] = 0.0
    if rank < p - 1:
        return 0.0
    det = sign
    for k in range(p):
        det *= W[k, k]
    for j in range(p):                  # adj(U), upper triangular, column by column
        x = sign
        for k in range(p):
            if k != j:
                x *= W[k, k]
        adj[j, j] = x
        for i in range(j - 1, -1, -1):
            s = 0.0
            for k in range(i + 1, j + 1):
                s += W[i, k] * adj[k, j]
            adj[i, j] = -s / W[i, i]
    for r in range(p):                  # times L^-1 from the right: solve m L = n row by row
        for k in range(p - 2, -1, -1):
            s = adj[r, k]
            for i in range(k + 1, p):
                s -= adj[r, i] * W[i, k]
            adj[r, k] = s
    for k in range(p - 1, -1, -1):      # Q (.) : the column swaps, as row swaps, last first
        c = int(cols[k])
        if c != k:
            for j in range(p):
                adj[k, j], adj[c, j] = adj[c, j], adj[k, j]
    for k in range(p - 1, -1, -1):      # (.) P : the row swaps, as column swaps, last first
        r = int(rows[k])
        if r != k:
            for i in range(p):
                adj[i, k], adj[i, r] = adj[i, r], adj[i, k]
    return det


@njit(cache=True, _nrt=False, fastmath=False)
def det_adj_small_into(A, adj):
    """:func:`det_adj_into` for ``p <= 3`` (cofactor formulas; allocates nothing). NaN for larger ``p``.

    Compiled without reference counting (its callers in the compiled loop are, see
    :mod:`powerbalance.fast`): with it, each call increfs and decrefs both arrays.
    """
    p = A.shape[0]
    if p == 1:
        adj[0, 0] = 1.0
        return A[0, 0]
    if p == 2:
        adj[0, 0] = A[1, 1]
        adj[0, 1] = -A[0, 1]
        adj[1, 0] = -A[1, 0]
        adj[1, 1] = A[0, 0]
        return A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    if p == 3:
        (adj[0, 0], adj[0, 1], adj[0, 2], adj[1, 0], adj[1, 1], adj[1, 2], adj[2, 0], adj[2, 1], adj[2, 2],
         det) = adjugate3(A[0, 0], A[0, 1], A[0, 2], A[1, 0], A[1, 1], A[1, 2], A[2, 0], A[2, 1], A[2, 2])
        return det
    return np.nan


@njit(fastmath=False, inline="always")
def adjugate3(a, b, c, d, e, f, g, h, i):
    """The adjugate of ``[[a, b, c], [d, e, f], [g, h, i]]`` by rows, then its determinant (cofactor formulas):
    ``A^-1 = adj / det``. Inlined where it is called (scalars in, scalars out)."""
    k00 = e * i - f * h
    k01 = c * h - b * i
    k02 = b * f - c * e
    k10 = f * g - d * i
    k11 = a * i - c * g
    k12 = c * d - a * f
    k20 = d * h - e * g
    k21 = b * g - a * h
    k22 = a * e - b * d
    return k00, k01, k02, k10, k11, k12, k20, k21, k22, a * k00 + b * k10 + c * k20


def adjugate(A) -> np.ndarray:
    """Adjugate of a square matrix (finite when singular); see :func:`det_adj`."""
    from ._validation import finite_array

    A = np.ascontiguousarray(finite_array("A", A))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
    return det_adj(A)[1]


@njit(cache=True, fastmath=False)
def exact_gradient_step(theta, Phi, y, omega, gamma_h):
    """Advance ``theta' = g Omega (y - Omega^T theta)`` and ``Phi' = -g Omega Omega^T Phi`` exactly.

    With ``y`` and ``Omega`` held over a step, both equations share the
    transition matrix ``M = exp(-g h Omega Omega^T)`` (eqs. (thegt), (phit) of
    Lemma 1 and the gradient (graest)). Writing ``Omega = U S V^T`` (thin SVD),
    ``c_i = -expm1(-g h s_i^2)``::

        theta+ = theta - sum_i c_i u_i (u_i^T theta - v_i^T y / s_i)
        Phi+   = Phi   - sum_i c_i u_i (u_i^T Phi)

    For a single column (scalar regression) this is the rank-one closed form,
    computed without an SVD. Directions with ``s_i == 0`` are left untouched.
    The step is unconditionally stable and preserves
    ``theta - Phi theta_0 = (I - Phi) G`` whenever ``y = Omega^T G``.

    Parameters
    ----------
    theta : ndarray (p,)      updated in place
    Phi : ndarray (p, p)      updated in place (pass a (p, 0) array to skip)
    y : ndarray (m,)
    omega : ndarray (p, m)
    gamma_h : float           gain times step length, ``g * h``
    """
    p, m = omega.shape
    nphi = Phi.shape[1]
    if m == 1:
        nrm2 = 0.0
        for i in range(p):
            nrm2 += omega[i, 0] * omega[i, 0]
        if nrm2 == 0.0:
            return
        c = -np.expm1(-gamma_h * nrm2) / nrm2
        r = -y[0]
        for i in range(p):
            r += omega[i, 0] * theta[i]
        for i in range(p):
            theta[i] -= c * omega[i, 0] * r
        for j in range(nphi):
            s = 0.0
            for i in range(p):
                s += omega[i, 0] * Phi[i, j]
            for i in range(p):
                Phi[i, j] -= c * omega[i, 0] * s
        return
    U, s, Vt = np.linalg.svd(omega, full_matrices=False)
    for k in range(s.shape[0]):
        sk = s[k]
        if sk == 0.0:
            continue
        ck = -np.expm1(-gamma_h * sk * sk)
        r = 0.0
        for i in range(p):
            r += U[i, k] * theta[i]
        vy = 0.0
        for i in range(m):
            vy += Vt[k, i] * y[i]
        r -= vy / sk
        for i in range(p):
            theta[i] -= ck * U[i, k] * r
        for j in range(nphi):
            t = 0.0
            for i in range(p):
                t += U[i, k] * Phi[i, j]
            for i in range(p):
                Phi[i, j] -= ck * U[i, k] * t


@njit(cache=True, fastmath=False)
def norm1(A) -> float:
    """The 1-norm ``max_j sum_i |A_ij|`` of a small matrix (the scaling test of :func:`expm_small`)."""
    norm = 0.0
    for j in range(A.shape[1]):
        col = 0.0
        for i in range(A.shape[0]):
            col += abs(A[i, j])
        norm = max(norm, col)
    return norm


@njit(cache=True, fastmath=False)
def expm_small(A):
    """Matrix exponential of a small dense matrix (scaling and squaring, Taylor series).

    After scaling to ``||A / 2^s||_1 <= 1/2`` the series is summed until a term
    falls below ``2^-60`` of the sum in the 1-norm (at most degree 18, whose
    remainder is below ``0.5^19 / 19! < 1e-22``); squaring restores the scale.
    Written with explicit loops: for the sizes used here (q + 1 <= ~8) a BLAS
    call per product costs more than the arithmetic (measured 18 products at
    ~1 us each against ~0.3 us in loops for 3 x 3).
    """
    n = A.shape[0]
    norm = norm1(A)
    s = 0
    if norm > 0.5:
        s = int(np.ceil(np.log2(norm / 0.5)))
    scale = 1.0 / (2.0 ** s)
    B = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            B[i, j] = A[i, j] * scale
    E = np.eye(n)
    term = np.eye(n)
    tmp = np.empty((n, n))
    for k in range(1, 19):
        tnorm = 0.0
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += term[i, m] * B[m, j]
                tmp[i, j] = acc / k
                tnorm = max(tnorm, abs(tmp[i, j]))
        for i in range(n):
            for j in range(n):
                term[i, j] = tmp[i, j]
                E[i, j] += tmp[i, j]
        if tnorm <= 8.673617379884035e-19:      # 2^-60; ||E|| >= 1 - 1/2 after scaling
            break
    for _ in range(s):
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += E[i, m] * E[m, j]
                tmp[i, j] = acc
        for i in range(n):
            for j in range(n):
                E[i, j] = tmp[i, j]
    return E


@njit(cache=True, fastmath=False, inline="always")   # inlined: a call with five slices costs ~0.1 us of update
def phi1_series_into(J, v, h, out, term, tmp):
    """``out = h * phi_1(h J) v`` by its series ``sum_k (hJ)^k (h v) / (k + 1)!``, for ``|h| ||J||_1 <= 1/2``.

    ``J`` is flat, row-major ``(q, q)`` with ``q = v.shape[0]``; ``term`` and ``tmp`` (q,) are scratch. Summed as
    vectors: q^2 operations a term instead of the (q + 1)^3 of the augmented ``expm`` (measured ~0.1 us against
    ~0.9 us for q = 2). The series branch of :func:`phi1_times`, allocation-free.
    """
    q = v.shape[0]
    for i in range(q):
        term[i] = h * v[i]
        out[i] = term[i]
    for k in range(1, 19):
        tmax = 0.0
        omax = 0.0
        for i in range(q):
            acc = 0.0
            for m in range(q):
                acc += J[i * q + m] * term[m]
            tmp[i] = h * acc / (k + 1)
        for i in range(q):
            term[i] = tmp[i]
            out[i] += tmp[i]
            tmax = max(tmax, abs(tmp[i]))
            omax = max(omax, abs(out[i]))
        if tmax <= 8.673617379884035e-19 * omax:      # 2^-60 of the sum, as in expm_small
            break


@njit(cache=True, fastmath=False)
def phi1_times(J, v, h):
    """Return ``h * phi_1(h J) v`` with ``phi_1(z) = (e^z - 1) / z``.

    Computed as the last column of ``expm([[h J, h v], [0, 0]])``, which is exact
    for singular ``J`` (by :func:`phi1_series_into` when ``|h| ||J||_1 <= 1/2``, no
    scaling needed). This is the exponential-Euler increment used for the
    second stage of the estimators: exact when the vector field is affine.
    """
    q = J.shape[0]
    if abs(h) * norm1(J) <= 0.5:
        out = np.empty(q)
        phi1_series_into(np.ascontiguousarray(J).reshape(q * q), v, h, out, np.empty(q), np.empty(q))
        return out
    A = np.zeros((q + 1, q + 1))
    for i in range(q):
        for j in range(q):
            A[i, j] = h * J[i, j]
        A[i, q] = h * v[i]
    E = expm_small(A)
    return E[:q, q].copy()


@njit(cache=True, fastmath=False)
def lu_factor_inplace(A, piv):
    """LU factorisation with partial pivoting of a small dense matrix, in place.

    On return ``A`` holds ``L`` (unit lower, below the diagonal) and ``U``;
    ``piv[k]`` is the row swapped with row ``k``. Returns False when a pivot is
    exactly zero (singular matrix). Meant for the few-unit sizes of the
    compiled loop, where a LAPACK call costs more than the arithmetic.
    """
    n = A.shape[0]
    for k in range(n):
        pk = k
        amax = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > amax:
                amax = abs(A[i, k])
                pk = i
        piv[k] = pk
        if amax == 0.0:
            return False
        if pk != k:
            for j in range(n):
                tmp = A[k, j]
                A[k, j] = A[pk, j]
                A[pk, j] = tmp
        inv = 1.0 / A[k, k]
        for i in range(k + 1, n):
            A[i, k] *= inv
            lik = A[i, k]
            if lik != 0.0:
                for j in range(k + 1, n):
                    A[i, j] -= lik * A[k, j]
    return True


@njit(cache=True, fastmath=False)
def lu_solve_inplace(LU, piv, b):
    """Solve ``A x = b`` in place with the factors of :func:`lu_factor_inplace`."""
    n = LU.shape[0]
    for k in range(n):
        pk = piv[k]
        if pk != k:
            tmp = b[k]
            b[k] = b[pk]
            b[pk] = tmp
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= LU[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= LU[i, j] * b[j]
        b[i] = s / LU[i, i]


@njit(cache=True, fastmath=False)
def sym_eig_into(A, p, lam, V):
    """Eigen-decomposition ``A = V diag(lam) V^T`` of a small symmetric matrix by cyclic Jacobi rotations.

    ``A`` flat (p*p, row major) is overwritten (it ends diagonal); ``lam`` (p)
    receives the eigenvalues (unordered) and ``V`` flat (p*p) the orthonormal
    eigenvectors as columns. Allocation-free, so it runs inside code compiled
    without reference counting. Jacobi's method is backward stable and
    determines small eigenvalues of a positive semidefinite matrix to high
    relative accuracy (Demmel & Veselic, SIAM J. Matrix Anal. Appl. 13, 1992),
    which the mixing of LS+D and DREM needs in barely excited directions.
    A pair is rotated while ``|a_ij| > eps sqrt(|a_ii a_jj|)`` and sweeps stop
    when none is (at most 60): the criterion relative to the diagonal that the
    relative accuracy needs (Demmel & Veselic, §2); one relative to ``||A||_F``
    stops before a graded matrix's small eigenvalues are resolved (measured:
    ``Delta`` of the mixing off by a factor up to ~100 at a scaled determinant
    below 1e-8, 2e-6 relative at 1e-6; 5e-8 and 2e-10 with this one).
    """
    for i in range(p):
        for j in range(p):
            V[i * p + j] = 1.0 if i == j else 0.0
    for _sweep in range(60):
        rotated = False
        for i in range(p - 1):
            for j in range(i + 1, p):
                apq = A[i * p + j]
                if abs(apq) <= 1.1e-16 * np.sqrt(abs(A[i * p + i])) * np.sqrt(abs(A[j * p + j])):
                    continue            # (a NaN is rotated: it spreads to lam and V rather than being skipped)
                rotated = True
                tau = (A[j * p + j] - A[i * p + i]) / (2.0 * apq)
                if abs(tau) > 1e150:
                    t = 0.5 / tau
                else:
                    t = 1.0 / (abs(tau) + np.sqrt(1.0 + tau * tau))
                    if tau < 0.0:
                        t = -t
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = t * c
                for k in range(p):
                    aki = A[k * p + i]
                    akj = A[k * p + j]
                    A[k * p + i] = c * aki - s * akj
                    A[k * p + j] = s * aki + c * akj
                for k in range(p):
                    aik = A[i * p + k]
                    ajk = A[j * p + k]
                    A[i * p + k] = c * aik - s * ajk
                    A[j * p + k] = s * aik + c * ajk
                A[i * p + j] = 0.0
                A[j * p + i] = 0.0
                for k in range(p):
                    vki = V[k * p + i]
                    vkj = V[k * p + j]
                    V[k * p + i] = c * vki - s * vkj
                    V[k * p + j] = s * vki + c * vkj
        if not rotated:
            break
    for i in range(p):
        lam[i] = A[i * p + i]
