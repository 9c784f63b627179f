"""Automatic separation into the form ``phi(signals)^T G(theta) + b(signals)`` (assumption A3, eq. (linpar)).

The same machinery serves the power-balance terms ``s``, ``S``, ``d`` (A3),
the combined net supply ``s - d`` (remark P10) and the entries of ``f`` and
``g`` for the standard parameterisation (A6, eq. (linparsys)):

1. every entry is expanded into a sum of products; each product is split
   into a factor free of parameters and a factor free of signals
   (``as_independent``). A product whose parameter factor still contains a
   signal (``sin(theta1 x1)``, ``1/(theta1 + x1)``) is *not separable* and
   is reported with the culprit factor;
2. products with the same parameter factor form one *column*
   ``(phi, g)``; parameter-free products form ``b``;
3. the columns are reduced until both families are linearly independent:
   a parameter function that is a combination of the others (and of the
   constant 1) is merged into them, and so is a regressor that is a
   combination of the other regressors -- for the storage also modulo
   constants, which ``pF`` removes. Dependencies are found numerically at
   seeded random points, their coefficients rationalised, and every merge is
   checked as an identity (symbolically, or numerically when sympy cannot
   decide), so the number of columns ``p`` is minimal.

Identities are checked by :func:`is_identity`: ``expand`` (then
``expand_trig``/``trigsimp`` on small expressions) and, when that is
inconclusive, evaluation at fresh seeded random points to a relative
tolerance of 1e-10.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import sympy as sp

from .values import to_expr

__all__ = ["SeparationError", "Sampler", "Column", "is_identity", "separate", "fit_to_given", "sort_key"]

_REL_TOL = 1e-10
_SMALL = 400          # count_ops above which the slow simplifiers are not tried


class SeparationError(ValueError):
    """An expression cannot be put in the separable form phi^T G(theta) + b (A3 / A6)."""


class Sampler:
    """Seeded random points in a box, per symbol.

    Parameters
    ----------
    domain : dict Symbol -> (lo, hi)
        Sampling interval of each symbol (defaults are supplied by the caller).
    seed : int
    """

    def __init__(self, domain: dict, seed: int = 0):
        self.domain = dict(domain)
        self.rng = np.random.default_rng(seed)

    def points(self, symbols: Sequence[sp.Symbol], n: int) -> np.ndarray:
        symbols = list(symbols)
        out = np.empty((n, len(symbols)))
        for k, s in enumerate(symbols):
            lo, hi = self.domain.get(s, (-2.0, 2.0))
            out[:, k] = self.rng.uniform(lo, hi, n)
        return out


def evaluate(exprs: Sequence[sp.Expr], symbols: Sequence[sp.Symbol], pts: np.ndarray) -> np.ndarray:
    """Values of ``exprs`` at the rows of ``pts`` (shape (N, len(exprs))); non-finite where undefined."""
    exprs = list(exprs)
    N = pts.shape[0]
    out = np.empty((N, len(exprs)))
    if not exprs:
        return out
    symbols = list(symbols)
    fn = sp.lambdify(symbols, exprs, modules=["scipy", "numpy"], cse=len(exprs) > 1)
    with np.errstate(all="ignore"):
        vals = fn(*[pts[:, k] for k in range(len(symbols))])
        for k, v in enumerate(vals):
            v = np.asarray(v)
            if np.iscomplexobj(v):
                v = np.where(np.abs(v.imag) <= 1e-12 * (1 + np.abs(v.real)), v.real, np.nan)
            out[:, k] = np.broadcast_to(v.astype(float), (N,))
    return out


def _scale(expr: sp.Expr, symbols, pts) -> np.ndarray:
    terms = sp.Add.make_args(expr)
    vals = evaluate(terms, symbols, pts)
    return np.abs(vals).sum(axis=1)


def is_identity(expr: sp.Expr, sampler: Sampler, n_points: int = 12) -> tuple[bool, str, float]:
    """Whether ``expr`` is identically zero.

    Returns
    -------
    ok : bool
    method : str
        ``"symbolic"`` (expand / trig simplification) or ``"numerical"``
        (zero to relative 1e-10 at ``n_points`` fresh seeded random points;
        used only when sympy could not decide).
    residual : float
        Largest relative residual seen at the random points (0 when symbolic).
    """
    e = sp.expand(expr)
    if e == 0:
        return True, "symbolic", 0.0
    syms = sorted(e.free_symbols, key=sp.default_sort_key)
    pts = sampler.points(syms, n_points)
    val = evaluate([e], syms, pts)[:, 0]
    scale = _scale(e, syms, pts)
    ok = np.isfinite(val) & np.isfinite(scale)
    if not np.any(ok):
        return False, "numerical (undefined at every sample point)", float("inf")
    rel = np.abs(val[ok]) / np.maximum(scale[ok], 1e-300)
    res = float(rel.max())
    if res > _REL_TOL:
        return False, "numerical", res
    if sp.count_ops(e) <= _SMALL:
        for simp in (lambda z: sp.expand(sp.expand_trig(z)), sp.trigsimp):
            try:
                if simp(e) == 0:
                    return True, "symbolic", 0.0
            except Exception:  # a simplifier giving up is not a verdict
                pass
    return True, "numerical", res


@dataclass
class Column:
    """One regressor column: ``phi`` (one expression per entry) times the parameter function ``g``."""

    phi: list
    g: sp.Expr
    origin: list = field(default_factory=list)   # parameter factors merged into this column


def sort_key(g: sp.Expr, params: Sequence[sp.Symbol]):
    """Deterministic order of parameter functions: by parameters involved, then size."""
    idx = tuple(sorted(params.index(s) for s in g.free_symbols if s in params))
    return (len(idx), idx, sp.count_ops(g), sp.default_sort_key(g))


def separate(entries: Sequence[sp.Expr], *, params: Sequence[sp.Symbol], signals: Sequence[sp.Symbol],
             names: Sequence[str], sampler: Sampler, mod_constants: bool = False, what: str = "A3"):
    """Separate ``entries`` jointly into ``sum_k phi_k g_k(theta) + b``.

    Parameters
    ----------
    entries : list of sympy expressions (one per entry of a vector or matrix)
    params, signals : symbols
    names : names of the entries, for messages
    sampler : Sampler
    mod_constants : bool
        Treat regressors as equal modulo constants (the storage, filtered by ``pF``);
        parameter terms without any signal are then dropped.
    what : str
        Assumption named in messages ("A3" or "A6").

    Returns
    -------
    columns : list of Column, minimal and sorted
    b : list of expressions, one per entry
    notes : list of str
    """
    params = list(params)
    pset, sset = set(params), set(signals)
    L = len(entries)
    groups: dict = {}
    b = [sp.S.Zero] * L
    notes: list[str] = []
    for i, e in enumerate(entries):
        e = sp.expand(to_expr("expression", e))
        for term in sp.Add.make_args(e):
            if not (term.free_symbols & pset):
                b[i] += term
                continue
            sig, par = term.as_independent(*params, as_Add=False)
            mixed = par.free_symbols & sset
            if mixed:
                culprits = [f for f in sp.Mul.make_args(par) if (f.free_symbols & sset) and (f.free_symbols & pset)]
                culprit = culprits[0] if culprits else par
                hint = ""
                if isinstance(culprit, sp.Pow) and not culprit.exp.is_Integer:
                    hint = " (a fractional power: declare the symbols positive=True so that sympy may split it)"
                raise SeparationError(
                    f"{names[i]}: the term {term} is not separable ({what} needs each term as "
                    f"phi(signals) * G(theta)): its factor {culprit} mixes parameters "
                    f"{sorted(map(str, culprit.free_symbols & pset))} and signals "
                    f"{sorted(map(str, culprit.free_symbols & sset))}{hint}")
            col = groups.setdefault(par, [sp.S.Zero] * L)
            col[i] += sig
    columns = [Column(phi=v, g=k, origin=[k]) for k, v in groups.items()]
    if mod_constants:
        kept = []
        for c in columns:
            if all(to_expr("expression", ph).free_symbols & sset == set() for ph in c.phi):
                notes.append(f"dropped the parameter-only term {sp.Add(*c.phi) * c.g}: a constant storage "
                             "term has zero time derivative and would give a zero regressor column")
            else:
                kept.append(c)
        columns = kept
    columns.sort(key=lambda c: sort_key(c.g, params))
    for _ in range(4):
        changed = _reduce_g(columns, b, params, sampler)
        changed |= _reduce_phi(columns, b, signals, sampler, mod_constants, notes)
        if not changed:
            break
    columns = [Column(phi=[sp.expand(ph) for ph in c.phi], g=sp.factor_terms(c.g), origin=c.origin) for c in columns]
    columns.sort(key=lambda c: sort_key(c.g, params))
    b = [sp.expand(x) for x in b]
    return columns, b, notes


def _independent_set(A: np.ndarray, tol: float = 1e-9):
    """Greedy column selection: indices of columns of ``A`` that raise the rank, in order."""
    keep, basis = [], []
    for k in range(A.shape[1]):
        v = A[:, k].copy()
        nv = np.linalg.norm(v)
        if nv == 0.0:
            continue
        for _ in range(2):   # Gram-Schmidt with reorthogonalisation
            for q in basis:
                v -= (q @ v) * q
        if np.linalg.norm(v) > tol * nv:
            keep.append(k)
            basis.append(v / np.linalg.norm(v))
    return keep


def _rational(c: float) -> sp.Rational:
    if abs(c) < 1e-13:
        return sp.S.Zero
    return sp.nsimplify(c, rational=True, tolerance=1e-9 * max(1.0, abs(c)))


def _finite_rows(A):
    return A[np.all(np.isfinite(A), axis=1)]


def _reduce_g(columns, b, params, sampler) -> bool:
    """Merge parameter functions that are combinations of others (and of 1)."""
    if len(columns) == 0:
        return False
    n = max(4 * (len(columns) + 1), 24)
    pts = sampler.points(params, n)
    A = evaluate([sp.S.One] + [c.g for c in columns], params, pts)
    A = _finite_rows(A)
    keep = _independent_set(A)
    dep = [k for k in range(1, A.shape[1]) if k not in keep]
    if not dep:
        return False
    changed = False
    for k in sorted(dep, reverse=True):
        basis = [j for j in keep if j < A.shape[1]]
        coef, *_ = np.linalg.lstsq(A[:, basis], A[:, k], rcond=None)
        rc = [_rational(c) for c in coef]
        combo = sum((r * (sp.S.One if j == 0 else columns[j - 1].g) for r, j in zip(rc, basis)), sp.S.Zero)
        ok, _, _ = is_identity(columns[k - 1].g - combo, sampler)
        if not ok:
            continue
        gone = columns[k - 1]
        for r, j in zip(rc, basis):
            if r == 0:
                continue
            if j == 0:
                for i in range(len(b)):
                    b[i] += r * gone.phi[i]
            else:
                tgt = columns[j - 1]
                tgt.phi = [tp + r * gp for tp, gp in zip(tgt.phi, gone.phi)]
                tgt.origin = tgt.origin + gone.origin
        columns[k - 1] = None
        changed = True
    columns[:] = [c for c in columns if c is not None]
    return changed


def _reduce_phi(columns, b, signals, sampler, mod_constants, notes) -> bool:
    """Merge regressors that are combinations of the others (modulo constants for the storage)."""
    if not columns:
        return False
    L = len(columns[0].phi)
    syms = sorted(set().union(*[to_expr("expression", p).free_symbols for c in columns for p in c.phi]) & set(signals),
                  key=sp.default_sort_key)
    n = max(3 * (len(columns) + L), 24)
    pts = sampler.points(syms, n)
    blocks = []
    if mod_constants:
        for i in range(L):
            e = np.zeros((n, L))
            e[:, i] = 1.0
            blocks.append(e.T.reshape(-1))
    n_const = len(blocks)
    for c in columns:
        vals = evaluate(c.phi, syms, pts)           # (n, L)
        blocks.append(vals.T.reshape(-1))
    A = np.column_stack(blocks)
    A = _finite_rows(A)
    keep = _independent_set(A)
    # drop regressors that vanish identically
    changed = False
    for k in range(len(columns)):
        col = A[:, n_const + k]
        if np.all(np.abs(col) <= 1e-14 * max(1.0, np.abs(A).max())):
            if all(is_identity(p, sampler)[0] for p in columns[k].phi):
                notes.append(f"dropped the parameter function {columns[k].g}: its regressor is identically zero")
                columns[k] = None
                changed = True
    dep = [k for k in range(n_const, A.shape[1]) if k not in keep and columns[k - n_const] is not None]
    for k in sorted(dep, reverse=True):
        basis = [j for j in keep if j < k]
        if not basis:
            continue
        coef, *_ = np.linalg.lstsq(A[:, basis], A[:, k], rcond=None)
        rc = [_rational(c) for c in coef]
        gone = columns[k - n_const]
        ok = True
        for i in range(L):
            combo = sum((r * columns[j - n_const].phi[i] for r, j in zip(rc, basis) if j >= n_const), sp.S.Zero)
            if not is_identity(gone.phi[i] - combo - _const_part(rc, basis, i, L, n_const), sampler)[0]:
                ok = False
                break
        if not ok:
            continue
        for r, j in zip(rc, basis):
            if j >= n_const and r != 0:
                tgt = columns[j - n_const]
                tgt.g = tgt.g + r * gone.g
                tgt.origin = tgt.origin + gone.origin
        columns[k - n_const] = None
        changed = True
    columns[:] = [c for c in columns if c is not None]
    return changed


def _const_part(rc, basis, i, L, n_const):
    out = sp.S.Zero
    for r, j in zip(rc, basis):
        if j < n_const and j == i:
            out += r
    return out


def fit_to_given(columns: list, b: list, given: Sequence[sp.Expr], *, params, sampler, term: str,
                 allow_unused: bool):
    """Re-express the columns on user-given parameter functions ``given`` (the override of ``G``).

    Each column's ``g`` must be a combination of ``given`` and the constant 1.

    Returns
    -------
    phis : list (one per given entry) of phi lists; ``None`` for entries the term does not use
    b : updated known part
    """
    given = [to_expr("expression", g) for g in given]
    L = len(b)
    n = max(4 * (len(given) + len(columns) + 1), 24)
    pts = sampler.points(params, n)
    V = _finite_rows(evaluate([sp.S.One] + given + [c.g for c in columns], params, pts))
    A = V[:, : len(given) + 1]
    if len(_independent_set(A)) < A.shape[1]:
        raise SeparationError(f"G: the given entries {list(given)} are linearly dependent (together with the "
                              "constant 1); remove the redundant entries")
    phis = [[sp.S.Zero] * L for _ in given]
    used = [False] * len(given)
    b = list(b)
    for k, c in enumerate(columns):
        coef, *_ = np.linalg.lstsq(A, V[:, len(given) + 1 + k], rcond=None)
        rc = [_rational(x) for x in coef]
        combo = rc[0] + sum((r * g for r, g in zip(rc[1:], given)), sp.S.Zero)
        ok, _, _ = is_identity(c.g - combo, sampler)
        if not ok:
            missing = sorted(map(str, c.g.free_symbols))
            raise SeparationError(
                f"G: in {term}, the parameter function {c.g} (multiplying {c.phi[0] if L == 1 else c.phi}) is not a "
                f"linear combination of the given G entries {list(given)}; with this G the regressor phi_{term} "
                f"would have to contain the parameter(s) {missing}. Add an entry for it to G or leave G to be derived")
        if rc[0] != 0:
            for i in range(L):
                b[i] += rc[0] * c.phi[i]
        for j, r in enumerate(rc[1:]):
            if r != 0:
                used[j] = True
                phis[j] = [pp + r * cp for pp, cp in zip(phis[j], c.phi)]
    out = []
    for j, g in enumerate(given):
        if not used[j] or all(sp.expand(p) == 0 for p in phis[j]):
            if not allow_unused:
                raise SeparationError(f"G_{term}: the entry {g} has an identically zero regressor in {term}; "
                                      "remove it (a zero column of Omega keeps Delta = det(I - Phi) at 0)")
            out.append(None)
        else:
            out.append([sp.expand(p) for p in phis[j]])
    return out, b
