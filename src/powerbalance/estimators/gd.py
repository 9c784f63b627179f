"""The G+D interlaced estimator of Lemma 1, eqs. (intestt) and (aydelt)."""

from __future__ import annotations

from typing import Callable

import numpy as np
from numba.core.registry import CPUDispatcher

from .._validation import as_matrix, as_vector, call_checked, positive_definite, positive_scalar, reject_unknown
from . import _kernels as K
from .base import AbstractEstimator

__all__ = ["GDEstimator"]

_FUSED_CACHE: dict = {}


def _fd_jacobian_py(G, theta, G0):
    q = theta.size
    J = np.empty((G0.size, q))
    for k in range(q):
        hk = np.finfo(float).eps ** (1 / 3) * max(1.0, abs(theta[k]))
        tp, tm = theta.copy(), theta.copy()
        tp[k] += hk
        tm[k] -= hk
        J[:, k] = (np.asarray(G(tp), dtype=float) - np.asarray(G(tm), dtype=float)) / (2 * hk)
    return J


class GDEstimator(AbstractEstimator):
    """G+D estimator (Lemma 1): gradient first stage, DREM-like mixing, monotone second stage.

    Continuous-time equations (eqs. (thegt), (phit), (thet), (delt), (yt))::

        theta_g' = gamma_g Omega (Y - Omega^T theta_g),      theta_g(0) = theta_g0
        Phi'     = -gamma_g Omega Omega^T Phi,                Phi(0) = I_p
        theta'   = gamma P T Delta (calY - Delta G(theta)),   theta(0) = theta0
        Delta = det(I_p - Phi),  calY = adj(I_p - Phi)(theta_g - Phi theta_g0)

    Converges globally and exponentially when ``T G`` is strongly P-monotone
    (A4) and ``Omega`` is interval exciting (A7).

    The sampled-data :meth:`update` takes the first stage exactly for held
    ``(y, omega)`` (both ``theta_g`` and ``Phi`` share the transition
    ``exp(-gamma_g dt Omega Omega^T)``), so ``theta_g - Phi theta_g0 =
    (I - Phi) G(theta)`` holds to rounding at every step; the second stage is
    an exponential-Euler step with ``Delta``, ``calY`` held at their new values
    (exact when ``T G`` is affine, stable at any ``dt``).

    Parameters
    ----------
    G : callable ``theta (q,) -> (p,)``
        The map of eq. (calg). A numba ``@njit`` function gives a fully
        compiled ``update``; a plain Python callable is called from Python.
    T : array_like (q, p)
        Designer's matrix of A4.
    P : array_like (q, q)
        Symmetric positive definite gain of A4.
    gamma_g, gamma : float > 0
        First- and second-stage adaptation gains.
    theta_g0 : array_like (p,)
    theta0 : array_like (q,)
    G_jacobian : callable ``theta -> (p, q)``, optional
        Jacobian of ``G``; central differences when omitted.

    Attributes
    ----------
    theta_hat, theta_g, Phi, delta, calY

    Examples
    --------
    >>> import numpy as np, powerbalance as pb
    >>> G = lambda th: np.array([th[0], th[0] ** 2, th[1]])
    >>> est = pb.GDEstimator(G=G, T=[[1, 0, 0], [0, 0, 1]], P=np.eye(2), gamma_g=100.0,
    ...                      gamma=50.0, theta_g0=np.zeros(3), theta0=np.ones(2))
    >>> est.update(0.0, np.zeros(3), 1e-3)   # no excitation: Delta = 0, no change
    array([1., 1.])
    """

    def __init__(self, *, G: Callable, T, P, gamma_g, gamma, theta_g0, theta0, G_jacobian: Callable | None = None,
                 **kwargs):
        reject_unknown("GDEstimator", kwargs)
        if not callable(G):
            raise TypeError(f"G: expected a callable theta -> (p,), got {type(G).__name__}")
        theta0 = as_vector("theta0", theta0)
        q = theta0.size
        theta_g0 = as_vector("theta_g0", theta_g0)
        p = theta_g0.size
        call_checked("G", G, (theta0.copy(),), (p,))
        if p < q:
            raise ValueError(f"theta_g0: A3 needs p >= q = {q}, got p = {p}")
        T = as_matrix("T", T, (q, p))
        P = positive_definite("P", P, q)
        self.gamma_g = positive_scalar("gamma_g", gamma_g)
        self.gamma = positive_scalar("gamma", gamma)
        if G_jacobian is not None:
            call_checked("G_jacobian", G_jacobian, (theta0.copy(),), (p, q))
        self.G, self.G_jacobian, self.T, self.P = G, G_jacobian, T, P
        self.p, self.q = p, q
        self.theta_g0, self.theta0 = theta_g0, theta0
        self._params = np.concatenate([[self.gamma_g, self.gamma], (P @ T).ravel(), theta_g0])
        self._aux = np.zeros(1 + p)
        self._state = self.initial_state()
        self._fused = None
        self.backend = "numba" if isinstance(G, CPUDispatcher) and (
            G_jacobian is None or isinstance(G_jacobian, CPUDispatcher)) else "python"

    # -- layout --------------------------------------------------------
    def initial_state(self) -> np.ndarray:
        p = self.p
        return np.concatenate([self.theta_g0, np.eye(p).ravel(), self.theta0])

    def _parts(self, state):
        p, q = self.p, self.q
        return state[:p], state[p:p + p * p].reshape(p, p), state[p + p * p:]

    @property
    def theta_hat(self) -> np.ndarray:
        """Current estimate of ``theta`` (eq. (thet))."""
        return self._parts(self._state)[2].copy()

    @property
    def theta_g(self) -> np.ndarray:
        """First-stage gradient estimate of ``G(theta)`` (eq. (thegt))."""
        return self._parts(self._state)[0].copy()

    @property
    def Phi(self) -> np.ndarray:
        """Transition matrix of the first stage (eq. (phit))."""
        return self._parts(self._state)[1].copy()

    @property
    def delta(self) -> float:
        """``Delta = det(I - Phi)`` (eq. (delt))."""
        return self.delta_of(self._state)

    @property
    def calY(self) -> np.ndarray:
        """``adj(I - Phi)(theta_g - Phi theta_g0)`` (eq. (yt))."""
        tg, Phi, _ = self._parts(self._state)
        return K.mixing(tg.copy(), Phi.copy(), self.theta_g0)[1]

    def output(self, state) -> np.ndarray:
        return self._parts(state)[2]

    def delta_of(self, state) -> float:
        tg, Phi, _ = self._parts(state)
        return float(K.det_adj(np.eye(self.p) - Phi)[0])

    def jacobian_G(self, theta) -> np.ndarray:
        """``dG/dtheta`` at ``theta``: the user's Jacobian or central differences."""
        if self.G_jacobian is not None:
            return np.asarray(self.G_jacobian(theta), dtype=float)
        return _fd_jacobian_py(self.G, theta, np.asarray(self.G(theta), dtype=float))

    # -- continuous-time face ------------------------------------------
    def rhs(self, state, y, omega) -> np.ndarray:
        """Vector field of eqs. (thegt), (phit), (thet) at a flat state.

        ``y`` has shape (m,), ``omega`` shape (p, m).
        """
        tg, Phi, th = self._parts(state)
        d_tg = self.gamma_g * (omega @ (y - omega.T @ tg))
        d_Phi = -self.gamma_g * (omega @ (omega.T @ Phi))
        delta, calY = K.mixing(np.ascontiguousarray(tg), np.ascontiguousarray(Phi), self.theta_g0)
        G_hat = np.asarray(self.G(th), dtype=float)
        d_th = K.second_stage_field(delta, calY, G_hat, self._params[2:2 + self.q * self.p].reshape(self.q, self.p),
                                    self.gamma)
        return np.concatenate([d_tg, d_Phi.ravel(), d_th])

    # -- sampled-data face ---------------------------------------------
    def _step(self, y, omega, dt) -> int:
        work = self._state.copy()
        p, q = self.p, self.q
        if self.backend == "numba":
            if self._fused is None:
                key = (self.G, self.G_jacobian)
                if key not in _FUSED_CACHE:
                    _FUSED_CACHE[key] = K.make_fused_update(self.G, self.G_jacobian)
                self._fused = _FUSED_CACHE[key]
            status = self._fused(work, self._params, y, omega, dt, p, q, self._aux)
        else:
            status = K.gd_first_stage(work, self._params, y, omega, dt, p, q, self._aux)
            if status == K.OK:
                th = work[p + p * p:].copy()
                G_hat = np.asarray(self.G(th), dtype=float)
                J_G = self.jacobian_G(th)
                if G_hat.shape != (p,) or J_G.shape != (p, q):
                    raise ValueError(f"G: expected shapes ({p},) and Jacobian ({p}, {q}), got {G_hat.shape} and {J_G.shape}")
                status = K.gd_second_stage(work, self._params, G_hat, J_G, dt, p, q, self._aux)
        if status == K.OK:
            self._state = work
        return status
