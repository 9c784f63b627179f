"""The checks of a model's statement of A2: input-affine dynamics, ``dS/dt = -d + s`` (eq. (powbal)), ``S, d >= 0``.

The power balance is checked as an identity (:func:`~.separation.is_identity`)
along ``x' = f + g u_p`` (eq. (sys)): ``grad S^T x' + d - s == 0``. In
mass-matrix form ``M x' = r`` it is ``w^T r + d - s`` with ``M^T w = grad S``
(the costate, given or solved for ``n <= 3``), else numerical at random points.
Each check draws its points from the model's seeded sampler.
"""

from __future__ import annotations

import warnings

import numpy as np
import sympy as sp

from .errors import DissipativityWarning, ModelDefinitionError, PowerBalanceError
from .separation import evaluate, is_identity

__all__ = ["check_input_affine", "verify_power_balance", "check_nonnegative", "all_identity"]


def check_input_affine(model):
    """Refuse dynamics ``r`` not affine in the ports ``u_p`` (eq. (sys): ``f(x, theta) + g(x, theta) u_p``)."""
    r = model.dynamics
    for k in range(model.n):
        for u in model.ports:
            if sp.expand(sp.diff(r[k], u, 2)) != 0 or any(
                    sp.expand(sp.diff(r[k], u, v)) != 0 for v in model.ports if v != u):
                raise ModelDefinitionError(
                    f"dynamics[{k}]: {r[k]} is not input affine in u_p = {model.ports} (eq. (sys) needs "
                    f"f(x, theta) + g(x, theta) u_p); it is nonlinear in {u}")


def _supply_in_states(model):
    """The supply ``s`` with the output symbols replaced by their expressions ``y_p = h + j u_p``."""
    s = model.supply
    if model.output_symbols:
        s = s.xreplace(dict(zip(model.output_symbols, list(model.outputs))))
    return s


def verify_power_balance(model) -> str:
    """Check ``dS/dt + d - s == 0`` along the dynamics (eq. (powbal)): say how, or raise :class:`PowerBalanceError`."""
    S, d, s = model.storage, model.dissipation, _supply_in_states(model)
    grad = sp.Matrix([sp.diff(S, x) for x in model.states])
    sampler = model._sampler(101)
    if model.mass_matrix is None:
        resid = (grad.T * model.dynamics)[0, 0] + d - s
    else:
        w = model._costate
        if w is not None:
            ok, how, _ = all_identity(model.mass_matrix.T * w - grad, sampler)
            if not ok:
                raise ModelDefinitionError("costate: mass_matrix^T w != grad S; give w with M^T w = grad S")
        elif model.n <= 3:
            w = model.mass_matrix.T.LUsolve(grad).applyfunc(sp.cancel)
        else:
            return _verify_numerically(model, grad, d, s, sampler)
        resid = (w.T * model.dynamics)[0, 0] + d - s
    ok, how, res = is_identity(resid, sampler, n_points=16)
    if not ok:
        shown = sp.expand(resid)
        if sp.count_ops(shown) < 300:
            shown = sp.factor(shown)
        raise PowerBalanceError(
            f"{model.name}: the power balance dS/dt = -d + s (eq. (powbal)) does not hold along the dynamics: "
            f"dS/dt + d - s = {shown} (relative residual {res:.3g} at random points); check the signs of d "
            f"and s, the storage and the dynamics")
    return f"{how} (dS/dt + d - s == 0)" + ("" if how == "symbolic" else f", max relative residual {res:.2g}")


def _verify_numerically(model, grad, d, s, sampler) -> str:
    """Eq. (powbal) in mass-matrix form at 24 random points, ``x' = M^-1 r`` solved numerically at each."""
    syms = model.states + model.ports + model.params
    pts = sampler.points(syms, 24)
    Mv = evaluate(list(model.mass_matrix), syms, pts).reshape(-1, model.n, model.n)
    rv = evaluate(list(model.dynamics), syms, pts)
    gv = evaluate(list(grad), syms, pts)
    dv = evaluate([d], syms, pts)[:, 0]
    sv = evaluate([s], syms, pts)[:, 0]
    worst = 0.0
    for k in range(pts.shape[0]):
        xd = np.linalg.solve(Mv[k], rv[k])
        terms = np.concatenate([gv[k] * xd, [dv[k], sv[k]]])
        res = abs(gv[k] @ xd + dv[k] - sv[k]) / max(np.abs(terms).sum(), 1e-300)
        worst = max(worst, res)
    if worst > 1e-9:
        raise PowerBalanceError(f"{model.name}: the power balance dS/dt = -d + s does not hold along the "
                                f"dynamics (relative residual {worst:.3g} at random points)")
    return f"numerical at 24 random points (mass-matrix form), max relative residual {worst:.2g}"


def check_nonnegative(model):
    """Warn (:class:`DissipativityWarning`) where ``S`` or ``d`` is negative on the sample (A2 needs both ``>= 0``).

    Called from the model's constructor: ``stacklevel=3`` names its caller.
    """
    sampler = model._sampler(202)
    for name, e in (("storage", model.storage), ("dissipation", model.dissipation)):
        syms = sorted(e.free_symbols, key=sp.default_sort_key)
        if not syms:
            if float(e) < 0:
                warnings.warn(f"{model.name}: {name} = {e} is negative", DissipativityWarning, stacklevel=3)
            continue
        pts = sampler.points(syms, 256)
        v = evaluate([e], syms, pts)[:, 0]
        scale = np.nanmax(np.abs(v)) if np.any(np.isfinite(v)) else 1.0
        bad = np.where(v < -1e-12 * max(scale, 1e-300))[0]
        if bad.size:
            k = bad[np.argmin(v[bad])]
            at = {str(s): float(pts[k, i]) for i, s in enumerate(syms)}
            warnings.warn(f"{model.name}: {name} {'S' if name == 'storage' else 'd'} = {e} is negative on the "
                          f"sample, e.g. {v[k]:.4g} at {at}; A2 needs a nonnegative "
                          f"{name} (check the model or the sampling domain=)", DissipativityWarning, stacklevel=3)


def all_identity(M, sampler):
    """``(True, "symbolic", 0.0)`` when every entry of ``M`` is identically zero, else the first failure of
    :func:`~.separation.is_identity` as ``(False, how, residual)``."""
    for e in M:
        ok, how, res = is_identity(e, sampler)
        if not ok:
            return False, how, res
    return True, "symbolic", 0.0
