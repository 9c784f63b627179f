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

Recorded data go through :meth:`FilteredRegression.from_data`: the inputs
are evaluated row by row, all channels are filtered at once by the compiled
:func:`powerbalance.filterbank.filter_bank` (exact for first-order-hold
inputs, irregular stamps included) and ``(Y, Omega)`` is assembled for all
rows by :meth:`FilteredRegression.assemble_many`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ._validation import as_vector, call_checked, integer_arg, real_array, reject_unknown
from .filters import LTIFilter, as_filter
from .model import PowerBalance

__all__ = ["FilteredRegression", "PBEP", "SampledRegression", "StandardLRE"]


class FilteredRegression:
    """Common machinery: filter-bank state, exact start-up, assembly of ``(Y, Omega)``.

    Subclasses define :meth:`inputs` (the low-pass and high-pass input
    vectors at a point), :meth:`assemble` (how ``F[low]`` and ``pF[high]``
    form ``Y`` and ``Omega``) and, optionally, its batched form
    :meth:`assemble_many`, and expose the state and port dimensions ``n`` and
    ``n_p``. The filter state is an ``(r, n_low + n_high)`` array stored flat;
    low-pass channels start at zero and high-pass channels at the DC steady
    state of their input, so the regression identity holds from t = 0 (see
    :mod:`powerbalance.filters`).
    """

    filter: LTIFilter
    n: int
    n_p: int
    n_low: int
    n_high: int
    p: int
    m: int

    def inputs(self, x, u_p, y_p):  # pragma: no cover - abstract
        raise NotImplementedError

    def assemble(self, F_low, pF_high):  # pragma: no cover - abstract
        raise NotImplementedError

    def assemble_many(self, F_low, pF_high):
        """:meth:`assemble` for many instants at once.

        Parameters
        ----------
        F_low : ndarray (N, n_low)
        pF_high : ndarray (N, n_high)

        Returns
        -------
        Y : ndarray (N, m)
        Omega : ndarray (N, p, m)

        The default loops over :meth:`assemble`; :class:`PBEP` and
        :class:`StandardLRE` override it with vectorised versions.
        """
        N = F_low.shape[0]
        Y = np.empty((N, self.m))
        Omega = np.empty((N, self.p, self.m))
        for k in range(N):
            Y[k], Omega[k] = self.assemble(F_low[k], pF_high[k])
        return Y, Omega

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

    def _reads_outputs(self) -> bool:
        """Whether the filter inputs change with ``y_p`` (probed once at x = 1, u_p = 1, y_p = 0 and 1)."""
        if not hasattr(self, "_reads_y"):
            try:
                x, u = np.ones(self.n), np.ones(self.n_p)
                a = np.concatenate(self.inputs(x, u, np.zeros(self.n_p)))
                b = np.concatenate(self.inputs(x, u, np.ones(self.n_p)))
                self._reads_y = bool(np.any(np.abs(a - b) > 1e-14 * (1.0 + np.abs(a))))
            except Exception:        # the maps fail at the probe point: cannot tell, keep the documented default
                self._reads_y = False
        return self._reads_y

    def inputs_many(self, x, u_p, y_p):
        """Filter inputs at N rows at once ``(V_low (N, n_low), V_high (N, n_high))``, or None to loop over rows.

        The default is None; :class:`PBEP` broadcasts the user's maps when they
        allow it (:meth:`powerbalance.model.PowerBalance.inputs_many`).
        """
        return None

    def sampled(self) -> "SampledRegression":
        """An online, sample-by-sample version of this regression (see :class:`SampledRegression`)."""
        return SampledRegression(self)

    def from_data(self, t, x, u_p, y_p=None):
        """Regression signals ``(Y, Omega)`` of ``Y = Omega^T G(theta)`` from sampled records (a rig's logs).

        The filter inputs are evaluated at every row (:meth:`inputs`, i.e. the
        user's maps), all channels are filtered at once by
        :func:`powerbalance.filterbank.filter_bank` -- ``F`` for the low-pass
        channels, ``pF`` for the high-pass ones (Proposition 1, eq. (dynext);
        realisation of remark P6, any strictly proper stable filter by remark
        P8) -- and ``(Y, Omega)`` is assembled for all rows by
        :meth:`assemble_many`. The filters are advanced exactly for inputs
        that are linear between samples (first-order hold), with one exact
        step per interval when the stamps are irregular; the result equals the
        loop over :meth:`SampledRegression.step` (to rounding) and, for smooth
        signals, approaches the continuous-time regression as the sampling
        gets finer (the error is that of the first-order hold, O(h^2) in the
        step ``h``). The exact start-up makes ``Y = Omega^T G`` hold at the
        first row.

        Parameters
        ----------
        t : array_like (N,)
            Strictly increasing finite sample times, ``N >= 2``.
        x : array_like (N, n)
            States (1-D accepted when ``n = 1``).
        u_p : array_like (N, n_p)
            Ports (1-D accepted when ``n_p = 1``).
        y_p : array_like (N, n_p), optional
            Port outputs (zeros if omitted; 1-D accepted when ``n_p = 1``).

        Returns
        -------
        Y : ndarray (N, m)
        Omega : ndarray (N, p, m)

        Raises
        ------
        ValueError
            If ``t`` is not strictly increasing and finite, or an array has
            the wrong number of rows or columns or non-finite entries; the
            message names the argument and the first offending row.
        """
        from .filterbank import check_times, filter_bank   # here: filterbank imports scipy.linalg (~0.2 s, issue 11)

        t = check_times("t", t)
        N = t.shape[0]
        x = _columns("x", x, N, self.n, "n", "states")
        u_p = _columns("u_p", u_p, N, self.n_p, "n_p", "ports")
        if y_p is None and self._reads_outputs():
            raise ValueError("y_p: the regression's maps read the port outputs y_p (e.g. the supply s = u_p^T y_p), "
                             "so y_p cannot default to zeros; pass the measured y_p (N, n_p)")
        y_p = np.zeros((N, self.n_p)) if y_p is None else _columns("y_p", y_p, N, self.n_p, "n_p", "ports")
        nl, nh = self.n_low, self.n_high
        many = self.inputs_many(x, u_p, y_p)
        if many is not None:
            V = np.hstack(many)
        else:
            V = np.empty((N, nl + nh))
            inputs = self.inputs
            for k in range(N):
                low, high = inputs(x[k], u_p[k], y_p[k])
                V[k, :nl] = low
                V[k, nl:] = high
        bad = ~np.isfinite(V)
        if bad.any():
            k = int(np.flatnonzero(bad.any(axis=1))[0])
            raise ValueError(f"x, u_p, y_p: the filter inputs evaluated at row {k} are not finite (NaN or inf) "
                             f"although the data are; check the model's maps at that sample")
        highpass = np.zeros(nl + nh, dtype=bool)
        highpass[nl:] = True
        out = filter_bank(self.filter, t, V, highpass)
        return self.assemble_many(out[:, :nl], out[:, nl:])


