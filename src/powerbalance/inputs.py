"""Open-loop inputs for identification experiments: ``u = u(t)`` in place of the controller.

:func:`powerbalance.simulate` closes the loop of Proposition 3 with a
certainty-equivalent controller ``u = beta(x, theta_hat, t)``. To run an
identification experiment instead, pass an :class:`OpenLoop` where the
controller goes: the plant is driven by a prescribed signal, the regression
filters and the estimator run as in closed loop (so the online estimate can
be watched during the experiment), and the input ignores both the state and
the estimate::

    exp = pb.multisine(20.0, band=(0.05, 2.0), amplitude=1.0)     # Schroeder-phase multisine
    res = pb.simulate(plant, reg, est, exp, theta=theta, x0=x0, t_final=20.0)
    log = exp.sample(t)                                            # (N, m) table for a log

Both :class:`OpenLoop` and
:class:`~powerbalance.control.CertaintyEquivalentController` are
:class:`~powerbalance.control.AbstractInput`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ._validation import finite_array, positive_scalar, real_array, reject_unknown, time_first
from .control import AbstractInput

__all__ = ["OpenLoop", "Multisine", "multisine"]

_MAX_HARMONIC = 2 ** 20   # highest harmonic of the record a multisine may use (peak search grid ~16x that)
_PEAK_OVERSAMPLING = 16   # samples per period of the highest harmonic on the peak-search grid


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def _is_pandas(obj) -> bool:
    return type(obj).__module__.split(".")[0] == "pandas" and hasattr(obj, "index") and hasattr(obj, "to_numpy")


class OpenLoop(AbstractInput):
    """A prescribed plant input ``u(t)``: the open-loop experiment of an identification run.

    Passed to :func:`powerbalance.simulate` in place of the certainty-equivalent
    controller; the estimator still runs on the regression, the input ignores its
    estimate and the plant state.

    Parameters
    ----------
    u : callable, pair ``(t_samples, u_samples)``, or pandas Series / DataFrame
        * a callable ``u(t) -> (m,)`` (a scalar when ``m = 1``);
        * a table: ``t_samples`` (N,) finite, strictly increasing times (s) and
          ``u_samples`` (N,) or (N, m), linearly interpolated between the
          samples (the non-causal first-order, or triangle, hold
          ``u(t) = u_k + (t - t_k) (u_{k+1} - u_k) / (t_{k+1} - t_k)`` on
          ``[t_k, t_{k+1}]``). The table is not extrapolated: it must cover
          the simulation, ``t_samples[0] <= 0`` and ``t_final <= t_samples[-1]``
          (checked by :func:`~powerbalance.simulate`);
        * a pandas ``Series`` (m = 1) or ``DataFrame`` (one column per control)
          indexed by time in seconds (numeric or timedelta index), treated as the table.
    m : int, optional
        Number of controls; inferred from ``u`` when omitted, checked against it when given.
    vectorized : bool
        A callable ``u`` also accepts an array of N times and returns (N, m)
        (or (N,) when ``m = 1``); :meth:`sample` then calls it once.

    Attributes
    ----------
    m : int
    t_range : tuple (t_first, t_last) or None
        Span of the table (None for a callable).

    Raises
    ------
    ValueError
        Non-finite or non-increasing time stamps, non-finite samples, samples
        whose shape does not match the stamps or ``m``, a callable returning
        the wrong shape or non-finite values at ``t = 0``.
    TypeError
        ``u`` of none of the accepted kinds.

    Notes
    -----
    The recorded ``theta_used`` of a run is the estimator output itself and
    ``x_star`` is None (an experiment has no set point).
    """

    def __init__(self, u, *, m=None, vectorized: bool = False, **kwargs):
        reject_unknown("OpenLoop", kwargs)
        m = None if m is None else _positive_int("m", m)
        self._u, self._vectorized = None, bool(vectorized)
        self._t = self._U = None
        self.t_range = None
        if _is_pandas(u):
            t, U, names = _from_pandas(u)
            self._set_table(t, U, m, names)
        elif callable(u):
            self._u = u
            self.m = _probe_callable(u, m)
        elif isinstance(u, (tuple, list)) and len(u) == 2:
            self._set_table(u[0], u[1], m, ("t_samples", "u_samples"))
        else:
            what = type(u).__name__ if not hasattr(u, "shape") else f"{type(u).__name__} of shape {np.shape(u)}"
            raise TypeError(f"u: expected a callable u(t) -> (m,), a pair (t_samples, u_samples) or a pandas "
                            f"Series/DataFrame indexed by time, got {what}")

    # --- table -----------------------------------------------------------------------------------------------
    def _set_table(self, t, U, m, names):
        tn, un = names
        t = finite_array(tn, t)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"{tn}: expected a vector of at least 2 time stamps, got shape {t.shape}")
        bad = np.flatnonzero(np.diff(t) <= 0.0)
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"{tn}: expected strictly increasing time stamps, got "
                             f"{tn}[{k + 1}] = {float(t[k + 1])!r} <= {tn}[{k}] = {float(t[k])!r}")
        U = real_array(un, U)
        N = t.size
        want = f"({N},) or ({N}, m)" if m is None else (f"({N},) or ({N}, 1)" if m == 1 else f"({N}, {m})")
        given = U.shape
        if U.ndim == 1:
            U = U.reshape(-1, 1)
            ok = U.shape[0] == N and (m is None or m == 1)
        else:
            ok = U.ndim == 2 and U.shape[0] == N and U.shape[1] >= 1 and (m is None or U.shape[1] == m)
        if not ok:
            raise ValueError(f"{un}: expected shape {want} (one row per time stamp"
                             f"{'' if m is None else f', m = {m}'}), got shape {given}")
        bad = np.argwhere(~np.isfinite(U))
        if bad.size:
            k, j = (int(i) for i in bad[0])
            raise ValueError(f"{un}: expected finite values, got {float(U[k, j])!r} at row {k} "
                             f"(t = {float(t[k])!r}), column {j}")
        self._t, self._U = t.copy(), U.copy()
        self.m = U.shape[1]
        self.t_range = (float(t[0]), float(t[-1]))
        self._tol = 1e-9 * max(1.0, float(t[-1] - t[0]))

    def _interp(self, t: np.ndarray) -> np.ndarray:
        """Linear interpolation of the table at times ``t`` (N,) -> (N, m)."""
        t0, t1 = self.t_range
        out = (t < t0 - self._tol) | (t > t1 + self._tol) | ~np.isfinite(t)
        if np.any(out):
            bad = t[out][0]
            raise ValueError(f"t: expected times within the OpenLoop table's range [{t0:g}, {t1:g}] (the table is "
                             f"not extrapolated), got t = {float(bad)!r}")
        ts, U = self._t, self._U
        tc = np.clip(t, t0, t1)
        i = np.clip(np.searchsorted(ts, tc, side="right") - 1, 0, ts.size - 2)
        w = (tc - ts[i]) / (ts[i + 1] - ts[i])
        return U[i] + w[:, None] * (U[i + 1] - U[i])

    # --- the input --------------------------------------------------------------------------------------------
    def signal(self, t) -> np.ndarray:
        """The input ``u(t)`` (m,) at one time ``t``."""
        if self._u is None:
            return self._interp(np.array([float(t)]))[0]
        u = real_array("u", self._u(t))
        if u.shape != (self.m,):
            if self.m == 1 and u.size == 1:
                u = u.reshape(1)
            else:
                raise ValueError(f"u: expected it to return shape ({self.m},), got shape {u.shape} "
                                 f"at t = {float(t)!r}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"u: expected finite values, got {u.tolist()!r} at t = {float(t)!r}")
        return u

    def sample(self, t) -> np.ndarray:
        """The input at times ``t`` (N,) as an (N, m) table (e.g. to write an experiment's log)."""
        t = finite_array("t", t)
        t = t.reshape(-1) if t.ndim <= 1 else t
        if t.ndim != 1:
            raise ValueError(f"t: expected a vector of times, got shape {t.shape}")
        if self._u is None:
            return self._interp(t)
        if self._vectorized:
            U = real_array("u", self._u(t))
            if U.shape == (t.size,) and self.m == 1:
                U = U.reshape(-1, 1)
            if U.shape != (t.size, self.m):
                raise ValueError(f"u: expected it to return shape ({t.size}, {self.m}) for {t.size} times "
                                 f"(vectorized=True), got shape {U.shape}")
            if not np.all(np.isfinite(U)):
                raise ValueError("u: expected finite values, got NaN or inf")
            return U
        return np.array([self.signal(tk) for tk in t]).reshape(t.size, self.m)

    def __call__(self, t, x, estimate) -> np.ndarray:
        """``u = u(t)``: state and estimate are ignored (called ``open_loop(t, x, theta)`` as every input is).

        Raises
        ------
        TypeError
            ``t`` is not a real scalar (e.g. a call in the old order ``(x, theta, t)``).
        """
        if type(t) is not float:
            time_first(t, "open_loop(t, x, theta)", "(x, theta, t)")
        return self.signal(t)

    def check_horizon(self, t_final: float) -> None:
        """Raise ``ValueError`` when a table does not cover ``[0, t_final]`` (callables cover any horizon)."""
        if self.t_range is None:
            return
        t0, t1 = self.t_range
        if t0 > self._tol:
            raise ValueError(f"u: expected the OpenLoop table to start at t <= 0 (the start of the simulation), "
                             f"got a first time stamp {t0!r}")
        if float(t_final) > t1 + self._tol:
            raise ValueError(f"t_final: expected at most {t1!r} (the last time stamp of the OpenLoop table, which "
                             f"is not extrapolated), got {float(t_final)!r}")

    def __repr__(self) -> str:
        if self._u is None:
            t0, t1 = self.t_range
            return f"OpenLoop(table of {self._t.size} samples on [{t0:g}, {t1:g}], m={self.m})"
        name = getattr(self._u, "__qualname__", getattr(self._u, "__name__", type(self._u).__name__))
        return f"OpenLoop({name}, m={self.m})"


def _probe_callable(u: Callable, m):
    try:
        out = u(0.0)
    except Exception as exc:  # report the user function that failed
        raise ValueError(f"u: calling it at t = 0 raised {type(exc).__name__}: {exc}") from exc
    arr = real_array("u", out)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1 or (m is not None and arr.shape != (m,)):
        want = "(m,)" if m is None else f"({m},)" + (" or a scalar" if m == 1 else "")
        raise ValueError(f"u: expected it to return shape {want}{'' if m is None else f' (m = {m})'}, "
                         f"got shape {np.shape(out)} at t = 0")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"u: expected finite values, got {arr.tolist()!r} at t = 0")
    return arr.size


