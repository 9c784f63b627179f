"""LS+D: least-squares first stage with the mixing and monotone second stage of G+D."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .._validation import as_vector, nonnegative_scalar, positive_scalar, reject_unknown
from . import _fields as FK
from . import _kernels_ext as KX
from .mixing import MixingEstimator

__all__ = ["LSDEstimator"]


class LSDEstimator(MixingEstimator):
    """LS+D estimator: least squares (``F(0) = f0 I``, optional forgetting ``beta``) + mixing + eq. (thet).

    The first stage is recursive least squares on ``Y = Omega^T G`` with the
    transition ``Phi`` of G+D::

        theta_g' = F Omega (Y - Omega^T theta_g),            theta_g(0) = theta_g0
        F'       = beta F - F Omega Omega^T F,               F(0) = f0 I
        Phi'     = -F Omega Omega^T Phi,                     Phi(0) = I_p
        Delta = det(I - Phi),   calY = adj(I - Phi)(theta_g - Phi theta_g0)
        theta'   = gamma P T Delta (calY - Delta G(theta))   (eq. (thet), as G+D)

    Derived representation (what is stored): with ``R = F^{-1}``,
    ``R' = -beta R + Omega Omega^T``, ``(R theta_g)' = -beta R theta_g + Omega Y``
    and ``(R Phi)' = -beta R Phi``, so ``R Phi = psi I`` with
    ``psi = e^{-beta t} / f0``. Then ``M := R (I - Phi) = R - psi I`` and
    ``N := R (theta_g - Phi theta_g0)`` obey the linear equations::

        M' = -beta M + Omega Omega^T,   M(0) = 0      (M = int e^{-beta (t-s)} Omega Omega^T ds)
        N' = -beta N + Omega Y,         N(0) = 0      (N = int e^{-beta (t-s)} Omega Y ds)
        psi' = -beta psi,               psi(0) = 1 / f0

    and the mixing is ``Delta = det(M) / det(M + psi I) = prod lambda_i / (lambda_i + psi)``,
    ``calY = adj(M) N / det(M + psi I)`` (``lambda_i`` the eigenvalues of ``M``).
    For held ``(Y, Omega)`` over ``h`` the exact step is
    ``M+ = e^{-beta h} M + ((1 - e^{-beta h}) / beta) Omega Omega^T`` (``h Omega Omega^T``
    without forgetting), ``N+`` likewise with ``Omega Y``, ``psi+ = e^{-beta h} psi``;
    ``N = M G`` and ``calY = Delta G`` hold to rounding at any ``h``.

    Properties: ``0 <= Delta < 1``; each excited direction of ``M`` contributes a
    factor ``lambda_i / (lambda_i + psi)``, which *saturates* near 1 once
    ``lambda_i >> psi = 1 / f0``, where G+D's ``det(I - Phi)`` multiplies the
    small factors of weakly excited directions without bound on how long it
    takes. Without forgetting ``Phi = (I + f0 int Omega Omega^T)^{-1}`` is
    symmetric and ``Delta`` non-decreasing. With forgetting (``beta > 0``),
    ``psi -> 0`` and ``Delta -> 1`` for any persistently non-singular ``M`` (the
    initial ``F(0)`` is forgotten); the stored ``(M, N, psi)`` never blows up,
    unlike ``F`` (covariance wind-up), because the mixing is invariant to their
    common scale. The first stage has no fast modes (no ``gamma_g |Omega|^2``
    rates), so the closed loop is much less stiff than with G+D.

    Accuracy: ``calY = Delta G`` holds up to ``~ eps f0 ||M|| |G|`` (rounding of
    ``M`` in a barely excited direction, divided by ``psi``), so ``f0`` should stay
    well below ``1 / (eps ||M||)`` over the run (circuit: ``||M|| ~ 1e6`` at 20 s,
    ``f0 <= ~1e7``).

    Integrator cost (measured on the circuit, LSODA): where one direction of
    ``M`` is barely excited (``lambda_min(M) ~ 2e-3`` against ``||M|| ~ 3e5``,
    e.g. from ``theta_hat(0) = (0.6, 1.5)``) the field of ``theta_hat`` carries
    rounding at the ``1e-8`` level relative, and the default tolerances
    (``rtol = 1e-9``, ``atol = 1e-11``) cost ~3e5 evaluations (25 s) instead of
    ~4e3; ``rtol = 1e-7, atol = 1e-9`` gives ``|theta_hat - theta|_1 < 2e-6`` in
    1e4 evaluations. The sampled :meth:`update` has no such cost.

    ``theta_g0`` does not enter ``Delta`` or ``calY`` (as for G+D, where
    ``theta_g - Phi theta_g0`` is the forced response); it is kept for the
    reported ``theta_g``.

    Parameters
    ----------
    G, T, P, gamma, theta0, G_jacobian, projection
        As for :class:`~powerbalance.estimators.GDEstimator`.
    f0 : float > 0
        Initial gain ``F(0) = f0 I``. Sets the excitation scale: a direction is
        "excited" once ``int Omega Omega^T`` along it exceeds ``1 / f0``.
    beta : float >= 0, default 0
        Forgetting factor (``0``: none).
    theta_g0 : array_like (p,), optional
        Default zeros.

    Attributes
    ----------
    theta_hat, delta, calY, effective_rate, information (``M``), F, Phi, theta_g

    References
    ----------
    Ioannou P A, Sun J. *Robust Adaptive Control*, 1996, §4.3.6 (least squares with forgetting).
    Wang L, Ortega R, Bobtsov A, Romero J, Yi B. arXiv:2108.08436 (G+D; the mixing and second stage).
    Aranovskiy S, Bobtsov A, Ortega R, Pyrkin A. Performance enhancement of parameter estimators
    via dynamic regressor extension and mixing. IEEE TAC 62(7), 2017 (mixing by the adjugate).

    Examples
    --------
    >>> import numpy as np, powerbalance as pb
    >>> est = pb.LSDEstimator(G=lambda th: np.array([th[0]]), T=[[1.0]], P=[[1.0]], f0=1e4,
    ...                       gamma=10.0, theta0=[0.0])
    >>> for _ in range(100):
    ...     _ = est.update(2.0, [1.0], 0.01)      # Y = Omega * theta with theta = 2
    >>> round(est.delta, 6), round(float(est.theta_hat[0]), 3)
    (0.9999, 2.0)
    """

    _first_stage_kernel = staticmethod(KX.lsd_first_stage)
    _mix_kernel = staticmethod(KX.lsd_mix)
    _field_kernel = staticmethod(FK.lsd_field)
    _field_mix = staticmethod(FK.lsd_mix)
    _field_first_step = staticmethod(FK.lsd_first_step)

    def __init__(self, *, G: Callable, T, P, f0, gamma, theta0, beta=0.0, theta_g0=None,
                 G_jacobian: Callable | None = None, projection=None, **kwargs):
        reject_unknown("LSDEstimator", kwargs)
        if not callable(G):
            raise TypeError(f"G: expected a callable theta -> (p,), got {type(G).__name__}")
        p = None if theta_g0 is None else as_vector("theta_g0", theta_g0).size
        self._init_second_stage(G=G, T=T, P=P, gamma=gamma, theta0=theta0, p=p,
                                p_name="G" if theta_g0 is None else "theta_g0", G_jacobian=G_jacobian)
        self.f0 = positive_scalar("f0", f0)
        self.beta = nonnegative_scalar("beta", beta)
        self.theta_g0 = np.zeros(self.p) if theta_g0 is None else as_vector("theta_g0", theta_g0, self.p)
        p = self.p
        self._n1 = p * p + p + 1
        self._params = np.concatenate([[self.beta, self.gamma], self._PT.ravel(), self.theta_g0, [self.f0]])
        self._finish_init(projection)

    def _first_initial(self) -> np.ndarray:
        p = self.p
        return np.concatenate([np.zeros(p * p + p), [1.0 / self.f0]])

    def _first_field(self, first, y, omega) -> np.ndarray:
        p = self.p
        d = np.empty(p * p + p + 1)
        om = np.ascontiguousarray(omega, dtype=float)
        FK.information_field_flat(first[:p * p], first[p * p:p * p + p], np.ascontiguousarray(y, dtype=float).ravel(),
                                  om.ravel(), p, om.shape[1], self.beta, 1.0, d[:p * p], d[p * p:p * p + p])
        d[-1] = -self.beta * first[-1]
        return d

    @property
    def information(self) -> np.ndarray:
        """``M = int_0^t e^{-beta (t - s)} Omega Omega^T ds`` (``= F^{-1} (I - Phi)``)."""
        p = self.p
        return self._state[:p * p].reshape(p, p).copy()

    @property
    def psi(self) -> float:
        """``psi = e^{-beta t} / f0`` (``F^{-1} Phi = psi I``)."""
        return float(self._state[self.p * self.p + self.p])

    @property
    def F(self) -> np.ndarray:
        """Least-squares gain ``F = (M + psi I)^{-1}`` (inf entries once wound up beyond float range)."""
        with np.errstate(all="ignore"):
            return np.linalg.inv(self.information + self.psi * np.eye(self.p))

    @property
    def Phi(self) -> np.ndarray:
        """``Phi = psi F`` (``= (I + f0 M)^{-1}`` without forgetting)."""
        return self.psi * self.F

    @property
    def theta_g(self) -> np.ndarray:
        """Least-squares estimate of ``G(theta)``: ``F (N + psi theta_g0)``."""
        p = self.p
        N = self._state[p * p:p * p + p]
        return self.F @ (N + self.psi * self.theta_g0)