def _columns(name: str, value, N: int, count: int, symbol: str, what: str) -> np.ndarray:
    """``value`` as a finite C-contiguous (N, count) array; 1-D accepted when ``count == 1``."""
    from .filterbank import check_rows

    arr = check_rows(name, value, N)
    if arr.ndim == 1:
        if count != 1:
            raise ValueError(f"{name}: expected {count} columns ({symbol} = {count} {what}), "
                             f"got a 1-D array of shape {arr.shape}")
        return arr.reshape(N, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an array of shape ({N}, {count}), got shape {arr.shape}")
    if arr.shape[1] != count:
        raise ValueError(f"{name}: expected {count} column{'s' if count != 1 else ''} "
                         f"({symbol} = {count} {what}), got {arr.shape[1]}")
    return arr


def _size_checked(name: str, value, count: int, symbol: str, what: str) -> np.ndarray:
    """One sample of ``x``/``u_p``/``y_p`` as a float vector of ``count`` values (finiteness checked by the caller)."""
    arr = real_array(name, value)
    if arr.size != count:
        raise ValueError(f"{name}: expected {count} value{'s' if count != 1 else ''} ({symbol} = {count} {what}), "
                         f"got {arr.size} (shape {arr.shape})")
    return arr if arr.shape == (count,) else arr.reshape(count)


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

    def _inputs(self, x, u_p, y_p, suffix=""):
        reg = self.regression
        x = _size_checked("x" + suffix, x, reg.n, "n", "states")
        u_p = _size_checked("u_p" + suffix, u_p, reg.n_p, "n_p", "ports")
        y_p = _size_checked("y_p" + suffix, y_p, reg.n_p, "n_p", "ports")
        v = np.concatenate(reg.inputs(x, u_p, y_p))
        if not np.isfinite(v).all():      # slow path only on error: say which sample is not finite
            for name, arr in (("x", x), ("u_p", u_p), ("y_p", y_p)):
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name}{suffix}: expected finite values, got {arr.tolist()!r} "
                                     "(contains NaN or inf)")
            raise ValueError(f"x{suffix}, u_p{suffix}, y_p{suffix}: expected finite samples, "
                             "got NaN or inf in the filter inputs")
        return v

    def _signals(self, v):
        reg = self.regression
        F = reg.filter
        dz = F.A @ self._z + np.outer(F.B, v)
        return reg.assemble(F.C @ self._z[:, : reg.n_low], F.C @ dz[:, reg.n_low:])

    def start(self, x0, u_p0, y_p0):
        """Initialise at the first sample (exact start-up); return ``(Y, Omega)`` there.

        Raises ``ValueError`` naming ``x0``, ``u_p0`` or ``y_p0`` if a sample
        has the wrong size or is not finite; the state is then left unchanged.
        """
        reg = self.regression
        for name, arr in (("x0", x0), ("u_p0", u_p0), ("y_p0", y_p0)):
            arr = real_array(name, arr)
            if not np.isfinite(arr).all():
                raise ValueError(f"{name}: expected finite values, got {arr.tolist()!r} (contains NaN or inf)")
        v = self._inputs(x0, u_p0, y_p0, suffix="0")
        F = reg.filter
        z = np.hstack([F.initial_state(v[: reg.n_low], highpass=False),
                       F.initial_state(v[reg.n_low:], highpass=True)])
        self._z, self._v = z, v
        return self._signals(v)

    def step(self, dt, x, u_p, y_p):
        """Advance by ``dt`` to the new sample; return ``(Y, Omega)`` there.

        Raises ``ValueError`` if ``dt`` is not a finite number > 0 (``dt = inf``
        would turn every later step into NaN), or a sample has the wrong size
        or gives non-finite filter inputs; the state is then left unchanged.
        """
        if self._z is None:
            raise RuntimeError("step: call start(x0, u_p0, y_p0) with the first sample before step")
        if isinstance(dt, (str, bytes, bool, np.bool_)):
            raise TypeError(f"dt: expected a positive float, got {type(dt).__name__} {dt!r}")
        try:
            h = float(np.asarray(dt, dtype=float).reshape(()))
        except (TypeError, ValueError) as exc:
            raise TypeError(f"dt: expected a positive float, got {type(dt).__name__}") from exc
        if not (h > 0.0 and h < np.inf):
            raise ValueError(f"dt: expected a finite step length > 0, got {h!r}")
        for name, arr in (("x", x), ("u_p", u_p), ("y_p", y_p)):       # as start() does
            if not np.all(np.isfinite(real_array(name, arr))):
                raise ValueError(f"{name}: expected finite values, got {np.asarray(arr).tolist()!r} (NaN or inf)")
        v = self._inputs(x, u_p, y_p)
        key = round(h, 15)
        mats = self._cache.get(key)
        if mats is None:
            if len(self._cache) >= _STEP_CACHE:      # jittered stamps: every dt its own (a bounded memo, oldest out)
                del self._cache[next(iter(self._cache))]
            mats = self._cache[key] = _foh_matrices(self.regression.filter.A, self.regression.filter.B, h)
        Ad, B0, B1 = mats
        self._z = Ad @ self._z + np.outer(B0, self._v) + np.outer(B1, v)
        self._v = v
        return self._signals(v)