def _from_pandas(u):
    """``(t, U, names)`` of a Series or DataFrame indexed by time."""
    import pandas as pd

    idx = u.index
    if isinstance(idx, pd.DatetimeIndex):
        raise TypeError("u.index: expected time in seconds (a numeric or timedelta index), got a DatetimeIndex; "
                        "subtract the start time first (e.g. u.index - u.index[0])")
    if isinstance(idx, pd.TimedeltaIndex):
        t = idx.total_seconds().to_numpy(dtype=float)
    else:
        try:
            t = np.asarray(idx, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"u.index: expected numeric times in seconds, got dtype {idx.dtype}") from exc
    try:
        U = u.to_numpy(dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"u: expected numeric values, got dtypes {list(np.atleast_1d(u.dtypes))}") from exc
    return t, U, ("u.index", "u (values)")


class Multisine(OpenLoop):
    """A multisine excitation periodic over ``t_final``; built by :func:`multisine`.

    Attributes
    ----------
    period : float
        ``t_final``: every frequency is a multiple of ``1 / period``.
    frequencies : ndarray (K,) for m = 1, (m, K) for m > 1
        Frequencies (Hz) of each channel.
    harmonics : ndarray of int, same shape
        ``frequencies * period``.
    phases : ndarray, same shape
        ``phi_k`` (rad).
    line_amplitude : ndarray (m,)
        Amplitude ``a`` of each cosine.
    amplitude, offset : ndarray (m,)
        Peak of ``|u - offset|`` over a period, and the offset.
    crest_factor : ndarray (m,)
        ``amplitude / rms(u - offset)`` with ``rms = a sqrt(K / 2)``.
    """

    def __init__(self, *, period, harmonics, phases, line_amplitude, amplitude, offset, description):
        self.period = float(period)
        self._k = np.atleast_2d(np.asarray(harmonics, dtype=float))
        self._phi = np.atleast_2d(np.asarray(phases, dtype=float))
        self.line_amplitude = np.asarray(line_amplitude, dtype=float)
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.offset = np.asarray(offset, dtype=float)
        m, K = self._k.shape
        self.crest_factor = self.amplitude / (self.line_amplitude * np.sqrt(K / 2.0))
        squeeze = (lambda a: a[0]) if m == 1 else (lambda a: a)
        self.harmonics = squeeze(self._k.astype(int))
        self.frequencies = squeeze(self._k / self.period)
        self.phases = squeeze(self._phi.copy())
        self._description = description
        super().__init__(self._evaluate, m=m, vectorized=True)

    def _evaluate(self, t):
        """``u_j(t) = offset_j + a_j sum_k cos(2 pi k t / T + phi_jk)``; scalar ``t`` -> (m,), (N,) -> (N, m)."""
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        tt = t.reshape(-1)
        w = 2.0 * np.pi / self.period
        out = np.empty((tt.size, self._k.shape[0]))
        step = max(1, 2 ** 22 // max(1, self._k.size))
        for s in range(0, tt.size, step):
            arg = w * tt[s:s + step, None, None] * self._k[None] + self._phi[None]      # (n, m, K)
            out[s:s + step] = np.cos(arg).sum(axis=2)
        out = self.offset + self.line_amplitude * out
        return out[0] if scalar else out

    def __repr__(self) -> str:
        return self._description


def _schroeder_phases(K: int) -> np.ndarray:
    k = np.arange(1, K + 1, dtype=float)
    return -np.pi * k * (k - 1.0) / K


def _unit_peak(harmonics: np.ndarray, phases: np.ndarray) -> float:
    """``max_tau |sum_k cos(2 pi k tau + phi_k)|`` over one period, to ~1e-12 relative."""
    from scipy.optimize import minimize_scalar

    k_max = int(harmonics.max())
    N = 1 << int(np.ceil(np.log2(max(4096, _PEAK_OVERSAMPLING * k_max))))
    X = np.zeros(N // 2 + 1, dtype=complex)
    X[harmonics.astype(int)] = 0.5 * N * np.exp(1j * phases)
    a = np.abs(np.fft.irfft(X, n=N))

    def s(tau):
        return -abs(np.cos(2.0 * np.pi * harmonics * tau + phases).sum())

    # candidates: local maxima of the sampled |s| close enough to the sampled maximum to hide the true one
    loc = np.flatnonzero((a >= np.roll(a, 1)) & (a >= np.roll(a, -1)))
    thresh = a.max() * np.cos(np.pi * k_max / N) ** 2
    loc = loc[a[loc] >= thresh]
    loc = loc[np.argsort(a[loc])[::-1][:64]]
    best = a.max()
    for i in loc:
        r = minimize_scalar(s, bounds=((i - 1) / N, (i + 1) / N), method="bounded", options=dict(xatol=1e-14))
        best = max(best, -float(r.fun))
    return best


def multisine(t_final, *, band, amplitude, n_freq=None, m: int = 1, seed=0, offset=0.0,
              crest: str = "schroeder", **kwargs) -> Multisine:
    """A multisine excitation for an identification experiment, periodic over ``t_final``.

    Channel ``j`` of the ``m`` controls is

    .. math::

        u_j(t) = o_j + a_j \\sum_{k=1}^{K} \\cos\\left(2 \\pi f_{jk} t + \\varphi_{jk}\\right),
        \\qquad f_{jk} = l_{jk} / T,

    with ``T = t_final`` and integer harmonics ``l_jk``, so the record holds an
    integer number of periods of every line (no leakage in an FFT over
    ``[0, T)``). The ``K * m`` lines are evenly spaced, ``l = l_lo + s i`` with
    ``l_lo = ceil(f_lo T)`` and the largest integer step ``s >= 1`` that keeps
    them inside ``band``, and dealt to the channels in turn (interleaved,
    "zippered" grids), so the channels share no frequency and are exactly
    uncorrelated over a period. The phases are Schroeder's (``crest="schroeder"``),

    .. math:: \\varphi_k = -\\pi k (k - 1) / K, \\quad k = 1, \\dots, K,

    which give a low crest factor (peak / RMS: 1.7 for 50 consecutive lines, below 2
    for the grids tried with ``K >= 10``, against ``sqrt(2 K)`` for equal phases
    and typically 3-4 for random ones), or independent uniform draws on ``[0, 2 pi)`` from ``seed``
    (``crest="random"``, a random-phase multisine). ``a_j`` is set so that the
    **peak** ``max_t |u_j(t) - o_j|`` over a period equals ``amplitude``
    (found on a grid of 16 samples per period of the highest line, refined by
    a bounded scalar search); the RMS is then ``a_j sqrt(K / 2)``.

    Parameters
    ----------
    t_final : float > 0
        Period ``T`` (s), normally the length of the experiment.
    band : (f_lo, f_hi)
        Excited band in Hz, ``0 < f_lo < f_hi``; lines at multiples of ``1 / T``
        inside ``[f_lo, f_hi]``. A log of the experiment must be sampled faster
        than ``2 f_hi``.
    amplitude : float > 0 or array_like (m,)
        Peak deviation from ``offset`` of each channel.
    n_freq : int, optional
        Lines per channel ``K``; default all grid lines in the band (divided among the channels).
    m : int
        Number of channels (controls).
    seed : int or None
        Seed of the random phases (``crest="random"``); the same seed gives the same signal.
        Unused for Schroeder phases.
    offset : float or array_like (m,)
        Constant added to each channel (the operating point).
    crest : {"schroeder", "random"}
        Phase choice.

    Returns
    -------
    Multisine
        An :class:`OpenLoop` whose signal is vectorised (scalar ``t`` -> (m,),
        (N,) -> (N, m)), with ``.frequencies``, ``.phases``, ``.crest_factor``
        and ``.sample(t)`` -> (N, m).

    Raises
    ------
    ValueError
        ``t_final`` or ``amplitude`` not positive, ``band`` not ``0 < f_lo < f_hi``,
        fewer than ``n_freq * m`` grid lines in the band, unknown ``crest``.

    References
    ----------
    .. [1] M. R. Schroeder, "Synthesis of low-peak-factor signals and binary
       sequences with low autocorrelation", IEEE Trans. Information Theory
       16(1), 85-89, 1970.
    .. [2] R. Pintelon and J. Schoukens, *System Identification: A Frequency
       Domain Approach*, 2nd ed., Wiley-IEEE Press, 2012 (ch. 5, design of
       excitation signals; multisines, crest factor, zippered multisines).
    """
    reject_unknown("multisine", kwargs)
    T = positive_scalar("t_final", t_final)
    m = _positive_int("m", m)
    b = real_array("band", band)
    if b.shape != (2,) or not np.all(np.isfinite(b)) or not 0.0 < b[0] < b[1]:
        raise ValueError(f"band: expected (f_lo, f_hi) in Hz with 0 < f_lo < f_hi, got {band!r}")
    amp = finite_array("amplitude", amplitude)
    if amp.ndim == 0:
        amp = np.full(m, float(amp))
    if amp.shape != (m,):
        raise ValueError(f"amplitude: expected a positive scalar or shape ({m},), got shape {amp.shape}")
    if not np.all(amp > 0.0):
        raise ValueError(f"amplitude: expected a positive peak, got {amplitude!r}")
    off = finite_array("offset", offset)
    off = np.full(m, float(off)) if off.ndim == 0 else off
    if off.shape != (m,):
        raise ValueError(f"offset: expected a scalar or shape ({m},), got shape {off.shape}")
    if crest not in ("schroeder", "random"):
        raise ValueError(f"crest: expected 'schroeder' or 'random', got {crest!r}")
    l_lo, l_hi = int(np.ceil(b[0] * T - 1e-9)), int(np.floor(b[1] * T + 1e-9))
    l_lo = max(l_lo, 1)
    n_lines = max(0, l_hi - l_lo + 1)
    if l_hi > _MAX_HARMONIC:
        raise ValueError(f"band: f_hi * t_final = {b[1] * T:g} periods of the highest line in the record; expected "
                         f"at most {_MAX_HARMONIC} (shorten t_final or lower f_hi)")
    if n_freq is None:
        K = n_lines // m
        if K < 1:
            raise ValueError(f"band: ({b[0]:g}, {b[1]:g}) Hz holds {n_lines} multiple(s) of 1/t_final = {1 / T:g} Hz; "
                             f"expected at least m = {m} (lengthen t_final or widen the band)")
    else:
        K = _positive_int("n_freq", n_freq)
        if n_lines < K * m:
            raise ValueError(f"band: ({b[0]:g}, {b[1]:g}) Hz holds {n_lines} multiple(s) of 1/t_final = {1 / T:g} Hz; "
                             f"expected at least n_freq * m = {K * m} (lengthen t_final, widen the band or "
                             "lower n_freq)")
    step = 1 if K * m == 1 else (n_lines - 1) // (K * m - 1)           # evenly spaced lines from f_lo
    lines = l_lo + step * np.arange(K * m)
    harm = np.stack([lines[j::m] for j in range(m)])                     # (m, K), interleaved
    if crest == "schroeder":
        phi = np.tile(_schroeder_phases(K), (m, 1))
    else:
        phi = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=(m, K))
    a = np.array([amp[j] / _unit_peak(harm[j].astype(float), phi[j]) for j in range(m)])
    desc = (f"multisine(t_final={T:g}, band=({b[0]:g}, {b[1]:g}) Hz, n_freq={K}, m={m}, amplitude={amp.tolist()}, "
            f"offset={off.tolist()}, crest={crest!r}" + (f", seed={seed!r})" if crest == "random" else ")"))
    return Multisine(period=T, harmonics=harm, phases=phi, line_amplitude=a, amplitude=amp, offset=off,
                     description=desc)
