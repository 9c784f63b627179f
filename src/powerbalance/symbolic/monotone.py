"""Assumption A4: find ``T`` and ``P`` such that ``W = T G`` is strongly P-monotone, and certify it.

A4 (eq. (monpro-S)) asks for ``(a - b)^T P [W(a) - W(b)] >= rho |a - b|^2``.
For a differentiable ``W`` on a convex box this holds with ``rho`` exactly
when ``P dW(theta) + dW(theta)^T P >= 2 rho I`` at every point of the box
(the Jacobian test of remark P4): integrate ``dW`` along the segment from
``b`` to ``a``, which stays in the box.

:func:`check_monotone` searches candidates ``T`` (ordered selections of
``q`` rows of ``G`` with signs, ``dG(c)^T`` and ``dG(c)^+`` at the box centre
``c``) and ``P`` (identity, and the solution of the Lyapunov equation
``P A + A^T P = 2 I`` for ``A = T dG(c)``), screens them on samples and then
bounds ``lambda_min(P dW + dW^T P)`` over the box:

* ``certified=True`` (``method="interval"``): ``G`` is sympy and every
  function in ``dG`` is supported by the interval evaluator (``+``, ``*``,
  powers, ``exp``, ``log``, ``sin``, ``cos``, ``atan``, ``tanh``, ``Abs``).
  Each cell of a bisection of the box gets an interval matrix
  ``[M_c - R, M_c + R]`` (outward rounding by ``nextafter``, 2 ulps for
  library functions) and the bound ``lambda_min(M_c) - ||R||_inf`` (Weyl's
  inequality, ``||R||_2 <= ||R||_inf`` for the symmetric radius matrix) minus
  an allowance for the rounding of ``eigvalsh``. The reported ``rho`` is a
  proof for every pair ``a, b`` in the box, up to the correctness of the
  platform's ``libm`` to 2 ulps.
* ``certified=False`` (``method="sampled"``): ``G`` is a callable (Jacobian
  by the user or central differences) or the interval evaluator does not
  support it. ``lambda_min`` is evaluated on a grid and reduced by twice the
  largest slope seen between grid neighbours times half the grid spacing.
  This is *not* a proof: it holds if ``lambda_min`` has a Lipschitz constant
  at most twice the largest observed slope (and, with central differences, up
  to their O(h^2) error).

When ``W`` is affine (constant Jacobian) the certificate holds on all of
``R^q``, as A4 asks (``global_certificate=True``); otherwise it holds on the box
only, where the estimates must then stay.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import sympy as sp

from .values import to_matrix

__all__ = ["MonotoneResult", "MonotonicityError", "check_monotone"]

_EPS = np.finfo(float).eps


class MonotonicityError(ValueError):
    """``T G`` is not strongly P-monotone (assumption A4) for the T, P found or given."""


@dataclass
class MonotoneResult:
    """Outcome of :func:`check_monotone`.

    Attributes
    ----------
    ok : bool
        A4 holds on the box with ``rho > 0`` (proved when ``certified``).
    rho : float
        Constant of A4, ``(a-b)^T P (W(a)-W(b)) >= rho |a-b|^2``; ``jacobian_bound / 2``.
    T : ndarray (q, p)
    P : ndarray (q, q)
    counterexample : tuple (a, b, value) or None
        When A4 fails for ``T``, ``P``: a pair in the box with
        ``value = (a-b)^T P (W(a)-W(b)) <= 0``.
    certified : bool
        True when the bound is a proof (interval arithmetic); False for the sampled bound.
    method : str
        "interval", "sampled" or "sampled (interval ...)" with the reason.
    global_certificate : bool
        ``dW`` is constant: A4 holds on all of R^q.
    jacobian_bound : float
        Lower bound of ``lambda_min(P dW + dW^T P)`` over the box (or the sampled minimum on failure).
    sampled_min : float
        Smallest ``lambda_min(P dW + dW^T P)`` seen at the sample points.
    box : ndarray (q, 2)
    message : str
    n_candidates : int
        Number of (T, P) pairs screened.
    """

    ok: bool
    rho: float
    T: np.ndarray
    P: np.ndarray
    counterexample: tuple | None
    certified: bool
    method: str
    global_certificate: bool
    jacobian_bound: float
    sampled_min: float
    box: np.ndarray
    message: str
    n_candidates: int = 0
    details: dict = field(default_factory=dict)

    def require(self) -> "MonotoneResult":
        """Return self if ``ok``, else raise :class:`MonotonicityError` with the counterexample."""
        if not self.ok:
            raise MonotonicityError(self.message)
        return self

    def __bool__(self) -> bool:
        return bool(self.ok)


# ---------------------------------------------------------------------------
# interval arithmetic (vectorised over cells), outward rounded
# ---------------------------------------------------------------------------
class _Unsupported(Exception):
    pass


def _down(v, k=1):
    for _ in range(k):
        v = np.nextafter(v, -np.inf)
    return v


def _up(v, k=1):
    for _ in range(k):
        v = np.nextafter(v, np.inf)
    return v


def _ival(expr, env, memo):
    if expr in memo:
        return memo[expr]
    if expr.is_Symbol:
        if expr not in env:
            raise _Unsupported(f"symbol {expr} has no interval")
        out = env[expr]
    elif expr.is_Number:
        v = float(expr)
        n = next(iter(env.values()))[0].shape
        if expr.is_Integer and abs(v) < 2 ** 52:
            out = (np.full(n, v), np.full(n, v))
        else:
            out = (np.full(n, _down(v)), np.full(n, _up(v)))
    elif expr.is_Add:
        lo, hi = _ival(expr.args[0], env, memo)
        for a in expr.args[1:]:
            l2, h2 = _ival(a, env, memo)
            lo, hi = _down(lo + l2), _up(hi + h2)
        out = (lo, hi)
    elif expr.is_Mul:
        lo, hi = _ival(expr.args[0], env, memo)
        for a in expr.args[1:]:
            l2, h2 = _ival(a, env, memo)
            c = np.stack([lo * l2, lo * h2, hi * l2, hi * h2])
            c = np.where(np.isnan(c), 0.0, c)   # 0 * inf
            lo, hi = _down(c.min(axis=0)), _up(c.max(axis=0))
        out = (lo, hi)
    elif expr.is_Pow:
        out = _ipow(expr, env, memo)
    elif isinstance(expr, sp.exp):
        lo, hi = _ival(expr.args[0], env, memo)
        out = (np.maximum(_down(np.exp(lo), 2), 0.0), _up(np.exp(hi), 2))
    elif isinstance(expr, sp.log):
        lo, hi = _ival(expr.args[0], env, memo)
        with np.errstate(all="ignore"):
            out = (np.where(lo > 0, _down(np.log(np.maximum(lo, 1e-300)), 2), -np.inf), _up(np.log(hi), 2))
    elif isinstance(expr, (sp.sin, sp.cos)):
        lo, hi = _ival(expr.args[0], env, memo)
        shift = np.pi / 2 if isinstance(expr, sp.cos) else 0.0
        out = _isin(lo + shift, hi + shift, lo, hi, isinstance(expr, sp.cos))
    elif isinstance(expr, (sp.atan, sp.tanh)):
        lo, hi = _ival(expr.args[0], env, memo)
        f = np.arctan if isinstance(expr, sp.atan) else np.tanh
        out = (_down(f(lo), 2), _up(f(hi), 2))
    elif isinstance(expr, sp.Abs):
        lo, hi = _ival(expr.args[0], env, memo)
        alo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        out = (alo, np.maximum(np.abs(lo), np.abs(hi)))
    else:
        raise _Unsupported(f"no interval rule for {type(expr).__name__}")
    memo[expr] = out
    return out


def _isin(lo_s, hi_s, lo, hi, is_cos):
    """sin on [lo_s, hi_s] (cos x = sin(x + pi/2)); endpoints from the unshifted argument for accuracy."""
    f = np.cos if is_cos else np.sin
    a, b = f(lo), f(hi)
    vlo, vhi = np.minimum(a, b), np.maximum(a, b)
    kmax = np.ceil((lo_s - np.pi / 2) / (2 * np.pi))
    has_max = np.pi / 2 + 2 * np.pi * kmax <= hi_s + 1e-15
    kmin = np.ceil((lo_s + np.pi / 2) / (2 * np.pi))
    has_min = -np.pi / 2 + 2 * np.pi * kmin <= hi_s + 1e-15
    wide = (hi - lo) >= 2 * np.pi
    vhi = np.where(has_max | wide, 1.0, _up(vhi, 2))
    vlo = np.where(has_min | wide, -1.0, _down(vlo, 2))
    return np.maximum(vlo, -1.0), np.minimum(vhi, 1.0)


def _ipow(expr, env, memo):
    base, ex = expr.as_base_exp()
    if ex.free_symbols:
        return _ival(sp.exp(ex * sp.log(base)), env, memo)
    lo, hi = _ival(base, env, memo)
    if ex.is_Integer:
        k = int(ex)
        if k == 0:
            return np.ones_like(lo), np.ones_like(lo)
        kk = abs(k)
        if kk % 2 == 0:
            alo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
            ahi = np.maximum(np.abs(lo), np.abs(hi))
            plo, phi = _down(alo ** kk, kk), _up(ahi ** kk, kk)
            plo = np.maximum(plo, 0.0)
        else:
            plo, phi = _down(lo ** kk, kk), _up(hi ** kk, kk)
        if k > 0:
            return plo, phi
        with np.errstate(all="ignore"):
            zero_in = (plo <= 0) & (phi >= 0)
            rlo = np.where(zero_in, -np.inf, _down(1.0 / phi))
            rhi = np.where(zero_in, np.inf, _up(1.0 / plo))
        return rlo, rhi
    e = float(ex)
    with np.errstate(all="ignore"):
        ok = lo > 0 if e < 0 else lo >= 0
        a, b = np.power(np.maximum(lo, 0.0), e), np.power(np.maximum(hi, 0.0), e)
        vlo, vhi = np.minimum(a, b), np.maximum(a, b)
        return np.where(ok, np.maximum(_down(vlo, 2), 0.0), -np.inf), np.where(ok, _up(vhi, 2), np.inf)


def _imatmul_const(C, lo, hi):
    """Interval product ``C @ [lo, hi]`` for a constant matrix C and interval (B, k, l) matrices."""
    Cp, Cn = np.maximum(C, 0.0), np.minimum(C, 0.0)
    rlo = np.einsum("ik,bkj->bij", Cp, lo) + np.einsum("ik,bkj->bij", Cn, hi)
    rhi = np.einsum("ik,bkj->bij", Cp, hi) + np.einsum("ik,bkj->bij", Cn, lo)
    mag = np.einsum("ik,bkj->bij", np.abs(C), np.maximum(np.abs(lo), np.abs(hi)))
    err = 2.0 * (C.shape[1] + 1) * _EPS * mag      # bound of the floating-point summation error
    return rlo - err, rhi + err


# ---------------------------------------------------------------------------
# problem set-up
# ---------------------------------------------------------------------------
class _Problem:
    def __init__(self, G, box, params, jacobian):
        self.symbolic = _is_sympy(G)
        if self.symbolic:
            Gm = to_matrix("G", list(G))
            if isinstance(box, dict):
                params = list(box) if params is None else list(params)
                box = [box[s] for s in params]
            elif params is None:
                raise ValueError("params: expected the parameter symbols (or a dict box {symbol: (lo, hi)}) "
                                 "for a sympy G")
            params = list(params)
            extra = set().union(*[e.free_symbols for e in Gm]) - set(params)
            if extra:
                raise ValueError(f"G: depends on {sorted(map(str, extra))}, which are not parameters with a box")
            self.params = params
            self.Gexpr = Gm
            self.Jexpr = Gm.jacobian(params)
            self._G = sp.lambdify(params, list(Gm), "numpy")
            self._J = [sp.lambdify(params, e, "numpy") for e in self.Jexpr]
        else:
            if not callable(G):
                raise TypeError(f"G: expected a sympy vector or a callable theta -> (p,), got {type(G).__name__}")
            if isinstance(box, dict):
                box = list(box.values())
            self._Gc, self._Jc = G, jacobian
        self.box = _box(box)
        self.q = self.box.shape[0]
        g0 = self.G(self.center)
        self.p = g0.size
        if self.symbolic and len(self.params) != self.q:
            raise ValueError(f"box: expected one interval per parameter ({len(self.params)}), got {self.q}")
        if self.p < self.q:
            raise ValueError(f"G: A4 needs p >= q, got p = {self.p} < q = {self.q}")

    @property
    def center(self):
        return self.box.mean(axis=1)

    def G(self, th):
        th = np.asarray(th, dtype=float)
        if self.symbolic:
            return np.asarray(self._G(*th), dtype=float).ravel()
        return np.asarray(self._Gc(th.copy()), dtype=float).ravel()

    def J(self, pts):
        """Jacobians at the rows of pts: (N, p, q)."""
        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        N = pts.shape[0]
        if self.symbolic:
            out = np.empty((N, self.p * self.q))
            with np.errstate(all="ignore"):
                for k, f in enumerate(self._J):
                    out[:, k] = np.broadcast_to(np.asarray(f(*pts.T), dtype=float), (N,))
            return out.reshape(N, self.p, self.q)
        out = np.empty((N, self.p, self.q))
        for k in range(N):
            if self._Jc is not None:
                out[k] = np.asarray(self._Jc(pts[k].copy()), dtype=float).reshape(self.p, self.q)
            else:
                out[k] = _fd(self.G, pts[k], self.box)
        return out


def _is_sympy(G):
    if isinstance(G, sp.MatrixBase) or isinstance(G, sp.Basic):
        return True
    if isinstance(G, (list, tuple)) and G and all(isinstance(e, (sp.Basic, int, float)) for e in G):
        return any(isinstance(e, sp.Basic) for e in G)
    return False


def _box(box):
    try:
        b = np.asarray(box, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"box: expected (lo, hi) pairs, one per parameter, got {box!r}") from None
    if b.ndim == 1 and b.size == 2:
        b = b.reshape(1, 2)
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise ValueError(f"box: expected shape (q, 2) of (lo, hi) pairs, got shape {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b[:, 0] >= b[:, 1]):
        raise ValueError(f"box: expected finite intervals with lo < hi, got {b.tolist()}")
    return b


def _fd(G, th, box):
    q = th.size
    g0 = G(th)
    J = np.empty((g0.size, q))
    for k in range(q):
        h = _EPS ** (1 / 3) * max(1.0, abs(th[k]))
        tp, tm = th.copy(), th.copy()
        tp[k] += h
        tm[k] -= h
        J[:, k] = (G(tp) - G(tm)) / (2 * h)
    return J


def _lyapunov_P(A):
    """P with P A + A^T P = 2 I when -A is Hurwitz, normalised to lambda_max(P) = 1; else None."""
    import scipy.linalg

    ev = np.linalg.eigvals(A)
    if np.any(ev.real <= 1e-12 * max(1.0, np.abs(ev).max())):
        return None
    P = scipy.linalg.solve_continuous_lyapunov(A.T, 2.0 * np.eye(A.shape[0]))
    P = 0.5 * (P + P.T)
    w = np.linalg.eigvalsh(P)
    if w[0] <= 0:
        return None
    return P / w[-1]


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


def _samples(box, n, rng):
    q = box.shape[0]
    pts = [box.mean(axis=1)]
    if q <= 8:
        pts.extend(np.array(c) for c in itertools.product(*box))
    pts.extend(box[:, 0] + (box[:, 1] - box[:, 0]) * rng.random((n, q)))
    return np.array(pts)


def _candidates(J0, p, q, max_perm=5000):
    out = []
    n_perm = 1
    for k in range(q):
        n_perm *= (p - k)
    if n_perm <= max_perm:
        for rows in itertools.permutations(range(p), q):
            T = np.zeros((q, p))
            for i, r in enumerate(rows):
                s = np.sign(J0[r, i])
                T[i, r] = 1.0 if s == 0 else s
            out.append((T, f"rows {list(rows)}"))
    nJ = np.linalg.norm(J0)
    if nJ > 0:
        out.append((J0.T / nJ, "dG(c)^T"))
        try:
            out.append((np.linalg.pinv(J0), "pinv(dG(c))"))
        except np.linalg.LinAlgError:
            pass
    return out


def check_monotone(G, box, T=None, P=None, *, params=None, jacobian: Callable | None = None, n_samples: int = 256,
                   max_cells: int = 20000, n_certify: int = 3, seed: int = 0) -> MonotoneResult:
    """Search ``T`` and ``P`` for assumption A4 and bound ``P dW + dW^T P`` over a box.

    Parameters
    ----------
    G : sympy vector (Matrix or list of expressions) or callable ``theta -> (p,)``
        The map of eq. (calg).
    box : dict Symbol -> (lo, hi), or sequence of (lo, hi)
        Parameter box (q intervals). For a sympy ``G`` a dict fixes the order of
        the parameters; with a sequence pass ``params``.
    T : array_like (q, p), optional
        The designer's matrix of A4; searched when omitted.
    P : array_like (q, q), optional
        Symmetric positive definite; searched when omitted.
    params : sequence of Symbol, optional
    jacobian : callable ``theta -> (p, q)``, optional (callable G only; central differences otherwise)
    n_samples : int
        Random points used to screen candidates (plus centre and corners).
    max_cells : int
        Budget of box cells for the interval certificate.
    n_certify : int
        Number of best-screened candidates for which a certificate is attempted.
    seed : int

    Returns
    -------
    MonotoneResult
        See the module docstring for what ``certified`` guarantees.

    Examples
    --------
    >>> import sympy as sp, powerbalance as pb
    >>> t1, t2 = sp.symbols("theta1 theta2", positive=True)
    >>> r = pb.check_monotone([t1, t1**2, t2], {t1: (0.1, 3), t2: (0.1, 3)})
    >>> r.ok, r.certified, round(r.rho, 9), r.T.tolist()
    (True, True, 1.0, [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    """
    from .._validation import integer_arg

    n_samples = integer_arg("n_samples", n_samples, 1)
    max_cells = integer_arg("max_cells", max_cells, 1)
    n_certify = integer_arg("n_certify", n_certify, 1)
    seed = integer_arg("seed", seed, 0)
    if isinstance(G, (list, tuple)):
        for k, e in enumerate(G):
            if isinstance(e, (str, bytes)):
                raise TypeError(f"G[{k}]: expected a sympy expression or a number, got the string {e!r}; text is "
                                "never evaluated (build it from sympy symbols or powerbalance.parse_expression)")
    prob = _Problem(G, box, params, jacobian)
    p, q = prob.p, prob.q
    rng = np.random.default_rng(seed)
    pts = _samples(prob.box, n_samples, rng)
    Js = prob.J(pts)
    bad = ~np.all(np.isfinite(Js.reshape(Js.shape[0], -1)), axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"G: its Jacobian is not finite at theta = {np.asarray(pts[k]).tolist()} inside the box "
                         f"{prob.box.tolist()}; A4 needs G differentiable on the whole box (shrink the box)")
    J0 = Js[0]
    if T is not None:
        T = np.asarray(T, dtype=float)
        if T.shape != (q, p):
            raise ValueError(f"T: expected a matrix of shape ({q}, {p}), got shape {T.shape}")
        Ts = [(T, "given")]
    else:
        Ts = _candidates(J0, p, q)
    if P is not None:
        P = np.asarray(P, dtype=float).reshape(q, q) if np.ndim(P) else np.full((1, 1), float(P))
        if not np.allclose(P, P.T) or np.linalg.eigvalsh(P)[0] <= 0:
            raise ValueError(f"P: expected a symmetric positive definite ({q}, {q}) matrix")
    cands = []
    for Tc, label in Ts:
        Ps = [(P, "given")] if P is not None else [(np.eye(q), "I")]
        if P is None:
            Pl = _lyapunov_P(Tc @ J0)
            if Pl is not None:
                Ps.append((Pl, "Lyapunov at centre"))
        for Pc, plabel in Ps:
            lam = _lam(Pc, Tc, Js)
            k = int(np.argmin(lam))
            scale = np.linalg.norm(Pc @ Tc) * max(np.linalg.norm(J0), 1e-300)
            cands.append(dict(T=Tc, P=Pc, label=f"T = {label}, P = {plabel}", smin=float(lam[k]),
                              score=float(lam[k]) / scale, worst=pts[k]))
    cands.sort(key=lambda c: -c["score"])
    n_cand = len(cands)
    good = [c for c in cands if c["smin"] > 0]
    if not good:
        best = cands[0]
        return _failure(prob, best, n_cand, "no candidate T, P is monotone at the sample points")
    results = []
    for c in good[:n_certify]:
        res = _certify(prob, c, max_cells)
        results.append((c, res))
        if res["certified"] and res["bound"] >= 0.5 * c["smin"]:
            break
    certified = [(c, r) for c, r in results if r["certified"] and r["bound"] > 0]
    if certified:
        c, r = max(certified, key=lambda cr: cr[1]["bound"] / (np.linalg.norm(cr[0]["P"]) or 1.0))
    else:
        failed = [(c, r) for c, r in results if r.get("point") is not None]
        if failed and len(failed) == len(results):
            c, r = failed[0]
            c = dict(c, worst=r["point"], smin=r["lam_at_point"])
            return _failure(prob, c, n_cand, f"the Jacobian test fails inside the box ({r['method']})")
        # sampled fallback
        c = good[0]
        r = _sampled_bound(prob, c)
        why = results[0][1]["method"] if results else ""
        if r["bound"] <= 0:
            c2 = dict(c, worst=r["point"], smin=r["lam_at_point"])
            if r["lam_at_point"] <= 0:
                return _failure(prob, c2, n_cand, "the Jacobian test fails on the grid")
            return _result(prob, c, r, n_cand, ok=False, message=(
                f"A4 inconclusive for {c['label']}: sampled minimum of lambda_min(P dW + dW^T P) is "
                f"{r['grid_min']:.4g} > 0 but the Lipschitz-corrected bound is {r['bound']:.3g} <= 0 ({why})"))
        r["method"] = "sampled" + (f" ({why})" if why and prob.symbolic else "")
    return _result(prob, c, r, n_cand, ok=True)


def _result(prob, c, r, n_cand, ok, message=None):
    bound = float(r["bound"])
    rho = 0.5 * bound if ok else float("nan")
    glob = bool(prob.symbolic and not any((sp.Matrix(c["T"]) * prob.Jexpr).free_symbols))
    if message is None:
        message = (f"A4 holds on the box for {c['label']}: P dW + dW^T P >= {bound:.6g} I, i.e. "
                   f"(a-b)^T P (W(a)-W(b)) >= {rho:.6g} |a-b|^2 "
                   f"({'proved by interval arithmetic' if r['certified'] else 'numerical bound, not a proof'}"
                   f"{'; dW is constant, so on all of R^q' if glob else ''})")
    return MonotoneResult(ok=ok, rho=rho, T=c["T"].copy(), P=c["P"].copy(), counterexample=None,
                          certified=bool(r["certified"]) and ok, method=r["method"], global_certificate=glob and ok,
                          jacobian_bound=bound, sampled_min=float(c["smin"]), box=prob.box.copy(), message=message,
                          n_candidates=n_cand, details=dict(label=c["label"], cells=r.get("cells")))


def _failure(prob, c, n_cand, why):
    a, b, val = _counterexample(prob, c["T"], c["P"], np.asarray(c["worst"], dtype=float))
    msg = (f"A4 fails: {why}; best candidate {c['label']} (T = {np.round(c['T'], 6).tolist()}, "
           f"P = {np.round(c['P'], 6).tolist()}) has lambda_min(P dW + dW^T P) = {c['smin']:.4g} at theta = "
           f"{np.round(c['worst'], 6).tolist()}; counterexample a = {a.tolist()}, b = {b.tolist()} with "
           f"(a-b)^T P (W(a)-W(b)) = {val:.3g} <= 0")
    return MonotoneResult(ok=False, rho=float("nan"), T=c["T"].copy(), P=c["P"].copy(), counterexample=(a, b, val),
                          certified=False, method="counterexample", global_certificate=False,
                          jacobian_bound=float(c["smin"]), sampled_min=float(c["smin"]), box=prob.box.copy(),
                          message=msg, n_candidates=n_cand, details=dict(label=c["label"]))


def _counterexample(prob, T, P, th):
    J = prob.J(th)[0]
    A = P @ T @ J
    w, V = np.linalg.eigh(A + A.T)
    v = V[:, 0]
    lo, hi = prob.box[:, 0], prob.box[:, 1]
    width = (hi - lo).max()
    best = None
    for eps in width * np.logspace(-1, -7, 13):
        a = np.clip(th + eps * v, lo, hi)
        b = np.clip(th - eps * v, lo, hi)
        if np.allclose(a, b):
            continue
        val = float((a - b) @ P @ (T @ (prob.G(a) - prob.G(b))))
        if best is None or val < best[2]:
            best = (a, b, val)
        if val <= 0:
            return a, b, val
    return best if best is not None else (th, th, 0.0)


def _certify(prob, c, max_cells):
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