#: step lengths whose exact hold matrices a SampledRegression keeps (a fixed rate needs one; jitter: the latest)
_STEP_CACHE = 64


def _foh_matrices(A, B, h):
    """Exact first-order-hold step ``z+ = Ad z + B0 v_k + B1 v_{k+1}`` (see :func:`powerbalance.filterbank.foh_matrices`)."""
    from .filterbank import foh_matrices

    return foh_matrices(A, B, h)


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

    @property
    def n(self) -> int:
        """State dimension (``power_balance.n``): the columns of ``x`` in :meth:`from_data`."""
        return self.power_balance.n

    @property
    def n_p(self) -> int:
        """Port dimension (``power_balance.n_p``): the columns of ``u_p`` and ``y_p``."""
        return self.power_balance.n_p

    def G(self, theta) -> np.ndarray:
        """The map ``G(theta)`` of the regression (eq. (calg))."""
        return self.power_balance.G(theta)

    def inputs(self, x, u_p, y_p):
        pb = self.power_balance
        return pb.lowpass_inputs(x, u_p, y_p), pb.highpass_inputs(x)

    def inputs_many(self, x, u_p, y_p):
        return self.power_balance.inputs_many(x, u_p, y_p)

    def assemble(self, F_low, pF_high):
        Omega = np.empty((self.p, 1))
        Omega[self._low_index, 0] = F_low[:-1]
        Omega[self._high_index, 0] = pF_high[:-1]
        Y = np.array([F_low[-1] - pF_high[-1]])
        return Y, Omega

    def assemble_many(self, F_low, pF_high):
        """:meth:`assemble` for N instants: ``Y (N, 1)``, ``Omega (N, p, 1)`` of eq. (dynext), vectorised."""
        F_low = np.asarray(F_low, dtype=float)
        pF_high = np.asarray(pF_high, dtype=float)
        N = F_low.shape[0]
        Omega = np.empty((N, self.p, 1))
        Omega[:, self._low_index, 0] = F_low[:, :-1]
        Omega[:, self._high_index, 0] = pF_high[:, :-1]
        Y = (F_low[:, -1] - pF_high[:, -1]).reshape(N, 1)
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
        self.n, self.n_p = integer_arg("n", n, 1), integer_arg("n_p", n_p, 1)
        self.n_w, self.q = integer_arg("n_w", n_w, 1), integer_arg("q", q, 1)
        self.filter = as_filter(filter)
        x0 = np.zeros(self.n)
        th = np.ones(self.q) if theta is None else as_vector("theta", theta, self.q)
        call_checked("w_f", w_f, (x0,), (self.n, self.n_w), finite=False)
        call_checked("C", C, (th,), (self.n_w,), finite=False)
        if b_f is not None:
            call_checked("b_f", b_f, (x0,), (self.n,), finite=False)
        if phi_g is not None:
            call_checked("phi_g", phi_g, (x0,), (self.n, self.n_p, self.n_w), finite=False)
        if B_g is not None:
            call_checked("B_g", B_g, (x0,), (self.n, self.n_p), finite=False)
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

    def assemble_many(self, F_low, pF_high):
        """:meth:`assemble` for N instants: ``Y (N, n)``, ``Omega (N, n_w, n)`` of eq. (dynexts), vectorised."""
        F_low = np.asarray(F_low, dtype=float)
        pF_high = np.asarray(pF_high, dtype=float)
        N = F_low.shape[0]
        nW = self.n * self.n_w
        Omega = np.ascontiguousarray(F_low[:, :nW].reshape(N, self.n, self.n_w).transpose(0, 2, 1))
        Y = pF_high - F_low[:, nW:]
        return Y, Omega
