"""Gradient estimator on a linear regression, eq. (graest)."""

from __future__ import annotations

import numpy as np

from .._validation import as_vector, positive_scalar, reject_unknown
from . import _kernels as K
from . import _kernels_ext as KX
from .base import AbstractEstimator

__all__ = ["GradientEstimator"]


class GradientEstimator(AbstractEstimator):
    """Gradient estimator ``Theta' = gamma Omega (Y - Omega^T Theta)``, eq. (graest).

    Works on any linear regression ``Y = Omega^T Theta`` with scalar or vector
    ``Y`` -- the standard LRE of Proposition 2 in the paper's comparison. The
    sampled-data :meth:`update` is the exact solution for held ``(y, omega)``:
    ``Theta+ = exp(-gamma dt Omega Omega^T) Theta + ...`` (see
    :func:`powerbalance.linalg.exact_gradient_step`), stable at any ``dt``.

    Parameters
    ----------
    gamma : float > 0
    theta0 : array_like (p,)
        Initial estimate ``Theta(0)``.

    Attributes
    ----------
    theta_hat : ndarray (p,)
    """

    def __init__(self, *, gamma, theta0, **kwargs):
        reject_unknown("GradientEstimator", kwargs)
        self.gamma = positive_scalar("gamma", gamma)
        self.theta0 = as_vector("theta0", theta0)
        if self.theta0.size == 0:
            raise ValueError("theta0: expected at least one parameter, got an empty vector")
        self.p = self.theta0.size
        self._state = self.initial_state()

    def initial_state(self) -> np.ndarray:
        return self.theta0.copy()

    @property
    def theta_hat(self) -> np.ndarray:
        """Current estimate of ``Theta``."""
        return self._state.copy()

    def output(self, state) -> np.ndarray:
        return state

    def rhs(self, state, y, omega) -> np.ndarray:
        """Vector field of eq. (graest); ``y`` (m,), ``omega`` (p, m)."""
        return self.gamma * (omega @ (y - omega.T @ state))

    def compiled_step(self):
        """``(kernel, params, aux)`` of the compiled-step protocol; ``params = [gamma]``."""
        return KX.gradient_step, np.array([self.gamma]), np.zeros(1)

    def _step(self, y, omega, dt) -> int:
        work = self._state.copy()
        status = K.gradient_update(work, self.gamma, y, omega, dt)
        if status == K.OK:
            self._state = work
        return status
