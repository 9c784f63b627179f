"""DREM with the Kreisselmeier regressor extension, and the monotone second stage of G+D."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .._validation import nonnegative_scalar, positive_scalar, reject_unknown
from . import _fields as FK
from . import _kernels_ext as KX
from .mixing import MixingEstimator

__all__ = ["DREMEstimator"]


class DREMEstimator(MixingEstimator):
    """DREM estimator with the Kreisselmeier extension: ``Delta = det(s Omega_e)``, ``calY = adj(s Omega_e) s Y_e``.

    Regressor extension (Kreisselmeier's filter of the normalised regression)::

        Omega_e' = -a Omega_e + w Omega Omega^T,   Omega_e(0) = 0
        Y_e'     = -a Y_e     + w Omega Y,         Y_e(0) = 0,       w = 1 / (1 + mu |Omega|^2)

    so that ``Y_e = Omega_e G(theta)`` (a p x p regression); mixing by the
    adjugate gives ``p`` scalar regressions with the common regressor
    ``Delta = det(s Omega_e)``::

        calY = adj(s Omega_e) s Y_e = Delta G(theta)
        theta' = gamma P T Delta (calY - Delta G(theta))           (eq. (thet), as G+D)

    Normalisation (so that ``Delta`` has a sane scale): dividing ``Y`` and
    ``Omega`` by ``sqrt(1 + mu |Omega|^2)`` keeps the regression and bounds
    ``tr(w Omega Omega^T) < 1 / mu``; ``a Omega_e`` is then the exponentially
    weighted *mean* of ``w Omega Omega^T``, whose trace is below ``1 / mu``,
    and the default ``s = p a`` (``p`` when ``a = 0``) gives
    ``0 <= Delta = det(s Omega_e) < (1 / mu)^p`` for ``a > 0`` by the AM-GM inequality, with
    ``Delta`` near 1 for large, isotropic excitation (``mu = 1``) whatever the
    units of ``Omega``. Without normalisation the circuit's ``Omega_3 ~ 225``
    gives ``det(Omega_e)`` of order ``1e9`` and second-stage rates
    ``gamma Delta^2`` beyond any integrator.

    Known limitation (measured in BENCHMARKS.md): with forgetting ``a > 0``
    and only *interval* excitation (A7, the regulation case), ``Omega_e``
    forgets the directions excited during the transient, ``Delta -> 0``
    exponentially and ``int Delta^2`` stays finite, so convergence needs
    ``gamma`` large enough to finish within the memory ``1/a``; ``a = 0``
    keeps the memory (``Omega_e`` the plain integral) with ``s`` setting the
    scale. Comparing with :class:`~powerbalance.estimators.LSDEstimator`:
    LS+D is this extension with ``a = beta`` and the extra normalisation
    ``1 / det(Omega_e + psi I)``, which makes each direction saturate.

    The sampled :meth:`update` is exact for the extension (a linear ODE with
    held input: ``Omega_e+ = e^{-a h} Omega_e + ((1 - e^{-a h}) / a) w Omega Omega^T``);
    the second stage is G+D's exponential-Euler step.

    Parameters
    ----------
    G, T, P, gamma, theta0, G_jacobian, projection
        As for :class:`~powerbalance.estimators.GDEstimator`.
    a : float >= 0
        Kreisselmeier filter rate (forgetting).
    mu : float >= 0, default 1
        Regressor normalisation (``0``: none).
    scale : float > 0, optional
        ``s``; default ``p a`` when ``a > 0``, else ``p``.

    Attributes
    ----------
    theta_hat, delta, calY, effective_rate, Omega_e, Y_e

    References
    ----------
    Aranovskiy S, Bobtsov A, Ortega R, Pyrkin A. Performance enhancement of parameter
    estimators via dynamic regressor extension and mixing. IEEE TAC 62(7):3546-3550, 2017.
    Kreisselmeier G. Adaptive observers with exponential rate of convergence. IEEE TAC
    22(1):2-8, 1977 (the extension). Ortega R, Nikiforov V, Gerasimov D. On modified
    parameter estimators for identification and adaptive control. A unified framework and
    some new schemes. Annual Reviews in Control 50, 2020.
    """

    _first_stage_kernel = staticmethod(KX.drem_first_stage)
    _mix_kernel = staticmethod(KX.drem_mix)
    _field_kernel = staticmethod(FK.drem_field)
    _field_mix = staticmethod(FK.drem_mix)
    _field_first_step = staticmethod(FK.drem_first_step)

    def __init__(self, *, G: Callable, T, P, a, gamma, theta0, mu=1.0, scale=None,
                 G_jacobian: Callable | None = None, projection=None, **kwargs):
        reject_unknown("DREMEstimator", kwargs)
        self._init_second_stage(G=G, T=T, P=P, gamma=gamma, theta0=theta0, G_jacobian=G_jacobian)
        self.a = nonnegative_scalar("a", a)
        self.mu = nonnegative_scalar("mu", mu)
        self.scale = self.p * (self.a if self.a > 0 else 1.0) if scale is None else positive_scalar("scale", scale)
        p = self.p
        self._n1 = p * p + p
        self._params = np.concatenate([[self.a, self.gamma], self._PT.ravel(), [self.mu, self.scale]])
        self._finish_init(projection)

    def _first_initial(self) -> np.ndarray:
        return np.zeros(self.p * self.p + self.p)

    def _first_field(self, first, y, omega) -> np.ndarray:
        p = self.p
        d = np.empty(p * p + p)
        w = 1.0 / (1.0 + self.mu * float(np.sum(np.square(omega))))
        om = np.ascontiguousarray(omega, dtype=float)
        FK.information_field_flat(first[:p * p], first[p * p:], np.ascontiguousarray(y, dtype=float).ravel(),
                                  om.ravel(), p, om.shape[1], self.a, w, d[:p * p], d[p * p:])
        return d

    @property
    def Omega_e(self) -> np.ndarray:
        """Extended regressor ``Omega_e`` (p, p)."""
        p = self.p
        return self._state[:p * p].reshape(p, p).copy()

    @property
    def Y_e(self) -> np.ndarray:
        """Extended output ``Y_e`` (p,)."""
        p = self.p
        return self._state[p * p:p * p + p].copy()
