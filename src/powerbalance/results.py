"""Result of a closed-loop simulation, and its assembly from a solver's samples (one for every solver)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SimulationResult", "STATUS_OK", "STATUS_STOPPED", "STATUS_NONFINITE", "STATUS_INTEGRATOR",
           "STATUS_REGRESSION_NONFINITE", "STATUS_SINGULAR", "STATUS_MAX_STEPS"]

#: ``SimulationResult.status`` codes of every solver (:mod:`powerbalance.solvers`), defined here only: the
#: compiled loop writes the same codes (:mod:`powerbalance.compiled.status`). ``success`` is ``status >= 0``.
STATUS_OK = 0            #: reached ``t_final``
STATUS_STOPPED = 1       #: stopped by ``x_bound`` (scipy solver), outputs up to the stop
STATUS_NONFINITE = -1    #: a signal became non-finite; ``nonfinite`` says which and when, outputs end before it
STATUS_INTEGRATOR = -2   #: the integrator failed (step size underflow, error control cannot be met)
STATUS_REGRESSION_NONFINITE = -3   #: the regression signals ``(Y, Omega)`` became non-finite (compiled solver)
STATUS_SINGULAR = -4     #: singular iteration matrix (compiled solver)
STATUS_MAX_STEPS = -5    #: ``max_steps`` steps taken before ``t_final`` (compiled solver)


@dataclass
class SimulationResult:
    """Time response of plant, regression and estimator (cf. python-control's ``TimeResponseData``).

    Attributes
    ----------
    t : ndarray (N,)
    x : ndarray (N, n)             plant state
    u : ndarray (N, m)             control
    theta_hat : ndarray (N, k)     estimator output (theta_hat for G+D, Theta_hat for the gradient)
    theta_used : ndarray (N, q)    parameter passed to beta (after any recovery map)
    delta : ndarray (N,) or None   Delta = det(I - Phi) (G+D only)
    y : ndarray (N, m_y)           regression output Y
    omega : ndarray (N, p, m_y)    regressor Omega
    x_star : ndarray (N, n) or None
    theta_true : ndarray or None   true value of what theta_hat estimates
    status : int                   0 success, 1 stopped by ``x_bound``, negative on failure (``STATUS_*``)
    message : str                  on failure: what went wrong, where, and where the outputs end
    nfev, njev, nlu, nsteps : int  counters of the integrator
    engine : str                   which integrator produced it
    settings : dict                everything needed to reproduce the run
    stall : StallReport or None    outcome of the stall detector (:mod:`powerbalance.diagnostics`)
    nonfinite : dict or None       for a run stopped by a non-finite signal (``status == STATUS_NONFINITE``):
                                   ``signal`` (its label, e.g. ``"u (controller output)"``), ``t`` (when it was
                                   first evaluated non-finite) and ``t_last_step`` (end of the last finite step)
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    theta_hat: np.ndarray
    theta_used: np.ndarray
    delta: np.ndarray | None
    y: np.ndarray
    omega: np.ndarray
    x_star: np.ndarray | None = None
    theta_true: np.ndarray | None = None
    status: int = 0
    message: str = ""
    nfev: int = 0
    njev: int = 0
    nlu: int = 0
    nsteps: int = 0
    engine: str = ""
    settings: dict = field(default_factory=dict)
    stall: object = None
    nonfinite: dict | None = None
    xc: np.ndarray | None = None

    @property
    def success(self) -> bool:
        """True when the run reached ``t_final`` or was stopped by ``x_bound`` (``status >= 0``)."""
        return self.status >= 0

    @property
    def stalled(self) -> bool:
        """True when the stall detector flagged this run (see :attr:`stall`)."""
        return bool(self.stall is not None and self.stall.stalled)

    def excitation(self, *, window: float = 1.0, level: float | None = None, gamma=None):
        """Excitation diagnostics of this run (A7); see :func:`powerbalance.diagnostics.excitation`."""
        from .diagnostics import excitation

        return excitation(self, window=window, level=level, gamma=gamma)

    def regression_residual(self, G_true) -> np.ndarray:
        """``Y - Omega^T G_true`` along the run (zero up to integration error)."""
        return self.y - np.einsum("kpm,p->km", self.omega, np.asarray(G_true, dtype=float))

    def to_pandas(self):
        """A ``pandas.DataFrame`` indexed by ``t`` with one column per scalar signal."""
        import pandas as pd

        if self.t.size == 0:          # a run that failed before its first output time
            return pd.DataFrame(index=pd.Index(np.zeros(0), name="t"))
        cols = {}
        names = self.settings.get("names") or {}
        hat = [f"{nm}_hat" for nm in names["theta"]] if "theta" in names else None
        for name, arr, given in (("x", self.x, names.get("x")), ("u", self.u, names.get("u")),
                                 ("theta_hat", self.theta_hat, hat), ("y", self.y, None),
                                 ("xc", self.xc, names.get("xc"))):
            if arr is None:
                continue
            ok = given is not None and len(given) == arr.shape[1]
            for i in range(arr.shape[1]):
                cols[given[i] if ok else f"{name}{i + 1}"] = arr[:, i]
        if self.delta is not None:
            cols["delta"] = self.delta
        om = self.omega.reshape(self.omega.shape[0], -1)
        p, m = self.omega.shape[1:]
        for i in range(p):
            for j in range(m):
                cols[f"omega{i + 1}" + (f"_{j + 1}" if m > 1 else "")] = om[:, i * m + j]
        return pd.DataFrame(cols, index=pd.Index(self.t, name="t"))

    def to_control(self):
        """The run as a ``control.TimeResponseData`` (:func:`powerbalance.pycontrol.to_time_response`)."""
        from .pycontrol import to_time_response

        return to_time_response(self)

    def plot(self, **kwargs):
        """Estimates and states against time; see :func:`powerbalance.plotting.plot_result`."""
        from .plotting import plot_result

        return plot_result(self, **kwargs)


# -- assembly, shared by the solvers (:mod:`powerbalance.solvers.scipy_ivp`, :mod:`powerbalance.compiled.api`) --
def cut_at_nonfinite(signals: dict, unchecked: tuple = ()) -> tuple[dict, tuple[str, int] | None]:
    """``signals`` up to their first row with a non-finite value: a run's outputs end before it.

    Parameters
    ----------
    signals : dict of str to ndarray
        Arrays with one row per output time (the same number of rows).
    unchecked : tuple of str
        Keys of ``signals`` cut with the others but not checked (output times, states carried along).

    Returns
    -------
    signals : dict
        ``signals`` itself when every checked value is finite, else a dict of the arrays cut.
    first : (key, row) or None
        The first non-finite value's row (the number of rows kept) and the key of its array (of the earliest
        in ``signals``' order on a tie); None when every value is finite.
    """
    checked = [(key, arr) for key, arr in signals.items() if key not in unchecked]
    total = 0.0
    with np.errstate(over="ignore", invalid="ignore"):   # one sum for all: finite if no term is NaN or inf
        for _, arr in checked:
            total += float(arr.sum())
    if math.isfinite(total) or all(np.isfinite(arr).all() for _, arr in checked):   # or a finite sum overflowed
        return signals, None
    first = None
    for key, arr in checked:
        ok = np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
        if not ok.all() and (first is None or int(np.argmin(ok)) < first[1]):
            first = (key, int(np.argmin(ok)))
    return {key: arr[:first[1]] for key, arr in signals.items()}, first


def x_star_series(controller, t: np.ndarray, n: int) -> np.ndarray | None:
    """The controller's desired state at the output times ``t`` as an (N, n) array, None without one.

    A constant set point is broadcast; a trajectory ``x_star(t)`` is evaluated at every output time.
    """
    x0 = controller.x_star(0.0 if t.size == 0 else float(t[0]))
    if x0 is None:
        return None
    if controller.x_star_is_constant:
        return np.repeat(np.asarray(x0, dtype=float).reshape(1, n), t.size, axis=0)   # 1.3 us; broadcasting 7 us
    return np.array([controller.x_star(tk) for tk in t], dtype=float).reshape(t.size, n)


def assemble_result(loop, t: np.ndarray, *, x, u, theta_hat, theta_used, delta, y, omega, xc, settings: dict,
                    theta_true, **run) -> SimulationResult:
    """A solver's :class:`SimulationResult` of the signals at the output times ``t`` (cut already).

    Parameters
    ----------
    loop : powerbalance.loop.ClosedLoop
        The loop that was run: its controller gives ``x_star``, its signal names go to ``settings["names"]``.
    t : ndarray (N,)
    x, u, theta_hat, theta_used, delta, y, omega, xc : ndarray or None
        The fields of the result of the same names, N rows each.
    settings : dict
        The run's settings (without ``names``).
    theta_true : array_like or None
        True value of what ``theta_hat`` estimates.
    **run
        The other fields: ``status``, ``message``, ``engine``, ``nonfinite`` and the counters
        ``nfev, njev, nlu, nsteps``.
    """
    names = loop.names()
    if names:
        settings = dict(settings, names=names)
    return SimulationResult(
        t=t, x=x, u=u, theta_hat=theta_hat, theta_used=theta_used, delta=delta, y=y, omega=omega,
        x_star=x_star_series(loop.controller, t, x.shape[1]), settings=settings, xc=xc,
        theta_true=None if theta_true is None else np.asarray(theta_true, dtype=float), **run)
