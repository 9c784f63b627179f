"""Regressions ``Y = Omega^T G(theta)`` obtained by filtering.

* :class:`PBEP` -- the power-balance equation parameterisation of
  Proposition 1, eq. (dynext): ``Y = F[b_s - b_d] - pF[b_S]``,
  ``Omega = col(-F[phi_s], pF[phi_S], F[phi_d])`` (scalar ``Y``).
* :class:`StandardLRE` -- the standard linear regression of Proposition 2,
  eqs. (linparsys), (dynexts), (The): ``Y = pF[x] - F[b_f + B_g u_p]``,
  ``Omega^T = F[w_f + w_g]``, ``Theta = C(theta)`` (vector ``Y``).

Both are a bank of identical filters applied to a vector of *low-pass*
inputs (filtered by ``F``) and of *high-pass* inputs (filtered by ``pF``),
followed by a fixed assembly into ``(Y, Omega)``; they share that machinery
in :class:`FilteredRegression`. ``Omega`` is always returned as a
``(p, m)`` matrix, ``m`` the length of ``Y`` (``m = 1`` for the PBEP).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ._validation import as_vector, call_checked, reject_unknown
from .filters import LTIFilter, as_filter
from .model import PowerBalance

__all__ = ["FilteredRegression", "PBEP", "SampledRegression", "StandardLRE"]


class FilteredRegression:
    """Common machinery: filter-bank state, exact start-up, assembly of ``(Y, Omega)``.

    Subclasses define :meth:`inputs` (the low-pass and high-pass input
    vectors at a point) and :meth:`assemble` (how ``F[low]`` and ``pF[high]``
    form ``Y`` and ``Omega``). The filter state is an ``(r, n_low + n_high)``
    array stored flat; low-pass channels start at zero and high-pass channels
    at the DC steady state of their input, so the regression identity holds
    from t = 0 (see :mod:`powerbalance.filters`).
    """

    filter: LTIFilter
    n_low: int
    n_high: int
    p: int
    m: int

    def inputs(self, x, u_p, y_p):  # pragma: no cover - abstract
        raise NotImplementedError

    def assemble(self, F_low, pF_high):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def n_states(self) -> int:
        """Length of the flat filter state."""
        return self.filter.order * (self.n_low + self.n_high)

    def initial_state(self, x0, u_p0, y_p0) -> np.ndarray:
        """Filter state at t = 0 that makes ``Y = Omega^T G`` exact from the start."""
        low, high = self.inputs(x0, u_p0, y_p0)
        Z = np.hstack([self.filter.initial_state(low, highpass=False),
                       self.filter.initial_state(high, highpass=True)])
        return Z.ravel()

    def evaluate(self, z, x, u_p, y_p):
        """Filter-state derivative and the regression signals at one instant.

        Returns
        -------
        dz : ndarray (n_states,)
        Y : ndarray (m,)
        Omega : ndarray (p, m)
        """
        A, B, C = self.filter.A, self.filter.B, self.filter.C
        Z = z.reshape(self.filter.order, self.n_low + self.n_high)
        low, high = self.inputs(x, u_p, y_p)
        v = np.concatenate([low, high])
        dZ = A @ Z + np.outer(B, v)
        F_low = C @ Z[:, : self.n_low]
        pF_high = C @ dZ[:, self.n_low:]
        Y, Omega = self.assemble(F_low, pF_high)
        return dZ.ravel(), Y, Omega

    def signals(self, z, x, u_p, y_p):
        """``(Y, Omega)`` at one instant (see :meth:`evaluate`)."""
        _, Y, Omega = self.evaluate(z, x, u_p, y_p)
        return Y, Omega

    def sampled(self) -> "SampledRegression":
        """An online, sample-by-sample version of this regression (see :class:`SampledRegression`)."""
        return SampledRegression(self)

    def from_data(self, t, x, u_p, y_p=None):
        """Regression signals from sampled records (a rig's logs).

        A loop over :meth:`SampledRegression.step`: the filters are advanced
        exactly for inputs that are piecewise linear between samples
        (first-order hold), so for smooth signals the result approaches the
        continuous-time regression as the sampling gets finer.

        Parameters
        ----------
        t : array_like (N,)       strictly increasing sample times
        x : array_like (N, n)     states
        u_p : array_like (N, n_p) ports
        y_p : array_like (N, n_p), optional   outputs (zeros if omitted)

        Returns
        -------
        Y : ndarray (N, m)
        Omega : ndarray (N, p, m)
        """
        t = np.asarray(t, dtype=float)
        x = np.asarray(x, dtype=float)
        u_p = np.asarray(u_p, dtype=float)
        N = t.shape[0]
        if t.ndim != 1 or N < 2 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"t: expected a strictly increasing finite vector of >= 2 samples, got shape {t.shape}")
        y_p = np.zeros_like(u_p) if y_p is None else np.asarray(y_p, dtype=float)
        for name, arr in (("x", x), ("u_p", u_p), ("y_p", y_p)):
            if arr.ndim != 2 or arr.shape[0] != N or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected a finite array with {N} rows, got shape {arr.shape}")
        online = self.sampled()
        Ys = np.empty((N, self.m))
        Oms = np.empty((N, self.p, self.m))
        Ys[0], Oms[0] = online.start(x[0], u_p[0], y_p[0])
        for k in range(1, N):
            Ys[k], Oms[k] = online.step(t[k] - t[k - 1], x[k], u_p[k], y_p[k])
        return Ys, Oms


class SampledRegression:
    """Sample-by-sample regression filter for sampled-data loops.

    Holds the filter-bank state of a :class:`FilteredRegression` and advances
    it exactly between samples for inputs that vary linearly over the
    interval (first-order hold); call :meth:`start` with the first sample,
    then :meth:`step` with each new one. Pairs with an estimator's
    ``update(y, omega, dt)``.

    Examples
    --------
    >>> online = regression.sampled()                      # doctest: +SKIP
    >>> Y, Om = online.start(x0, u_p0, y_p0)               # doctest: +SKIP
    >>> Y, Om = online.step(dt, x, u_p, y_p)               # doctest: +SKIP
    """

    def __init__(self, regression: FilteredRegression):
        self.regression = regression
        self._z = None
        self._v = None
        self._cache = {}

    def _inputs(self, x, u_p, y_p):
        reg = self.regression
        return np.concatenate(reg.inputs(np.asarray(x, float), np.asarray(u_p, float), np.asarray(y_p, float)))

    def _signals(self, v):
        reg = self.regression
        F = reg.filter
        dz = F.A @ self._z + np.outer(F.B, v)
        return reg.assemble(F.C @ self._z[:, : reg.n_low], F.C @ dz[:, reg.n_low:])

    def start(self, x0, u_p0, y_p0):
        """Initialise at the first sample (exact start-up); return ``(Y, Omega)`` there."""
        reg = self.regression
        self._z = reg.initial_state(x0, u_p0, y_p0).reshape(reg.filter.order, -1)
        self._v = self._inputs(x0, u_p0, y_p0)
        return self._signals(self._v)

    def step(self, dt, x, u_p, y_p):
        """Advance by ``dt`` to the new sample; return ``(Y, Omega)`` there."""
        if self._z is None:
            raise RuntimeError("step: call start(x0, u_p0, y_p0) with the first sample before step")
        if not dt > 0.0:
            raise ValueError(f"dt: expected a step length > 0, got {dt!r}")
        key = round(float(dt), 15)
        if key not in self._cache:
            self._cache[key] = _foh_matrices(self.regression.filter.A, self.regression.filter.B, float(dt))
        Ad, B0, B1 = self._cache[key]
        v = self._inputs(x, u_p, y_p)
        if not np.all(np.isfinite(v)):
            raise ValueError("x, u_p, y_p: expected finite samples, got NaN or inf in the filter inputs")
        self._z = Ad @ self._z + np.outer(B0, self._v) + np.outer(B1, v)
        self._v = v
        return self._signals(v)


def _foh_matrices(A, B, h):
    """Exact first-order-hold step ``z+ = Ad z + B0 v_k + B1 v_{k+1}``."""
    import scipy.linalg

    r = A.shape[0]
    M = np.zeros((r + 2, r + 2))
    M[:r, :r] = A * h
    M[:r, r] = B * h
    M[r, r + 1] = 1.0
    E = scipy.linalg.expm(M)
    Ad = E[:r, :r]
    G1 = E[:r, r]        # int_0^h e^{A s} ds B / h * h
    G2 = E[:r, r + 1]    # int_0^h e^{A (h - s)} (s / h) ds B
    return Ad, G1 - G2, G2


class PBEP(FilteredRegression):
    """Power-balance equation parameterisation, Proposition 1, eq. (dynext).

    ``Y = F[b_s - b_d] - pF[b_S]`` and
    ``Omega = col(-F[phi_s], pF[phi_S], F[phi_d])`` so that
    ``Y = Omega^T G(theta)`` (eq. (lre)). The state-space realisation is that
    of remark P6 for the first-order filter, any strictly proper stable LTI
    filter otherwise (remark P8).

    Parameters
    ----------
    power_balance : PowerBalance
    filter : float, (num, den), LTIFilter or control.TransferFunction
        ``lam`` gives ``F(p) = lam / (p + lam)`` (eq. (f)).
    """

    def __init__(self, power_balance: PowerBalance, filter, **kwargs):
        reject_unknown("PBEP", kwargs)
        if not isinstance(power_balance, PowerBalance):
            raise TypeError(f"power_balance: expected a PowerBalance, got {type(power_balance).__name__}")
        self.power_balance = pb = power_balance
        self.filter = as_filter(filter)
        self.p, self.m = pb.p, 1
        low_terms = [t for t in pb.terms if not t.highpass]
        high_terms = [t for t in pb.terms if t.highpass]
        self.n_low = sum(t.size for t in low_terms) + 1
        self.n_high = sum(t.size for t in high_terms) + 1
        self._low_index = np.concatenate([np.arange(pb.slices[t.name].start, pb.slices[t.name].stop)
                                          for t in low_terms] or [np.zeros(0, int)]).astype(int)
        self._high_index = np.concatenate([np.arange(pb.slices[t.name].start, pb.slices[t.name].stop)
                                           for t in high_terms] or [np.zeros(0, int)]).astype(int)

    def G(self, theta) -> np.ndarray:
        """The map ``G(theta)`` of the regression (eq. (calg))."""
        return self.power_balance.G(theta)

    def inputs(self, x, u_p, y_p):
        pb = self.power_balance
        return pb.lowpass_inputs(x, u_p, y_p), pb.highpass_inputs(x)

    def assemble(self, F_low, pF_high):
        Omega = np.empty((self.p, 1))
        Omega[self._low_index, 0] = F_low[:-1]
        Omega[self._high_index, 0] = pF_high[:-1]
        Y = np.array([F_low[-1] - pF_high[-1]])
        return Y, Omega


class StandardLRE(FilteredRegression):
    """Standard linear regression of Proposition 2 (assumption A6).

    With ``f = w_f(x) C(theta) + b_f(x)`` and
    ``g_ij = phi_g_ij(x)^T C(theta) + b_g_ij(x)`` (eq. (linparsys)), the
    signals ``Y = pF[x] - F[b_f + B_g u_p]`` and ``Omega^T = F[w_f + w_g]``
    (eq. (dynexts), with ``w_g`` of eq. (inpmat)) satisfy ``Y = Omega^T Theta``
    with ``Theta = C(theta)`` (eqs. (The), (lres)).

    Parameters
    ----------
    w_f : callable ``x -> (n, n_w)``
    b_f : callable ``x -> (n,)`` or None (zero)
    phi_g : callable ``x -> (n, n_p, n_w)`` or None
        ``phi_g(x)[i, j]`` is the vector ``phi_{g_ij}(x)`` of eq. (linparg).
    B_g : callable ``x -> (n, n_p)`` or None (zero), eq. (inpmat)
    C : callable ``theta -> (n_w,)``, the overparameterisation ``Theta = C(theta)``
    n, n_p, n_w, q : int
    filter : float, (num, den), LTIFilter or control.TransferFunction
    theta : array_like (q,), optional, probe value for shape checks
    """

    def __init__(self, *, w_f: Callable, C: Callable, n: int, n_p: int, n_w: int, q: int, filter,
                 b_f=None, phi_g=None, B_g=None, theta=None, **kwargs):
        reject_unknown("StandardLRE", kwargs)
        self.n, self.n_p, self.n_w, self.q = int(n), int(n_p), int(n_w), int(q)
        self.filter = as_filter(filter)
        x0 = np.zeros(self.n)
        th = np.ones(self.q) if theta is None else as_vector("theta", theta, self.q)
        call_checked("w_f", w_f, (x0,), (self.n, self.n_w))
        call_checked("C", C, (th,), (self.n_w,))
        if b_f is not None:
            call_checked("b_f", b_f, (x0,), (self.n,))
        if phi_g is not None:
            call_checked("phi_g", phi_g, (x0,), (self.n, self.n_p, self.n_w))
        if B_g is not None:
            call_checked("B_g", B_g, (x0,), (self.n, self.n_p))
        if self.n_w < self.q:
            raise ValueError(f"n_w: A6 needs n_w >= q = {self.q}, got {self.n_w}")
        self.w_f, self.b_f, self.phi_g, self.B_g, self.C = w_f, b_f, phi_g, B_g, C
        self.p, self.m = self.n_w, self.n
        self.n_low = self.n * self.n_w + self.n
        self.n_high = self.n

    def G(self, theta) -> np.ndarray:
        """The overparameterised vector ``Theta = C(theta)`` (eq. (The))."""
        return np.asarray(self.C(theta), dtype=float)

    def inputs(self, x, u_p, y_p):
        W = np.array(self.w_f(x), dtype=float)
        b = np.zeros(self.n) if self.b_f is None else np.array(self.b_f(x), dtype=float)
        if self.phi_g is not None:
            W += np.einsum("ijk,j->ik", np.asarray(self.phi_g(x), dtype=float), u_p)
        if self.B_g is not None:
            b += np.asarray(self.B_g(x), dtype=float) @ u_p
        return np.concatenate([W.ravel(), b]), np.asarray(x, dtype=float)

    def assemble(self, F_low, pF_high):
        nW = self.n * self.n_w
        Omega = F_low[:nW].reshape(self.n, self.n_w).T.copy()
        Y = pF_high - F_low[nW:]
        return Y, Omega
