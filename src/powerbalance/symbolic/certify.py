"""The bound of A4's Jacobian test over a box: ``lambda_min(P dW + dW^T P)`` for ``W = T G`` (remark P4).

:func:`_certify` proves it by interval arithmetic (:mod:`.intervals`) on a
bisection of the box: each cell's enclosure ``[M_c - R, M_c + R]`` of
``P T dG + (P T dG)^T`` is bounded below by ``lambda_min(M_c) - ||R||_inf``
(Weyl's inequality), less an allowance for the rounding of ``eigvalsh``.
:func:`_sampled_bound` is the fallback, not a proof: the minimum on a grid less
twice the largest neighbour slope times half the spacing.
"""

from __future__ import annotations

import numpy as np

from .intervals import _EPS, _down, _imatmul_const, _ival, _Unsupported, _up


def _lam(P, T, J):
    """lambda_min(P T J + (P T J)^T) for a stack of Jacobians J (N, p, q)."""
    A = np.einsum("ij,njk->nik", P @ T, J)
    M = A + np.transpose(A, (0, 2, 1))
    with np.errstate(all="ignore"):
        bad = ~np.all(np.isfinite(M), axis=(1, 2))
        M[bad] = 0.0
        lam = np.linalg.eigvalsh(M)[:, 0]
    lam[bad] = -np.inf
    return lam


def _certify(prob, c, max_cells):
    """Interval bound of ``lambda_min`` over ``prob.box`` for candidate ``c``, bisecting until each cell reaches
    half the sampled minimum; ``point`` is set where a cell's centre fails the test."""
    if not prob.symbolic:
        return dict(certified=False, bound=-np.inf, method="callable G: no interval evaluation", point=None)
    T, P = c["T"], c["P"]
    Jexpr = prob.Jexpr
    target = 0.5 * c["smin"]
    lo0, hi0 = prob.box[:, 0][None, :], prob.box[:, 1][None, :]
    cells_lo, cells_hi = lo0.copy(), hi0.copy()
    width0 = prob.box[:, 1] - prob.box[:, 0]
    cert_min = np.inf
    used = 0
    while cells_lo.shape[0]:
        if used + cells_lo.shape[0] > max_cells:
            return dict(certified=False, bound=-np.inf, method=f"interval inconclusive after {used} cells",
                        point=None)
        used += cells_lo.shape[0]
        try:
            bound = _cell_bounds(Jexpr, prob.params, T, P, cells_lo, cells_hi)
        except _Unsupported as exc:
            return dict(certified=False, bound=-np.inf, method=f"interval unsupported: {exc}", point=None)
        acc = bound >= target
        if np.any(acc):
            cert_min = min(cert_min, float(bound[acc].min()))
        rest_lo, rest_hi = cells_lo[~acc], cells_hi[~acc]
        if rest_lo.shape[0]:
            mid = 0.5 * (rest_lo + rest_hi)
            lam = _lam(P, T, prob.J(mid))
            k = int(np.argmin(lam))
            if lam[k] <= 0:
                return dict(certified=False, bound=-np.inf, method="interval", point=mid[k],
                            lam_at_point=float(lam[k]))
            rel = (rest_hi - rest_lo) / width0
            ax = np.argmax(rel, axis=1)
            half = mid[np.arange(mid.shape[0]), ax]
            lo_a, hi_a = rest_lo.copy(), rest_hi.copy()
            lo_b, hi_b = rest_lo.copy(), rest_hi.copy()
            hi_a[np.arange(mid.shape[0]), ax] = half
            lo_b[np.arange(mid.shape[0]), ax] = half
            cells_lo = np.vstack([lo_a, lo_b])
            cells_hi = np.vstack([hi_a, hi_b])
        else:
            cells_lo = cells_lo[:0]
    return dict(certified=True, bound=cert_min, method="interval", point=None, cells=used)


def _cell_bounds(Jexpr, params, T, P, lo, hi):
    """Lower bound of ``lambda_min(P T J + (P T J)^T)`` on each cell ``[lo, hi]`` (``-inf`` where not finite)."""
    B = lo.shape[0]
    env = {s: (lo[:, k].copy(), hi[:, k].copy()) for k, s in enumerate(params)}
    memo = {}
    p, q = Jexpr.shape
    Jlo, Jhi = np.empty((B, p, q)), np.empty((B, p, q))
    for i in range(p):
        for j in range(q):
            e = Jexpr[i, j]
            if e.is_Number:
                v = float(e)
                Jlo[:, i, j], Jhi[:, i, j] = (v, v) if (e.is_Integer or v == 0) else (_down(v), _up(v))
            else:
                Jlo[:, i, j], Jhi[:, i, j] = _ival(e, env, memo)
    Alo, Ahi = _imatmul_const(P @ T, Jlo, Jhi)
    Mlo = Alo + np.transpose(Alo, (0, 2, 1))
    Mhi = Ahi + np.transpose(Ahi, (0, 2, 1))
    Mlo, Mhi = _down(Mlo), _up(Mhi)
    if not (np.all(np.isfinite(Mlo)) and np.all(np.isfinite(Mhi))):
        fin = np.all(np.isfinite(Mlo), axis=(1, 2)) & np.all(np.isfinite(Mhi), axis=(1, 2))
    else:
        fin = np.ones(B, bool)
    Mc = 0.5 * (np.where(np.isfinite(Mlo), Mlo, 0) + np.where(np.isfinite(Mhi), Mhi, 0))
    R = _up(0.5 * (np.where(np.isfinite(Mhi), Mhi, 0) - np.where(np.isfinite(Mlo), Mlo, 0)))
    lam = np.linalg.eigvalsh(Mc)[:, 0]
    rnorm = np.abs(R).sum(axis=2).max(axis=1)
    slack = 8.0 * q * _EPS * np.abs(Mc).sum(axis=(1, 2))
    bound = lam - rnorm - slack
    bound[~fin] = -np.inf
    return bound


def _sampled_bound(prob, c, n_total=4096):
    """Grid minimum of ``lambda_min`` less the Lipschitz allowance (about ``n_total`` points; not a proof)."""
    q = prob.q
    per = max(2, int(round(n_total ** (1.0 / q))))
    axes = [np.linspace(lo, hi, per) for lo, hi in prob.box]
    grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(q, -1).T
    lam = _lam(c["P"], c["T"], prob.J(grid)).reshape([per] * q)
    k = np.unravel_index(int(np.argmin(lam)), lam.shape)
    gmin = float(lam[k])
    h = (prob.box[:, 1] - prob.box[:, 0]) / (per - 1)
    corr = 0.0
    for ax in range(q):
        L = np.nanmax(np.abs(np.diff(lam, axis=ax))) / h[ax]
        corr += 2.0 * L * h[ax] / 2.0
    bound = gmin - corr
    point = grid[np.ravel_multi_index(k, lam.shape)]
    return dict(certified=False, bound=bound, grid_min=gmin, method="sampled", point=point, lam_at_point=gmin,
                cells=grid.shape[0])
