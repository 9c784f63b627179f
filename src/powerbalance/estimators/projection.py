"""Parameter projection for the second stage: keep ``theta_hat`` in a convex set where ``beta`` is defined.

Certainty equivalence evaluates ``beta(x, theta_hat, t)``, which may be undefined
for some estimates (§5.1: ``beta = -x1 / theta_hat - x2`` at ``theta_hat = 0``).
A mixing estimator (G+D, LS+D, DREM, normalised G+D) accepts
``projection=K`` with ``K`` a closed convex set that contains the true
``theta``; then ``theta_hat(t)`` stays in ``K`` and convergence is kept:

* continuous face: ``theta_hat' = Pr_K(theta_hat, f)``, a projection of the
  field ``f = gamma P T Delta (calY - Delta G(theta_hat))`` of eq. (thet) that
  removes its outward part at the boundary, in the Euclidean metric (for a
  :class:`Box`, the smooth projection of Pomet and Praly over a thin boundary
  layer, so that the field stays Lipschitz for the integrator);
* sampled face: ``theta_hat+ = argmin_{th in K} |th - z|`` of the unprojected
  exponential-Euler step ``z``.

Why convergence is kept, and why the metric is Euclidean: with ``e = theta_hat - theta``
the unprojected error obeys ``e' = -gamma Delta^2 P T (G(theta_hat) - G(theta))``.
A4 as stated in the paper (eq. (monpro-S)) and as
:func:`~powerbalance.symbolic.check_monotone` certifies it,
``(a - b)^T P (W(a) - W(b)) >= rho |a - b|^2`` with ``W = T G``, makes
``V = |e|^2 / 2`` decrease: ``V' = -gamma Delta^2 e^T P (W(theta_hat) - W(theta))
<= -gamma rho Delta^2 |e|^2``. (The Lyapunov function ``e^T P^{-1} e / 2`` of the
paper's proof of Proposition 3 needs ``T G`` monotone *without* ``P``; the two
coincide for ``P = rho I``.) ``theta in K`` makes ``-e`` a tangent direction,
so removing the outward part of ``f`` along the Euclidean normal only removes a
part with ``(f - Pr f)^T (-e) <= 0``: ``V' = e^T Pr f <= e^T f`` (for the box's
boundary layer this needs the true ``theta`` beyond the layer, whose width is
``Box(layer=...)``). In the sampled face the Euclidean projection onto a convex
set is non-expansive towards ``theta``: ``|theta_hat+ - theta| <= |z - theta|``.
A projection in the ``P^{-1}`` metric instead can increase ``|e|`` when ``P`` is
not diagonal, and the estimate then sticks at a wrong corner of the box
(``tests/test_estimators.py::test_projection_metric_nondiagonal_P``).

Convex-set hook: subclass :class:`ConvexSet` and implement
:meth:`ConvexSet.project` (and, for a sharper continuous face,
:meth:`ConvexSet.tangent`); such a set runs from Python (the estimator's
``backend`` is then ``"python"``). :class:`Box` is compiled.

References
----------
Ioannou, P. A. and Sun, J., *Robust Adaptive Control*, Prentice Hall, 1996,
§4.4.2 (gradient projection) and §8.5.5 (parameter projection in robust adaptive laws).
Pomet, J.-B. and Praly, L., Adaptive nonlinear regulation: estimation from the Lyapunov
equation, IEEE TAC 37(6):729-740, 1992 (smooth projection).
"""

from __future__ import annotations

import numpy as np

from .._validation import real_array, reject_unknown
from . import _kernels_ext as KX

__all__ = ["ConvexSet", "Box"]


class ConvexSet:
    """Abstract closed convex set ``K`` of parameter values (the projection hook).

    Subclasses implement :meth:`project` and :meth:`contains`; :meth:`tangent`
    has a default built from :meth:`project`.
    """

    q: int | None = None  # dimension, when the set knows it (checked against the estimator's q)

    def project(self, z, W) -> np.ndarray:  # pragma: no cover - abstract
        """``argmin_{th in K} (th - z)^T W (th - z)`` for a symmetric positive definite ``W`` (q, q)."""
        raise NotImplementedError

    def contains(self, theta) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def tangent(self, theta, v, W) -> np.ndarray:
        """Projection of ``v`` onto the tangent cone of ``K`` at ``theta`` (metric ``W``; continuous face).

        Default: the one-sided difference ``(project(theta + h v) - theta) / h`` with
        ``h = 1e-7 / max(1, |v|)``, exact for polyhedral sets once ``h`` is small;
        ``v`` unchanged in the interior. This field is discontinuous at the
        boundary, which makes an implicit integrator crawl there: override it with a
        smooth version (as :class:`Box` does) for continuous-time simulation.
        """
        theta = np.asarray(theta, dtype=float)
        v = np.asarray(v, dtype=float)
        h = 1e-7 / max(1.0, float(np.max(np.abs(v), initial=0.0)))
        if self.contains(theta + h * v):
            return v.copy()
        return (np.asarray(self.project(theta + h * v, W), dtype=float) - theta) / h


