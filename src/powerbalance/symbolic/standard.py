"""Assumption A6 derived from the dynamics: ``f = w_f C(theta) + b_f``, ``g_ij = phi_g_ij^T C(theta) + b_g_ij``.

The explicit dynamics ``x' = f + g u_p`` (eq. (sys)) -- ``M^-1 r`` in
mass-matrix form -- are split into ``f = r|_{u_p=0}`` and ``g = dr/du_p``; their
entries are separated together (:func:`~.separation.separate`) into the linear
parameterisation of eq. (linparsys) with ``Theta = C(theta)`` (eq. (The)).
"""

from __future__ import annotations

import sympy as sp

from .declarations import _as_list, _matrix
from .errors import AssumptionA6Error
from .forms import StandardParameterisation
from .separation import SeparationError, fit_to_given, separate
from .terms import given_entry

__all__ = ["solved_dynamics", "derive_standard"]


def solved_dynamics(model) -> sp.Matrix:
    """``x' = f + g u_p`` solved for ``x'`` (eq. (sys)): the dynamics, or ``M^-1 r`` in mass-matrix form."""
    if model.dynamics is None:
        raise AssumptionA6Error(f"{model.name}: the standard LRE (A6) is derived from the dynamics; give dynamics=")
    if model.mass_matrix is None:
        return model.dynamics
    M = model.mass_matrix
    if not (set().union(*[e.free_symbols for e in M]) & set(model.params)) or model.n <= 4:
        Minv = M.inv(method="ADJ") if model.n <= 4 else M.inv()
        return (Minv * model.dynamics)
    raise AssumptionA6Error(
        f"{model.name}: assumption A6 fails: the mass matrix depends on the parameters, so f = M^-1 r involves "
        "1/det M(x, theta), which mixes states and parameters (no linear C(theta) exists); use the PBEP")


def derive_standard(model, C=None) -> StandardParameterisation:
    """A6 (eq. (linparsys)) of ``model``'s explicit dynamics, on the given ``C`` (eq. (The)) or a minimal one."""
    r = solved_dynamics(model)
    zero = {u: 0 for u in model.ports}
    f = list(r.xreplace(zero))
    g = r.jacobian(model.ports)
    entries = f + [g[i, j] for i in range(model.n) for j in range(model.n_p)]
    names = [f"f[{i}]" for i in range(model.n)] + [f"g[{i}, {j}]" for i in range(model.n) for j in range(model.n_p)]
    sampler = model._sampler(404)
    try:
        cols, b, _ = separate(entries, params=model.params, signals=model.states, names=names, sampler=sampler,
                              what="A6")
    except SeparationError as exc:
        raise AssumptionA6Error(
            f"{model.name}: assumption A6 (eq. (linparsys)) fails, so the standard LRE of Proposition 2 does not "
            f"exist for this model: {exc}. The PBEP (model.pbep) needs only A3") from None
    if C is not None:
        given = [given_entry(model, "", c) for c in _as_list("C", C)]
        phis, b = fit_to_given(cols, b, given, params=model.params, sampler=sampler, term="f, g",
                               allow_unused=False)
        Cm = sp.Matrix(given)
    else:
        phis = [c.phi for c in cols]
        Cm = _matrix([c.g for c in cols])
    n_w = Cm.rows
    if n_w < model.q:
        absent = [str(s) for s in model.params if not any(s in c.free_symbols for c in Cm)]
        raise AssumptionA6Error(f"{model.name}: A6 gives only n_w = {n_w} parameter function(s) C = {list(Cm)} for "
                                f"q = {model.q} parameters (absent from f and g: {absent}); Proposition 2 needs "
                                "n_w >= q")
    n, n_p = model.n, model.n_p
    w_f = sp.Matrix(n, n_w, lambda i, k: phis[k][i])
    b_f = sp.Matrix(b[:n])
    phi_g = [sp.Matrix(n, n_p, lambda i, j: phis[k][n + i * n_p + j]) for k in range(n_w)]
    B_g = sp.Matrix(n, n_p, lambda i, j: b[n + i * n_p + j])
    return StandardParameterisation(w_f, b_f, phi_g, B_g, Cm)
