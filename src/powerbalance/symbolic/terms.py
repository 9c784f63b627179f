"""A model's terms in the separable form of A3 (eq. (linpar)) and remark P10, with the user's ``G`` override.

``s``, ``S`` and ``d`` are separated one at a time by :func:`~.separation.separate`
(the storage modulo constants) and stacked as in eq. (calg); P10 separates the
net supply ``s - d`` and keeps ``S``'s block. A ``G=`` override re-expresses each
term on the given parameter functions (:func:`~.separation.fit_to_given`). Each
separation is checked to reproduce its term.
"""

from __future__ import annotations

import sympy as sp

from .checks import all_identity
from .declarations import _as_list, _expr, _matrix
from .errors import ModelDefinitionError
from .forms import CombinedSeparation, Separation
from .separation import SeparationError, fit_to_given, separate
from .values import rationalise

__all__ = ["given_entry", "separate_terms", "separate_combined", "check_separation"]


def _term_given(model, term):
    """The override of ``term``'s parameter functions, if any, and whether it is the flat list shared by all terms."""
    G = model._G_override
    if G is None:
        return None, True
    if isinstance(G, dict):
        unknown = set(G) - {"s", "S", "d", "sd"}
        if unknown:
            raise ModelDefinitionError(f"G: unknown block(s) {sorted(unknown)}; expected keys among s, S, d, sd")
        if term not in G:
            return None, True
        return [given_entry(model, term, g) for g in _as_list(f"G[{term!r}]", G[term])], False
    return [given_entry(model, "", g) for g in _as_list("G", G)], True


def given_entry(model, term, g):
    """One entry of a ``G`` (or A6's ``C``) override: a function of the parameters only."""
    e = rationalise(_expr(f"G_{term}", g).xreplace(model.constants))
    extra = e.free_symbols - set(model.params)
    if extra:
        raise ModelDefinitionError(f"G{'_' + term if term else ''}: entry {e} contains {sorted(map(str, extra))}, "
                                   "which are not parameters; G(theta) depends on theta only")
    return e


def _separate_term(model, term, expr, kind, mod_constants):
    """``(phi, b, G, notes)`` of one term, ``expr = phi^T G + b`` (eq. (linpar)), on the override when given."""
    sampler = model._sampler(len(term) * 7 + ord(term[0]))
    cols, b, notes = separate([expr], params=model.params, signals=model._signals(kind), names=[term],
                              sampler=sampler, mod_constants=mod_constants)
    given, flat = _term_given(model, term)
    if given is None:
        phi = [c.phi[0] for c in cols]
        G = [c.g for c in cols]
        return _matrix(phi), b[0], _matrix(G), notes
    phis, b = fit_to_given(cols, b, given, params=model.params, sampler=sampler, term=term, allow_unused=flat)
    keep = [k for k, ph in enumerate(phis) if ph is not None]
    return _matrix([phis[k][0] for k in keep]), b[0], _matrix([given[k] for k in keep]), notes


def _check_flat_used(model, seps):
    """Refuse an entry of a flat ``G`` override that no term uses (its regressor column would be zero)."""
    G = model._G_override
    if G is None or isinstance(G, dict):
        return
    given = [given_entry(model, "", g) for g in _as_list("G", G)]
    used = set()
    for blk in seps:
        used |= set(blk)
    unused = [g for g in given if g not in used]
    if unused:
        raise SeparationError(f"G: entr{'y' if len(unused) == 1 else 'ies'} {unused} not used by any term of the "
                              "power balance (it would give an identically zero regressor column); remove it")


def separate_terms(model) -> Separation:
    """A3 (eq. (linpar)): ``s``, ``S``, ``d`` separated, stacked as ``G = col(G_s, G_S, G_d)`` (eq. (calg)), checked."""
    phi_s, b_s, G_s, n1 = _separate_term(model, "s", model.supply, "all", False)
    phi_S, b_S, G_S, n2 = _separate_term(model, "S", model.storage, "x", True)
    phi_d, b_d, G_d, n3 = _separate_term(model, "d", model.dissipation, "x", False)
    _check_flat_used(model, [list(G_s), list(G_S), list(G_d)])
    sep = Separation(phi_s, b_s, G_s, phi_S, b_S, G_S, phi_d, b_d, G_d, tuple(n1 + n2 + n3))
    if sep.p == 0:
        raise SeparationError(f"{model.name}: no term of the power balance depends on the parameters "
                              f"{model.params}; there is nothing to estimate")
    check_separation(model, sep)
    return sep


def separate_combined(model) -> CombinedSeparation:
    """Remark P10: ``s - d = phi_sd^T G_sd + b_sd`` with ``S``'s block of :attr:`model.separation` (not yet checked)."""
    phi, b, G, n1 = _separate_term(model, "sd", model.supply - model.dissipation, "all", False)
    _check_flat_used(model, [list(G), list(model.separation.G_S)])
    sep = model.separation
    return CombinedSeparation(phi, b, G, sep.phi_S, sep.b_S, sep.G_S, tuple(n1))


def check_separation(model, sep):
    """Check that each block of ``sep`` reproduces its term (the storage up to a constant)."""
    sampler = model._sampler(303)
    for name, phi, b, G, _ in sep.terms():
        orig = {"s": model.supply, "S": model.storage, "d": model.dissipation,
                "sd": model.supply - model.dissipation}[name]
        recon = (phi.T * G)[0, 0] + b if phi.rows else b
        diff = orig - recon
        # constants are irrelevant in the storage: compare its gradient
        diffs = [sp.diff(diff, x) for x in model.states] if name == "S" else [diff]
        ok, _, res = all_identity(diffs, sampler)
        if not ok:   # pragma: no cover - an internal inconsistency
            raise SeparationError(f"{name}: internal error, the separation does not reproduce the term "
                                  f"(relative residual {res:.3g})")
