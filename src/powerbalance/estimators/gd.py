"""The G+D interlaced estimator of Lemma 1, eqs. (intestt) and (aydelt), and its normalised-gradient variant."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .._validation import as_vector, nonnegative_scalar, positive_scalar, reject_unknown
from . import _kernels as K
from . import _kernels_ext as KX
from .mixing import MixingEstimator

__all__ = ["GDEstimator", "NormalizedGDEstimator"]


class _GradientFirstStage(MixingEstimator):
    """First stage ``theta_g' = g Omega (Y - Omega^T theta_g)``, ``Phi' = -g Omega Omega^T Phi`` with gain ``g = _gain(omega)``.

    State ``[theta_g (p), Phi (p*p)]``; mixing eq. (aydelt):
    ``Delta = det(I - Phi)``, ``calY = adj(I - Phi)(theta_g - Phi theta_g0)``.
    """

    _mix_kernel = staticmethod(KX.gd_mix)
    _entry_kind = "gd"

    def _init_gradient(self, G, T, P, gamma_g, gamma, theta_g0, theta0, G_jacobian) -> None:
        """Validate and store what G+D and its normalised variant share (everything but ``_params``)."""
        if not callable(G):
            raise TypeError(f"G: expected a callable theta -> (p,), got {type(G).__name__}")
        theta_g0 = as_vector("theta_g0", theta_g0)
        self._init_second_stage(G=G, T=T, P=P, gamma=gamma, theta0=theta0, p=theta_g0.size, p_name="theta_g0",
                                G_jacobian=G_jacobian)
        self.gamma_g = positive_scalar("gamma_g", gamma_g)
        self.theta_g0 = theta_g0
        self._n1 = self.p + self.p * self.p

    def _gain(self, omega) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def _first_initial(self) -> np.ndarray:
        return np.concatenate([self.theta_g0, np.eye(self.p).ravel()])

    def _first_field(self, first, y, omega) -> np.ndarray:
        p = self.p
        d = np.empty(p + p * p)
        K.first_stage_field(first[:p], first[p:].reshape(p, p), y, omega, self._gain(omega), d[:p],
                            d[p:].reshape(p, p))
        return d

    @property
    def theta_g(self) -> np.ndarray:
        """First-stage gradient estimate of ``G(theta)`` (eq. (thegt))."""
        return self._state[:self.p].copy()

    @property
    def Phi(self) -> np.ndarray:
        """Transition matrix of the first stage (eq. (phit))."""
        p = self.p
        return self._state[p:p + p * p].reshape(p, p).copy()


class GDEstimator(_GradientFirstStage):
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
    (stable at any ``dt``; for *frozen* ``Delta``, ``calY`` exact when ``T G``
    is affine, but with ``(y, omega)`` held ``Delta`` and ``calY`` still move
    within the step, so the step is first order in ``dt``). The second stage and
    the projection are shared with the other mixing estimators
    (:class:`~powerbalance.estimators.mixing.MixingEstimator`).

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
    projection : Box, ConvexSet or (lower, upper), optional
        Keep ``theta_hat`` in this convex set (see :mod:`powerbalance.estimators.projection`).

    Attributes
    ----------
    theta_hat, theta_g, Phi, delta, calY, effective_rate

    References
    ----------
    Wang L, Ortega R, Bobtsov A, Romero J, Yi B. Identifiability implies robust, globally
    exponentially convergent on-line parameter estimation. arXiv:2108.08436 (the paper's
    [WANetal], Proposition 7: the G+D estimator).

    Examples
    --------
    >>> import numpy as np, powerbalance as pb
    >>> G = lambda th: np.array([th[0], th[0] ** 2, th[1]])
    >>> est = pb.GDEstimator(G=G, T=[[1, 0, 0], [0, 0, 1]], P=np.eye(2), gamma_g=100.0,
    ...                      gamma=50.0, theta_g0=np.zeros(3), theta0=np.ones(2))
    >>> est.update(0.0, np.zeros(3), 1e-3)   # no excitation: Delta = 0, no change
    array([1., 1.])
    """

    _first_stage_kernel = staticmethod(K.gd_first_stage)

    def __init__(self, *, G: Callable, T, P, gamma_g, gamma, theta_g0, theta0, G_jacobian: Callable | None = None,
                 projection=None, **kwargs):
        reject_unknown("GDEstimator", kwargs)
        self._init_gradient(G, T, P, gamma_g, gamma, theta_g0, theta0, G_jacobian)
        self._params = np.concatenate([[self.gamma_g, self.gamma], self._PT.ravel(), self.theta_g0])
        self._finish_init(projection)

    def _gain(self, omega) -> float:
        return self.gamma_g


class NormalizedGDEstimator(_GradientFirstStage):
    """G+D with a normalised-gradient first stage: gain ``gamma_g / (1 + mu |Omega|^2)``.

    ::

        theta_g' = gamma_g Omega (Y - Omega^T theta_g) / (1 + mu |Omega|^2)
        Phi'     = -gamma_g Omega Omega^T Phi / (1 + mu |Omega|^2),     Phi(0) = I_p

    with the mixing and second stage of :class:`GDEstimator` (``|Omega|`` is
    the Frobenius norm when ``Y`` is a vector). Normalisation bounds the
    first-stage rates by ``gamma_g / mu`` whatever the size of ``Omega`` (the
    circuit's ``Omega_3 = F[x2^2]`` reaches 225, so G+D's rates reach
    ``5e6 1/s``), which makes the loop far less stiff, and makes the first
    stage invariant to a rescaling of ``(Y, Omega)`` for ``mu |Omega|^2 >> 1``.
    It does not change which directions get excited: a direction carrying a
    small share of ``|Omega|^2`` is excited *more slowly* than by G+D at the
    same ``gamma_g``. For held signals the normalised gain is constant, so the
    sampled step is G+D's exact step with ``dt / (1 + mu |Omega|^2)`` in the
    first stage.

    Parameters
    ----------
    G, T, P, gamma, theta_g0, theta0, G_jacobian, projection
        As for :class:`GDEstimator`.
    gamma_g : float > 0
    mu : float >= 0
        Normalisation weight (``mu = 0`` is G+D).

    References
    ----------
    Ioannou, P. A. and Sun, J., *Robust Adaptive Control*, 1996, §4.3 (normalised gradient).
    """

    _first_stage_kernel = staticmethod(KX.ngd_first_stage)
    _entry_kind = "ngd"

    def __init__(self, *, G: Callable, T, P, gamma_g, gamma, mu, theta_g0, theta0,
                 G_jacobian: Callable | None = None, projection=None, **kwargs):
        reject_unknown("NormalizedGDEstimator", kwargs)
        self._init_gradient(G, T, P, gamma_g, gamma, theta_g0, theta0, G_jacobian)
        self.mu = nonnegative_scalar("mu", mu)
        self._params = np.concatenate([[self.gamma_g, self.gamma], self._PT.ravel(), self.theta_g0, [self.mu]])
        self._finish_init(projection)

    def _gain(self, omega) -> float:
        return self.gamma_g / (1.0 + self.mu * float(np.sum(np.square(omega))))
