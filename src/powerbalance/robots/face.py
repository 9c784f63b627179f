"""The robot model's face to the rest of the library: logs, identification, PBEP, A4 and the estimator.

:class:`LibraryFace` is mixed into :class:`~powerbalance.robots.RobotModel`;
it uses only the model's ``params``, ``states``, ``ports``, ``E``, ``G``,
``theta_nominal`` and bodies.
"""

from __future__ import annotations

import numpy as np

from .._validation import as_vector, real_array
from .loading import RobotModelError

__all__ = ["LibraryFace"]

COM_AXES = ("x", "y", "z")


class LibraryFace:
    """Logs (:meth:`log`), :func:`powerbalance.identify` (:meth:`identify`), the PBEP, A4 (:meth:`a4`) and LS+D."""

    @property
    def names(self) -> dict:
        """``{"params", "states", "ports", "G", "model"}``: the ``names=`` of :func:`powerbalance.identify` for
        this model (``G``: the monomials' names, ``model``: the robot's name)."""
        return {"params": list(self.params), "states": list(self.states), "ports": list(self.ports),
                "G": list(self.G_names), "model": self.name}

    def pbep(self, filter):
        """The PBEP of Proposition 1 on :attr:`power_balance` (``filter``: ``lam`` or any filter, remark P8)."""
        from ..regression import PBEP

        return PBEP(self.power_balance, filter)

    def log(self, t, x, tau):
        """A log (pandas DataFrame with ``t``, :attr:`states`, :attr:`ports`) for :func:`powerbalance.identify`."""
        import pandas as pd

        t = as_vector("t", t)
        N = t.size
        x = real_array("x", x)
        tau = real_array("tau", tau)
        if x.shape != (N, self.n):
            raise ValueError(f"x: expected shape ({N}, {self.n}) (rows of t, q and qdot), got {x.shape}")
        if tau.shape != (N, self.nv):
            raise ValueError(f"tau: expected shape ({N}, {self.nv}) (rows of t, one torque per joint), got {tau.shape}")
        cols = {"t": t}
        cols.update({s: x[:, k] for k, s in enumerate(self.states)})
        cols.update({s: tau[:, k] for k, s in enumerate(self.ports)})
        return pd.DataFrame(cols)

    def identify(self, data, *, method="ls", **kwargs):
        """:func:`powerbalance.identify` on :attr:`power_balance` with :attr:`names` (PBEP least squares + second
        stage; the parameter names of :attr:`params` index the result)."""
        from ..identification import identify

        return identify(self.power_balance, data, names=self.names, method=method, **kwargs)

    def a4(self, box=None) -> dict:
        """A valid ``T``, ``P`` of assumption A4 (``T G`` strongly ``P``-monotone) and a bound on ``rho``.

        Derivation. Every unknown enters ``G`` as a monomial of its own
        (``theta_j``: a mass, friction, inertia entry, standard parameter, or a
        centre-of-mass coordinate of a body of known mass) except a centre of
        mass ``c`` of a body whose mass ``m`` is also unknown, which enters only
        through ``m c`` (and ``m c c^T``). ``T`` selects, per unknown, ``theta_j``
        or ``m c_j``, so ``W = T G`` is ``theta`` except for the blocks
        ``(m, c) -> (m, m c)``, which are invertible for ``m != 0``
        (``c = (m c)/m``). Their Jacobian is ``[[1, 0], [c, m 1]]``; with
        ``P = diag(alpha, 1, 1, 1)`` on the block, the symmetric part of ``P dW`` is
        ``[[alpha, c^T/2], [c/2, m 1]]``, positive definite iff
        ``alpha m > |c|^2 / 4`` (Schur complement), with smallest eigenvalue
        ``min(m, (alpha + m)/2 - sqrt(((alpha - m)/2)^2 + |c|^2/4))``; every other
        direction has ``dW = 1``. On a box ``m >= m_lo > 0``, ``|c| <= c_max`` the
        worst point is ``(m_lo, c_max)``, so A4 holds with
        ``rho = min over blocks of that eigenvalue`` (and 1) by the mean-value theorem
        (the box is convex). ``alpha = max(1, c_max^2 / m_lo)``.

        Parameters
        ----------
        box : dict name -> (lo, hi), optional
            Bounds on the parameters (default: each ``theta_nominal`` +-50 %,
            centre-of-mass coordinates +-0.2 m around nominal).

        Returns
        -------
        dict with ``T (q, p)``, ``P (q, q)``, ``rho`` (lower bound over the box), ``box``.
        """
        q, E = self.q, self.E
        box = dict(box or {})
        bad = set(box) - set(self.params)
        if bad:
            raise RobotModelError(f"box: {sorted(bad)} are not parameters of the model ({list(self.params)})")
        lo, hi = np.empty(q), np.empty(q)
        for k, name in enumerate(self.params):
            if name in box:
                lo[k], hi[k] = map(float, box[name])
            else:
                v = self.theta_nominal[k]
                w = 0.2 if ".com." in name else 0.5 * abs(v) + 1e-3
                lo[k], hi[k] = v - w, v + w
        T = np.zeros((q, self.p))
        P = np.eye(q)
        rho = 1.0
        bodies = self._bodies + [self._payload]
        for j in range(q):
            e = np.zeros(q, dtype=np.int64)
            e[j] = 1
            hit = np.flatnonzero((E == e).all(axis=1))
            if hit.size:
                T[j, hit[0]] = 1.0
        for b in bodies:
            if b.mode != "physical" or "mass" not in b.vars:
                continue
            km = b.vars["mass"]
            kc = [b.vars[f"com.{a}"] for a in COM_AXES if f"com.{a}" in b.vars]
            if not kc:
                continue
            if T[kc].any():
                continue
            for k in kc:
                e = np.zeros(q, dtype=np.int64)
                e[km] = e[k] = 1
                T[k, np.flatnonzero((E == e).all(axis=1))[0]] = 1.0
            m_lo = lo[km]
            if not m_lo > 0:
                raise RobotModelError(f"box: A4 for ({self.params[km]}, centre of mass) needs a mass bounded away "
                                      f"from 0, got lower bound {m_lo}")
            c2 = float(sum(max(lo[k] ** 2, hi[k] ** 2) for k in kc))
            alpha = max(1.0, c2 / m_lo)
            P[km, km] = alpha
            lam = min(m_lo, (alpha + m_lo) / 2 - np.sqrt(((alpha - m_lo) / 2) ** 2 + c2 / 4))
            rho = min(rho, lam)
        missing = [self.params[j] for j in range(q) if not T[j].any()]
        if missing:
            raise RobotModelError(f"a4: no monotone selection found for {missing}; give T and P yourself")
        return {"T": T, "P": P, "rho": float(rho), "box": {n: (float(a), float(b))
                                                           for n, a, b in zip(self.params, lo, hi)}}

    def lsd_estimator(self, *, theta0=None, f0=1e6, gamma=20.0, box=None, **kwargs):
        """The recommended estimator (:class:`~powerbalance.LSDEstimator`) with ``T``, ``P`` of :meth:`a4`."""
        from ..estimators import LSDEstimator

        a4 = self.a4(box)
        th0 = self.theta_nominal if theta0 is None else as_vector("theta0", theta0, self.q)
        return LSDEstimator(G=self._G, G_jacobian=self._G_jac, T=a4["T"], P=a4["P"], f0=f0, gamma=gamma,
                            theta0=th0, **kwargs)

