"""Does a power balance describe its plant? ``dS/dt = -d + s`` checked at sample points.

The regression of Proposition 1 holds only if the power balance ``S' = -d + s``
(eqs. (linpars)-(linpard)) holds along the plant's trajectories
``x' = f(x, theta) + g(x, theta) u_p``. A term left out (a supply forgotten, a
sign, a factor 1/2 in the storage) is not an error anywhere else: the run
goes on and the estimates converge to wrong values. :func:`check_power_balance`
evaluates both sides at sample points ``(x, u_p)``: ``dS/dt = grad S(x) . x'``
by a central difference of the storage along ``x'``, against the net supply
``s - d`` from the power balance's terms. ``simulate`` runs it once per plant and
power balance and warns (:class:`PowerBalanceMismatchWarning`) when they
disagree.
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass

import numpy as np

from ._stack import user_stacklevel
from .model import Plant, PowerBalance

__all__ = ["BalanceCheck", "PowerBalanceMismatchWarning", "check_power_balance", "warn_if_mismatched"]


class PowerBalanceMismatchWarning(UserWarning):
    """The power balance does not describe the plant: ``dS/dt != -d + s`` at sample points."""


@dataclass(frozen=True)
class BalanceCheck:
    """Result of :func:`check_power_balance`.

    Attributes
    ----------
    ok : bool
        ``relative <= rtol``.
    relative : float
        ``max_k |dS/dt - (s - d)|_k / max_k max(|dS/dt|_k, |s - d|_k)`` over the finite points.
    residual : float
        The largest ``|dS/dt - (s - d)|``.
    n_points : int
        Points where both sides were finite.
    worst_x, worst_u_p : ndarray
        The point of the largest residual.
    message : str
    """

    ok: bool
    relative: float
    residual: float
    n_points: int
    worst_x: np.ndarray
    worst_u_p: np.ndarray
    message: str


def _storage(pb: PowerBalance, x, u_p, y_p, theta) -> float:
    return pb.evaluate(x, u_p, y_p, theta)["storage"]


def check_power_balance(plant: Plant, power_balance: PowerBalance, theta, *, x=None, u_p=None,
                        n_points: int = 16, seed: int = 0, rtol: float = 1e-6) -> BalanceCheck:
    """Check ``dS/dt = -d + s`` (eq. (linpars)-(linpard)) of ``power_balance`` along ``plant`` at sample points.

    Parameters
    ----------
    plant : Plant
    power_balance : PowerBalance
    theta : array_like (q,)
        Parameter values (the check holds for every ``theta``; any admissible value will do).
    x : array_like (k, n), optional
        States to check at (default ``n_points`` standard-normal draws).
    u_p : array_like (k, n_p), optional
        Port values (default standard-normal draws, one per state).
    n_points : int
        Number of draws when ``x`` is not given.
    seed : int
        Seed of the draws.
    rtol : float
        Relative residual accepted (the central difference is accurate to ~1e-10 relative).

    Returns
    -------
    BalanceCheck

    Raises
    ------
    ValueError
        When no point gives finite values on both sides (e.g. every draw is outside the model's domain:
        pass ``x`` inside it).
    """
    theta = np.asarray(theta, dtype=float).reshape(plant.q)
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n_points, plant.n)) if x is None else np.atleast_2d(np.asarray(x, dtype=float))
    if X.shape[1] != plant.n:
        raise ValueError(f"x: expected shape (k, {plant.n}), got {X.shape}")
    U = (rng.standard_normal((X.shape[0], plant.n_p)) if u_p is None
         else np.atleast_2d(np.asarray(u_p, dtype=float)))
    if U.shape != (X.shape[0], plant.n_p):
        raise ValueError(f"u_p: expected shape ({X.shape[0]}, {plant.n_p}), got {U.shape}")
    worst, scale, n_ok, at = 0.0, 0.0, 0, 0
    with np.errstate(all="ignore"):
        for k in range(X.shape[0]):
            xk, uk = X[k], U[k]
            try:
                dx = np.asarray(plant.dynamics(0.0, xk, uk, theta), dtype=float).reshape(plant.n)
                yk = np.asarray(plant.output(0.0, xk, uk, theta), dtype=float).reshape(plant.n_p)
                net = power_balance.evaluate(xk, uk, yk, theta)["net_supply"]
                tau = 6.0554544523933395e-06 * (1.0 + np.abs(xk).max()) / (np.abs(dx).max() + 1e-300)
                dS = (_storage(power_balance, xk + tau * dx, uk, yk, theta)
                      - _storage(power_balance, xk - tau * dx, uk, yk, theta)) / (2.0 * tau)
            except (ArithmeticError, ValueError):
                continue
            if not (np.isfinite(dS) and np.isfinite(net)):
                continue
            n_ok += 1
            scale = max(scale, abs(dS), abs(net))
            if abs(dS - net) > worst:
                worst, at = abs(dS - net), k
    if n_ok == 0:
        raise ValueError("x, u_p: no sample point gave finite values of dS/dt and -d + s; pass points inside the "
                         "model's domain")
    relative = worst / scale if scale > 0.0 else 0.0
    ok = bool(relative <= rtol)
    msg = ("the power balance describes the plant (max relative residual "
           f"{relative:.2e} at {n_ok} points)" if ok else
           f"the power balance does not describe the plant: dS/dt - (s - d) = {worst:.3g} (relative {relative:.2e}) "
           f"at x = {X[at].tolist()}, u_p = {U[at].tolist()}; check the storage, dissipation and supply terms "
           "(a supply s = u_p^T y_p left out, a sign, a factor): the regression of Proposition 1 would not hold")
    return BalanceCheck(ok=ok, relative=float(relative), residual=float(worst), n_points=n_ok,
                        worst_x=X[at].copy(), worst_u_p=U[at].copy(), message=msg)


_CHECKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
#: relative residual above which ``simulate`` warns (far above the difference's error, far below a missing term)
WARN_RTOL = 1e-5


def warn_if_mismatched(plant: Plant, power_balance: PowerBalance, theta, x0, stacklevel: int | None = None) -> None:
    """:func:`check_power_balance` near ``x0`` once per (plant, power balance); warn if they disagree.

    Silent when the check cannot be made (the model's functions fail or are non-finite at every point). The
    warning names the caller's line outside the package unless ``stacklevel`` is given.
    """
    seen = _CHECKED.setdefault(plant, weakref.WeakSet()) if _weakrefable(plant) else None
    if seen is not None and power_balance in seen:
        return
    try:
        x0 = np.asarray(x0, dtype=float).reshape(plant.n)
    except (TypeError, ValueError):    # a malformed x0: the solver's checks name it, with what was expected
        return
    rng = np.random.default_rng(1)           # not the check's own seed: states and ports drawn independently
    X = x0 + 0.5 * (1.0 + np.abs(x0)) * rng.standard_normal((8, plant.n))
    try:
        report = check_power_balance(plant, power_balance, theta, x=X, seed=0)
    except Exception:  # noqa: BLE001 -- a model the check cannot evaluate is judged by the run, not here
        report = None
    if seen is not None:
        seen.add(power_balance)
    if report is not None and report.relative > WARN_RTOL:
        warnings.warn(report.message, PowerBalanceMismatchWarning,
                      stacklevel=user_stacklevel() if stacklevel is None else stacklevel)


def _weakrefable(obj) -> bool:
    try:
        weakref.ref(obj)
    except TypeError:
        return False
    return True
