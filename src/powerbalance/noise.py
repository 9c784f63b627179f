"""Measurement noise for closed-loop studies (remark P8): seeded, band-limited white noise."""

from __future__ import annotations

import numpy as np

from ._validation import as_vector, positive_scalar, reject_unknown

__all__ = ["BandLimitedNoise"]


class BandLimitedNoise:
    """Zero-mean noise ``v(t)``: independent normal samples every ``1 / rate`` s, linearly interpolated.

    A continuous, piecewise-linear signal that a stiff integrator can follow
    (its steps must still resolve ``1 / rate``). At the sample times
    ``std v_i = sigma_i``; between them the variance dips to ``sigma_i^2 / 2``
    (mean variance ``2 sigma^2 / 3``). Its spectrum is flat up to about ``rate / 2``
    Hz and rolls off as ``sinc^4`` beyond: "white" for filters much slower
    than ``rate``.

    Parameters
    ----------
    sigma : array_like (n,)
        Standard deviation per component (>= 0).
    t_final : float > 0
        Samples are drawn on ``[0, t_final + 2 / rate]``; beyond, ``v`` holds its last value.
    rate : float > 0, default 200
        Sample rate, Hz.
    seed : int
        Seed of ``numpy.random.default_rng`` (results are reproducible).

    Examples
    --------
    >>> v = BandLimitedNoise([0.1, 0.2], t_final=1.0, seed=0)
    >>> v(0.5).shape
    (2,)
    """

    def __init__(self, sigma, *, t_final, rate=200.0, seed, **kwargs):
        reject_unknown("BandLimitedNoise", kwargs)
        self.sigma = as_vector("sigma", sigma)
        if np.any(self.sigma < 0):
            raise ValueError(f"sigma: expected standard deviations >= 0, got {self.sigma.tolist()}")
        self.t_final = positive_scalar("t_final", t_final)
        self.rate = positive_scalar("rate", rate)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
        self.seed = int(seed)
        if self.t_final * self.rate > 1e8:
            raise ValueError(f"t_final, rate: t_final * rate = {self.t_final * self.rate:.3g} noise samples (more than "
                             "1e8 would not fit in memory); shorten t_final or lower rate")
        n = int(np.ceil(self.t_final * self.rate)) + 3
        self._t = np.arange(n) / self.rate
        self._v = np.random.default_rng(self.seed).standard_normal((n, self.sigma.size)) * self.sigma

    def __call__(self, t) -> np.ndarray:
        k = int(np.floor(t * self.rate))
        if k < 0:
            return self._v[0].copy()
        if k >= self._t.size - 1:
            return self._v[-1].copy()
        w = t * self.rate - k
        return (1.0 - w) * self._v[k] + w * self._v[k + 1]

    def __repr__(self) -> str:
        return (f"BandLimitedNoise(sigma={self.sigma.tolist()}, rate={self.rate:g}, t_final={self.t_final:g}, "
                f"seed={self.seed})")
