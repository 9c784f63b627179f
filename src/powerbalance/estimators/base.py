"""Common interface of the estimators.

An estimator sees only the regression signals ``y`` and ``omega`` (and a
step length): never the plant or the simulator. It offers two faces that
share one implementation of its equations:

* :meth:`AbstractEstimator.rhs` -- the continuous-time vector field of its
  flat state, for closed-loop simulation;
* :meth:`AbstractEstimator.update` -- an exact step for signals held over
  ``dt``, for sampled-data loops and logs. :meth:`AbstractEstimator.batch`
  is a loop over ``update``.

Compiled-step protocol (for compiled engines that drive any estimator)
----------------------------------------------------------------------
:meth:`AbstractEstimator.compiled_step` returns ``(kernel, params, aux)``:

* ``kernel(work, params, y, omega, dt, aux) -> int`` is a numba ``@njit``
  function: the same exact held-signal step as :meth:`update`. ``work`` is the
  flat state (float64, shape ``(n_states,)``), advanced in place; ``y`` (m,),
  ``omega`` (p, m) float64 C-contiguous; ``dt > 0``. It returns 0 (ok),
  1 (non-finite ``y``/``omega``) or 2 (non-finite result); on a non-zero
  status ``work`` may be partly advanced, so pass a copy and keep it only
  on 0 (this is what :meth:`update` does).
* ``params`` (float64, 1-D) holds every gain and constant the kernel reads;
  it is a copy and the kernel never writes it.
* ``aux`` (float64, 1-D) is scratch the kernel writes; for the mixing
  estimators ``aux[0] = Delta`` and ``aux[1:1 + p] = calY`` after a step.

The estimate is ``estimator.output(work)`` (a slice: the last ``q`` entries for
the mixing estimators, the whole state for the gradient). Kernels are cached
per (equations, sizes, ``G``), so the engine compiles them once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import real_array
from ._kernels import BAD_INPUT, OK

#: Largest |entry| of y and Omega: products of four such entries (|Omega|^4 in G+D's Phi) stay finite.
_SAFE_MAGNITUDE = 1e75


@dataclass
class BatchResult:
    """Estimates produced by :meth:`AbstractEstimator.batch`.

    Attributes
    ----------
    t : ndarray (N,)
    estimate : ndarray (N, k)     the estimator's output after each sample
    delta : ndarray (N,) or None  ``Delta = det(I - Phi)`` where defined
    """

    t: np.ndarray
    estimate: np.ndarray
    delta: np.ndarray | None


class AbstractEstimator:
    """Abstract base of all estimators.

    Subclasses set ``p`` (regressor length), ``gamma`` (the adaptation gain
    of the estimate, read by the stall detector), ``_state`` (flat state) and
    implement :meth:`rhs`, :meth:`_step`, :meth:`output`, :meth:`initial_state`
    and :meth:`compiled_step`.
    """

    p: int
    gamma: float
    _state: np.ndarray

    # -- state ---------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """Copy of the flat internal state."""
        return self._state.copy()

    @state.setter
    def state(self, value) -> None:
        value = real_array("state", value)
        if value.shape != self._state.shape:
            raise ValueError(f"state: expected shape {self._state.shape}, got {value.shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError("state: expected finite values")
        self._state = value.copy()

    @property
    def n_states(self) -> int:
        return self._state.size

    def reset(self) -> None:
        """Return to the initial condition given at construction."""
        self._state = self.initial_state()

    def initial_state(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def rhs(self, state, y, omega) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def output(self, state) -> np.ndarray:  # pragma: no cover - abstract
        """The estimate carried by a flat state (what the controller uses)."""
        raise NotImplementedError

    def delta_of(self, state) -> float:
        """``Delta`` at a flat state; NaN for estimators without one."""
        return float("nan")

    # -- signals -------------------------------------------------------
    def _signals(self, y, omega):
        """Coerce ``(y, omega)`` into ``(m,)`` and ``(p, m)`` float arrays, or raise.

        Besides shapes and types, the squares must stay finite: the first stages
        form ``|Omega|^2`` and ``Omega Y``, and an overflow there would silently
        stop the estimator (``-expm1(-inf) / inf = 0``) or emit a huge estimate.
        """
        om = omega if (type(omega) is np.ndarray and omega.dtype == np.float64) else real_array("omega", omega)
        if om.ndim == 1:
            if om.shape[0] != self.p:
                raise ValueError(f"omega: expected shape ({self.p},) or ({self.p}, m), got {om.shape}")
            om = om.reshape(self.p, 1)
        elif om.ndim != 2 or om.shape[0] != self.p or om.shape[1] == 0:
            raise ValueError(f"omega: expected shape ({self.p},) or ({self.p}, m) with m >= 1, got {om.shape}")
        if type(y) is float:
            yv = np.array([y])
        elif type(y) is np.ndarray and y.dtype == np.float64:
            yv = y.reshape(-1)
        else:
            yv = real_array("y", y).reshape(-1)
        if yv.shape[0] != om.shape[1]:
            raise ValueError(f"y: expected {om.shape[1]} value(s) to match omega of shape {om.shape}, got shape {np.shape(y)}")
        flat = om.reshape(-1)
        for name, v in (("omega", flat), ("y", yv)):
            if not np.abs(v).max() <= _SAFE_MAGNITUDE:
                if np.all(np.isfinite(v)):
                    raise ValueError(f"{name}: |{name}|^2 would overflow float64 (largest entry "
                                     f"{np.max(np.abs(v)):.3g}, safe up to {_SAFE_MAGNITUDE:.0e}); rescale the "
                                     "signals; the estimator state was left unchanged")
                raise ValueError(f"{name}: expected finite values, got NaN or inf; the estimator state was left "
                                 "unchanged")
        return yv, om

    @staticmethod
    def _check_dt(dt) -> float:
        if type(dt) is not float:
            if isinstance(dt, (str, bytes, bool, np.bool_)):
                raise TypeError(f"dt: expected a positive float, got {type(dt).__name__} {dt!r}")
            try:
                dt = float(dt)
            except (TypeError, ValueError):
                raise TypeError(f"dt: expected a positive float, got {type(dt).__name__}") from None
        if not dt > 0.0 or dt == float("inf"):
            raise ValueError(f"dt: expected a finite step length > 0, got {dt!r}")
        return dt

    @staticmethod
    def _raise_status(status, y, omega):
        if status == BAD_INPUT:
            bad = "y" if not np.all(np.isfinite(y)) else "omega"
            raise ValueError(f"{bad}: expected finite values, got NaN or inf; the estimator state was left unchanged")
        raise FloatingPointError(
            "update: the step produced a non-finite estimate (G or its Jacobian returned NaN/inf at the "
            "current estimate); the estimator state was left unchanged"
        )

    # -- sampled-data face ---------------------------------------------
    def update(self, y, omega, dt) -> np.ndarray:
        """Advance by ``dt`` with ``y``, ``omega`` held; return the new estimate.

        Parameters
        ----------
        y : float or array_like (m,)
        omega : array_like (p,) or (p, m), so that ``y = omega^T G``
        dt : float > 0

        Returns
        -------
        ndarray
            Copy of the estimate after the step.
        """
        yv, om = self._signals(y, omega)
        dt = self._check_dt(dt)
        status = self._step(yv, om, dt)
        if status != OK:
            self._raise_status(status, yv, om)
        return self.output(self._state).copy()

    def _step(self, y, omega, dt) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def compiled_step(self):  # pragma: no cover - abstract
        """``(kernel, params, aux)``: the compiled step of the protocol described in :mod:`.base`.

        Raises
        ------
        TypeError
            When the estimator cannot run compiled (e.g. a plain-Python ``G``).
        """
        raise NotImplementedError

    def batch(self, t, Y, Omega) -> BatchResult:
        """Run :meth:`update` over sampled records, holding sample k on ``[t_k, t_{k+1})``.

        Parameters
        ----------
        t : array_like (N,)       strictly increasing times
        Y : array_like (N,) or (N, m)
        Omega : array_like (N, p) or (N, p, m)

        Returns
        -------
        BatchResult
            Row 0 is the initial estimate, row k the estimate at ``t_k``.
        """
        t, Y, Omega = real_array("t", t), real_array("Y", Y), real_array("Omega", Omega)
        N = t.shape[0] if t.ndim else 0
        if t.ndim == 1 and not np.all(np.isfinite(t)):
            k = int(np.argmax(~np.isfinite(t)))
            raise ValueError(f"t: expected finite times, got {t[k]!r} at row {k}")
        if t.ndim != 1 or N < 1 or np.any(np.diff(t) <= 0):
            raise ValueError(f"t: expected a strictly increasing vector, got shape {t.shape}")
        if Y.shape[0] != N or Omega.shape[0] != N:
            raise ValueError(f"Y, Omega: expected {N} rows to match t, got {Y.shape} and {Omega.shape}")
        out = np.empty((N, self.output(self._state).size))
        delta = np.empty(N)
        out[0] = self.output(self._state)
        delta[0] = self.delta_of(self._state)
        for k in range(1, N):
            self.update(Y[k - 1], Omega[k - 1], t[k] - t[k - 1])
            out[k] = self.output(self._state)
            delta[k] = self.delta_of(self._state)
        return BatchResult(t=t, estimate=out, delta=None if np.all(np.isnan(delta)) else delta)
