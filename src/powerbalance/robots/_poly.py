"""Tiny sparse polynomials in the unknown parameters, for the separation of A3.

A polynomial is a ``dict`` mapping an exponent tuple (length ``q``) to a
float coefficient. The standard inertial parameters of a body are
polynomials in its physical parameters (mass ``m``, centre of mass ``c``,
inertia about the centre of mass ``I_c``)::

    pi = (m, m c, I_c + m (|c|^2 1 - c c^T))         (Pinocchio's order of the 6 inertia entries)

so once the known physical parameters are replaced by their values, every
entry of ``pi`` is a polynomial in the unknowns ``theta``, and the storage
``S = phi_S(x)^T pi(theta)`` separates as ``S = (A^T phi_S)^T mu(theta) + phi_S^T pi_0``
with ``mu`` the distinct non-constant monomials (eq. (linparS) of A3).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Poly", "const", "monomial_split", "standard_from_physical", "var"]

Poly = dict


def const(value: float, q: int) -> Poly:
    """The constant polynomial ``value``."""
    return {(0,) * q: float(value)} if value != 0.0 else {}


def var(k: int, q: int) -> Poly:
    """The polynomial ``theta_k``."""
    e = [0] * q
    e[k] = 1
    return {tuple(e): 1.0}


def add(*ps: Poly) -> Poly:
    out: Poly = {}
    for p in ps:
        for e, c in p.items():
            out[e] = out.get(e, 0.0) + c
    return {e: c for e, c in out.items() if c != 0.0}


def scale(p: Poly, s: float) -> Poly:
    return {e: c * s for e, c in p.items() if c * s != 0.0}


def mul(a: Poly, b: Poly) -> Poly:
    out: Poly = {}
    for ea, ca in a.items():
        for eb, cb in b.items():
            e = tuple(i + j for i, j in zip(ea, eb))
            out[e] = out.get(e, 0.0) + ca * cb
    return {e: c for e, c in out.items() if c != 0.0}


def standard_from_physical(m: Poly, c: list, I_c: list, q: int, R=None, p=None) -> list:
    """The 10 standard parameters ``(m, m c, I_o)`` of a body, in Pinocchio's order, as polynomials.

    ``c`` (3 polynomials) and ``I_c`` (6 polynomials, order ``xx, xy, yy, xz, yz, zz``)
    are expressed in a frame placed at ``(R, p)`` in the body frame (identity
    when omitted): ``c_b = R c + p``, ``I_c,b = R I_c R^T``, and the inertia about
    the body origin is ``I_o = I_c,b + m (|c_b|^2 1 - c_b c_b^T)`` (parallel axis,
    ``-m [c_b]_x^2``).
    """
    R = np.eye(3) if R is None else np.asarray(R, dtype=float)
    p = np.zeros(3) if p is None else np.asarray(p, dtype=float)
    cb = [add(*[scale(c[j], R[i, j]) for j in range(3)], const(p[i], q)) for i in range(3)]
    idx = {(0, 0): 0, (0, 1): 1, (1, 1): 2, (0, 2): 3, (1, 2): 4, (2, 2): 5}

    def Ic(i, j):
        return I_c[idx[(min(i, j), max(i, j))]]

    Ib = {}
    for (i, j) in idx:
        # (R I R^T)_ij = sum_kl R_ik I_kl R_jl
        Ib[(i, j)] = add(*[scale(Ic(k, l), R[i, k] * R[j, l]) for k in range(3) for l in range(3)])
    sq = add(*[mul(cb[k], cb[k]) for k in range(3)])
    out = [m] + [mul(m, cb[k]) for k in range(3)]
    for (i, j) in idx:
        par = sq if i == j else {}
        par = add(par, scale(mul(cb[i], cb[j]), -1.0))
        out.append(add(Ib[(i, j)], mul(m, par)))
    return out


def monomial_split(polys: list, q: int, tol: float = 0.0):
    """``polys = A mu(theta) + pi_0``: the non-constant monomials' exponents ``E (p, q)``, ``A``, ``pi_0``.

    Monomials are ordered by total degree then lexicographically (reversed), so
    ``theta_k`` alone comes before ``theta_k theta_j``.
    """
    zero = (0,) * q
    monos = sorted({e for p in polys for e, c in p.items() if e != zero and abs(c) > tol},
                   key=lambda e: (sum(e), [-i for i in e]))
    index = {e: k for k, e in enumerate(monos)}
    A = np.zeros((len(polys), len(monos)))
    pi0 = np.zeros(len(polys))
    for r, p in enumerate(polys):
        for e, c in p.items():
            if e == zero:
                pi0[r] = c
            elif abs(c) > tol:
                A[r, index[e]] = c
    E = np.array(monos, dtype=np.int64).reshape(len(monos), q)
    return E, A, pi0