class Box(ConvexSet):
    """The box ``lower <= theta <= upper`` (bounds may be ``-inf``/``inf``); projected in the metric ``W`` given.

    Parameters
    ----------
    lower, upper : array_like (q,)
        ``lower < upper`` componentwise. ``theta_hat(0)`` and the true ``theta``
        must lie in the box.
    layer : array_like (q,) or float, optional
        Width of the boundary layer of the continuous-time projection (the
        true ``theta`` should lie beyond it); default 1% of ``upper - lower``,
        or of ``max(1, |bound|)`` for a half-infinite side.

    Examples
    --------
    >>> import numpy as np
    >>> Box([0.1], [10.0]).project(np.array([-1.0]), np.eye(1))
    array([0.1])
    """

    def __init__(self, lower, upper, layer=None, **kwargs):
        reject_unknown("Box", kwargs)
        lo = np.atleast_1d(real_array("lower", lower)).copy()
        hi = np.atleast_1d(real_array("upper", upper)).copy()
        if lo.ndim != 1 or hi.shape != lo.shape:
            raise ValueError(f"lower, upper: expected vectors of the same shape (q,), got {lo.shape} and {hi.shape}")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError("lower, upper: expected numbers or +-inf, got NaN")
        if not np.all(lo < hi):
            raise ValueError(f"lower, upper: expected lower < upper componentwise, got {lo.tolist()} and {hi.tolist()}")
        self.lower, self.upper, self.q = lo, hi, lo.size
        if layer is None:
            width = np.where(np.isfinite(hi - lo), hi - lo,
                             np.maximum(1.0, np.where(np.isfinite(lo), np.abs(lo), np.abs(hi))))
            width = np.where(np.isfinite(width), width, 1.0)
            self.layer = 0.01 * width
        else:
            self.layer = np.broadcast_to(np.asarray(layer, dtype=float), lo.shape).copy()
            if not np.all(np.isfinite(self.layer) & (self.layer > 0)):
                raise ValueError(f"layer: expected positive finite widths, got {self.layer.tolist()}")

    def contains(self, theta) -> bool:
        theta = np.asarray(theta, dtype=float)
        return bool(np.all(theta >= self.lower) and np.all(theta <= self.upper))

    def project(self, z, W) -> np.ndarray:
        out = np.array(z, dtype=float)
        KX.box_project(out, self.lower, self.upper, np.ascontiguousarray(W, dtype=float))
        return out

    def tangent(self, theta, v, W) -> np.ndarray:
        """The smooth projection of the field ``v`` (see :func:`._kernels_ext.box_tangent`)."""
        out = np.array(v, dtype=float)
        P = np.linalg.inv(np.asarray(W, dtype=float))
        KX.box_tangent(np.asarray(theta, dtype=float), out, self.lower, self.upper, self.layer, P)
        return out

    def continuous_tail(self, W) -> np.ndarray:
        """``[lower, upper, layer, W^{-1}]``: the constants of the continuous face
        (:func:`._fields.box_tangent_flat`), as the compiled engine takes them."""
        P = np.linalg.inv(np.asarray(W, dtype=float))
        return np.concatenate([self.lower, self.upper, self.layer, P.ravel()])

    def tail(self, W) -> np.ndarray:
        """``[lower, upper, W]``: the projection tail of a compiled step's params."""
        return np.concatenate([self.lower, self.upper, np.asarray(W, dtype=float).ravel()])

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()}, layer={self.layer.tolist()})"


def as_projection(value, q: int):
    """``None``, a :class:`ConvexSet`, or a ``(lower, upper)`` pair -> ``None`` or a ConvexSet of dimension ``q``."""
    if value is None:
        return None
    if isinstance(value, ConvexSet):
        K = value
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        K = Box(*value)
    else:
        raise TypeError(f"projection: expected None, a Box, a ConvexSet or a (lower, upper) pair, "
                        f"got {type(value).__name__}")
    if K.q is not None and K.q != q:
        raise ValueError(f"projection: expected a set in R^{q} (q = len(theta0)), got one in R^{K.q}")
    return K


def _checked(K, what: str, out, q: int) -> np.ndarray:
    arr = np.asarray(out, dtype=float) if type(K) is Box else real_array(f"projection ({type(K).__name__}.{what})", out)
    if arr.shape != (q,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"projection: {type(K).__name__}.{what} returned "
                         f"{arr.tolist() if arr.size <= 8 else f'shape {arr.shape}'}; expected {q} finite values "
                         "(NaN/inf or a wrong shape from the set's hook; the estimator state was left unchanged)")
    return arr


def project_checked(K, z, W) -> np.ndarray:
    """``K.project(z, W)``, checked: a user set returning NaN or a wrong shape is named, not blamed on ``G``."""
    return _checked(K, "project", K.project(z, W), z.shape[0])


def tangent_checked(K, theta, v, W) -> np.ndarray:
    """``K.tangent(theta, v, W)``, checked as :func:`project_checked`."""
    return _checked(K, "tangent", K.tangent(theta, v, W), v.shape[0])


def _check_inside(K, theta0):
    if not K.contains(theta0):
        raise ValueError(f"theta0: expected a point of the projection set {K!r}, got {np.asarray(theta0).tolist()}; "
                         "start the estimate inside the set")

