"""Strictly proper stable LTI filters ``F(p)`` and their exact start-up.

The regressions of Propositions 1 and 2 need ``F[v]`` and ``p F[v]`` for the
filter ``F(p) = lam / (p + lam)`` of eq. (f) or, by remark P8, any strictly
proper stable LTI filter. With a state-space realisation ``(A, B, C)``,
``z' = A z + B v``:

* ``F[v]  = C z`` (low-pass), started at ``z(0) = 0`` (not at a steady state: the identity needs it);
* ``pF[v] = C (A z + B v)`` (needs no derivative of ``v`` since ``F`` is
  strictly proper), started at the DC steady state ``z(0) = -A^{-1} B v(0)``.

With these starts ``pF[S] = F[dS/dt]`` holds from t = 0, so ``Y = Omega^T G``
is exact from the first instant (remark P6 is the first-order case).
"""

from __future__ import annotations

import numpy as np

from ._validation import finite_array, positive_scalar

__all__ = ["LTIFilter", "first_order", "as_filter"]


class LTIFilter:
    """Strictly proper, stable, single-input single-output LTI filter (remark P8).

    Stored in controllable canonical form ``(A, B, C)`` of order ``r``.

    Parameters
    ----------
    num, den : array_like
        Numerator and denominator coefficients in descending powers of ``p``.
        ``len(num) < len(den)`` (strictly proper) and ``den`` Hurwitz.

    Examples
    --------
    >>> F = LTIFilter([10.0], [1.0, 10.0])   # eq. (f) with lam = 10
    >>> F.order, F.dc_gain
    (1, 1.0)
    """

    def __init__(self, num, den):
        num = np.trim_zeros(np.atleast_1d(finite_array("num", num)).astype(float), "f")
        den = np.trim_zeros(np.atleast_1d(finite_array("den", den)).astype(float), "f")
        if num.ndim != 1 or den.ndim != 1:
            raise ValueError("num, den: expected 1-D coefficient arrays")
        if den.size < 2:
            raise ValueError(f"den: expected degree >= 1, got coefficients {den.tolist()}")
        if num.size == 0:
            raise ValueError("num: expected a non-zero numerator, got all zeros")
        if num.size >= den.size:
            raise ValueError(
                f"num, den: expected a strictly proper filter (deg num < deg den), "
                f"got deg num = {num.size - 1}, deg den = {den.size - 1}"
            )
        roots = np.roots(den)
        if np.any(roots.real >= 0.0):
            raise ValueError(f"den: expected a stable (Hurwitz) denominator, got poles {np.round(roots, 6).tolist()}")
        num = num / den[0]
        den = den / den[0]
        r = den.size - 1
        A = np.zeros((r, r))
        A[:-1, 1:] = np.eye(r - 1)
        A[-1, :] = -den[:0:-1]
        B = np.zeros(r)
        B[-1] = 1.0
        C = np.zeros(r)
        C[: num.size] = num[::-1]
        self.num, self.den = num, den
        self.A, self.B, self.C = A, B, C
        self.order = r
        self._hp_start = -np.linalg.solve(A, B)
        self.dc_gain = float(C @ self._hp_start)

    @classmethod
    def from_control(cls, tf):
        """Build from a python-control ``TransferFunction`` (SISO, continuous time)."""
        num = np.atleast_1d(np.squeeze(np.asarray(tf.num[0][0], dtype=float)))
        den = np.atleast_1d(np.squeeze(np.asarray(tf.den[0][0], dtype=float)))
        if getattr(tf, "dt", 0) not in (0, None):
            raise ValueError(f"filter: expected a continuous-time transfer function, got dt = {tf.dt}")
        if getattr(tf, "ninputs", 1) != 1 or getattr(tf, "noutputs", 1) != 1:
            raise ValueError("filter: expected a SISO transfer function")
        return cls(num, den)

    def initial_state(self, v0, highpass: bool) -> np.ndarray:
        """Start-up state for channels with initial input ``v0`` (shape (k,)).

        Returns an array of shape (r, k): zero for low-pass channels, the DC
        steady state ``-A^{-1} B v0`` for high-pass channels.
        """
        v0 = np.atleast_1d(np.asarray(v0, dtype=float))
        if highpass:
            return np.outer(self._hp_start, v0)
        return np.zeros((self.order, v0.size))

    def discretize(self, h: float):
        """Exact zero-order-hold discretisation: ``z+ = Ad z + Bd v`` for ``v`` held over ``h``."""
        h = positive_scalar("h", h)
        r = self.order
        M = np.zeros((r + 1, r + 1))
        M[:r, :r] = self.A * h
        M[:r, r] = self.B * h
        import scipy.linalg   # here: importing it costs ~0.2 s that a closed-loop run does not need (issue 11)

        E = scipy.linalg.expm(M)
        return E[:r, :r].copy(), E[:r, r].copy()

    def __repr__(self) -> str:
        return f"LTIFilter(num={self.num.tolist()}, den={self.den.tolist()})"


def first_order(lam: float) -> LTIFilter:
    """The filter ``F(p) = lam / (p + lam)`` of eq. (f)."""
    lam = positive_scalar("lam", lam)
    return LTIFilter([lam], [1.0, lam])


def as_filter(filter) -> LTIFilter:
    """Coerce ``filter`` into an :class:`LTIFilter`.

    Accepts an ``LTIFilter``, a positive ``lam`` (eq. (f)), a ``(num, den)``
    pair, or a python-control ``TransferFunction``.
    """
    if isinstance(filter, LTIFilter):
        return filter
    if isinstance(filter, (int, float, np.floating, np.integer)) and not isinstance(filter, bool):
        return first_order(filter)
    try:
        import control  # optional dependency
    except ImportError:
        control = None
    if control is not None and isinstance(filter, control.TransferFunction):
        return LTIFilter.from_control(filter)
    if isinstance(filter, (tuple, list)) and len(filter) == 2:
        return LTIFilter(filter[0], filter[1])
    raise TypeError(
        "filter: expected lam > 0, a (num, den) pair, an LTIFilter or a control.TransferFunction, "
        f"got {type(filter).__name__}"
    )
