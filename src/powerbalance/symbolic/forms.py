"""The forms a symbolic model derives: A3's separation (eq. (linpar)), remark P10's, and A6's (eq. (linparsys)).

Each is a frozen record of sympy matrices; the separations stack their
parameter functions into ``G`` of eq. (calg).
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

__all__ = ["Separation", "CombinedSeparation", "StandardParameterisation"]


class _Blocks:
    """Stacked view shared by the separations: ``G`` is the column of the blocks' ``G`` in ``terms()`` order."""

    def terms(self):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def G(self) -> sp.Matrix:
        """Stacked ``G`` (eq. (calg)): the blocks in the order of :meth:`terms`."""
        return sp.Matrix.vstack(*[blk[3] for blk in self.terms()])

    @property
    def sizes(self) -> dict:
        return {blk[0]: blk[3].rows for blk in self.terms()}

    @property
    def p(self) -> int:
        return self.G.rows

    def __str__(self) -> str:
        return _describe(self)


@dataclass(frozen=True)
class Separation(_Blocks):
    """The separable power balance of A3, eq. (linpar), stacked as in eq. (calg).

    ``s = phi_s^T G_s + b_s``, ``S = phi_S^T G_S + b_S``, ``d = phi_d^T G_d + b_d``
    and ``G = col(G_s, G_S, G_d)``; every ``phi`` and ``b`` is free of
    parameters, every ``G`` free of signals. ``phi_s``, ``b_s`` are functions of
    ``(x, u_p, y_p)``, the others of ``x``.

    Attributes
    ----------
    phi_s, phi_S, phi_d, G_s, G_S, G_d, G : sympy Matrix (column vectors)
    b_s, b_S, b_d : sympy expressions
    p : int                    ``p = p_s + p_S + p_d``
    sizes : dict               ``{"s": p_s, "S": p_S, "d": p_d}``
    notes : tuple of str       what the derivation merged or dropped
    """

    phi_s: sp.Matrix
    b_s: sp.Expr
    G_s: sp.Matrix
    phi_S: sp.Matrix
    b_S: sp.Expr
    G_S: sp.Matrix
    phi_d: sp.Matrix
    b_d: sp.Expr
    G_d: sp.Matrix
    notes: tuple = ()

    def terms(self):
        """``(name, phi, b, G, signal kind)`` for each term, in the stacking order ``G = col(G_s, G_S, G_d)``."""
        return (("s", self.phi_s, self.b_s, self.G_s, "all"), ("S", self.phi_S, self.b_S, self.G_S, "x"),
                ("d", self.phi_d, self.b_d, self.G_d, "x"))


@dataclass(frozen=True)
class CombinedSeparation(_Blocks):
    """Combined form of remark P10: ``s - d = phi_sd^T G_sd + b_sd``, ``S = phi_S^T G_S + b_S``.

    ``G = col(G_sd, G_S)``. Remark P10 writes ``s + d``; the power balance
    is ``dS/dt = s - d``, so the net supply ``s - d`` is what is parameterised
    (the core's :meth:`PowerBalance.combined` uses the same convention).
    """

    phi_sd: sp.Matrix
    b_sd: sp.Expr
    G_sd: sp.Matrix
    phi_S: sp.Matrix
    b_S: sp.Expr
    G_S: sp.Matrix
    notes: tuple = ()

    def terms(self):
        """``(name, phi, b, G, signal kind)`` for each term, in the stacking order ``G = col(G_sd, G_S)``."""
        return (("sd", self.phi_sd, self.b_sd, self.G_sd, "all"), ("S", self.phi_S, self.b_S, self.G_S, "x"))


@dataclass(frozen=True)
class StandardParameterisation:
    """Assumption A6, eq. (linparsys): ``f = w_f C(theta) + b_f``, ``g_ij = phi_g_ij^T C(theta) + b_g_ij``.

    Attributes
    ----------
    w_f : sympy Matrix (n, n_w)
    b_f : sympy Matrix (n, 1)
    phi_g : list of sympy Matrix, ``phi_g[k]`` is the (n, n_p) matrix of the k-th entries of ``phi_g_ij``
    B_g : sympy Matrix (n, n_p), eq. (inpmat)
    C : sympy Matrix (n_w, 1), the overparameterisation ``Theta = C(theta)`` (eq. (The))
    """

    w_f: sp.Matrix
    b_f: sp.Matrix
    phi_g: list
    B_g: sp.Matrix
    C: sp.Matrix

    @property
    def n_w(self) -> int:
        return self.C.rows


def _describe(sep) -> str:
    lines = [f"{type(sep).__name__} (p = {sep.p}):"]
    for name, phi, b, G, _ in sep.terms():
        lines.append(f"  {name}: phi_{name} = {list(phi)}, G_{name} = {list(G)}, b_{name} = {b}")
    for n in sep.notes:
        lines.append(f"  note: {n}")
    return "\n".join(lines)
