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

from .certify import _certify, _lam, _sampled_bound
from .intervals import _EPS
from .values import to_matrix

__all__ = ["MonotoneResult", "MonotonicityError", "check_monotone"]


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
            _closed_form_jacobian(self.Jexpr, params)
            try:
                self._G = sp.lambdify(params, list(Gm), "numpy")
                self._J = [sp.lambdify(params, e, "numpy") for e in self.Jexpr]
                mid = [0.5 * (float(lo) + float(hi)) for lo, hi in box]
                np.asarray(self._G(*mid), dtype=float)
                [float(j(*mid)) for j in self._J]
            except Exception as exc:  # a function numpy does not have, or one sympy cannot print
                _unsupported("G", Gm, exc)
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


def _unsupported(name, M, exc):
    """The ``ValueError`` for a sympy ``M`` that numpy cannot evaluate, naming its functions outside the
    expression whitelist (:data:`.parse.FUNCTIONS`)."""
    from .parse import FUNCTIONS

    allowed = {fn for fn, _ in FUNCTIONS.values()}
    bad = sorted({str(f.func) for f in M.atoms(sp.Function) if f.func not in allowed})
    what = f"uses {', '.join(bad)}, outside" if bad else "cannot be evaluated with"
    raise ValueError(f"{name}: {what} the functions check_monotone evaluates ({', '.join(sorted(FUNCTIONS))}): "
                     f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}; pass G as a callable "
                     "theta -> (p,) with jacobian=") from None


def _closed_form_jacobian(J, params):
    """``ValueError`` if the Jacobian of a sympy ``G`` keeps unevaluated derivatives (``Abs`` or ``sign`` of a
    symbol not declared real), which numpy cannot evaluate."""
    left = J.atoms(sp.Derivative) | J.atoms(sp.re) | J.atoms(sp.im)
    if left:
        raise ValueError(f"G: its Jacobian in {', '.join(map(str, params))} keeps {min(map(str, left))}; "
                         "declare the parameters real (sympy.symbols(..., real=True)) or pass G as a callable "
                         "with jacobian=")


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
