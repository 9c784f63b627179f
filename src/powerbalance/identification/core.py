"""``identify``: parameters of a dissipative model from a measured log, with intervals.

The pipeline (``method="auto"`` when the model has dynamics, else ``"ls"``):

1. **PBEP least squares** (Proposition 1, eq. (lre)) with a filter of relative
   degree 2 (:func:`default_filter`): linear in ``G(theta)``, so no start is
   needed and one pass over the data suffices.
2. **Second stage**: ``theta`` from ``G_hat`` (weighted, bounded least squares).
3. **Instrumental variables**, iterated (``method="iv"`` stops here): the
   errors-in-variables bias of step 1 removed up to the ``sigma^2`` means.
4. **Output error** (``method="oe"``, the default with dynamics): prediction
   of the measured states by simulation, started from step 3; consistent
   under white measurement noise, and the source of the covariance.

Every step's outcome is kept in ``Identification.method["steps"]``.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np

from .._stack import user_stacklevel
from .._validation import reject_unknown
from ..filters import LTIFilter, as_filter
from .data import read_log
from .methods import (IdentificationError, ModelMismatchWarning, default_starts, instrumental_G, instruments,
                      least_squares_G, noise_std, output_error, regression_from_log, second_stage)
from .problem import Problem
from .result import Identification
from .simulation import SimulationError, choose_substeps

__all__ = ["identify", "default_filter"]

METHODS = ("auto", "ls", "iv", "oe")
IDENTIFIABILITY_TOL = 1e-10
NOISE_FREE = 1e-6          # relative level below which a log is taken as noise-free
HOLDS = {"zoh": 0, "foh": 1, "cubic": 2}
#: output-error residual (rms) over the noise the log's fourth differences show, above which the fit is flagged:
#: 1.01 measured for a right model under white noise, 100-600 for time in ms or a flipped sign
MISMATCH_RATIO = 2.0


def default_filter(t, x) -> LTIFilter:
    """Filter for measured data: ``F(p) = lam^2 / (p + lam)^2`` with ``lam`` at the signals' band edge.

    Relative degree 2 because of where the noise goes: the storage channels
    use ``pF``, which for a first-order ``F`` is ``lam p / (p + lam)``, flat at
    high frequency, so wide-band measurement noise passes into ``Omega``
    unattenuated (an errors-in-variables bias in ``Omega Omega^T``). With
    relative degree 2, ``pF`` rolls off at 20 dB/decade above ``lam``.
    ``lam = 2 pi f_90``, ``f_90`` the frequency below which 90 % of the power of
    the (standardised, mean-removed) states lies, kept between 2 cycles per
    record and a tenth of the Nyquist rate.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    N = t.shape[0]
    dt = float(np.median(np.diff(t)))
    X = x - x.mean(axis=0)
    sd = X.std(axis=0)
    X = X[:, sd > 0] / sd[sd > 0]
    lo, hi = 2 * 2 * math.pi / (t[-1] - t[0]), 0.1 * math.pi / dt
    if X.shape[1] == 0:
        lam = lo
    else:
        from scipy.fft import next_fast_len, rfft, rfftfreq

        L = next_fast_len(N, real=True)
        P = np.sum(np.abs(rfft(X, n=L, axis=0)) ** 2, axis=1)[1:]
        f = rfftfreq(L, dt)[1:]
        cum = np.cumsum(P) / np.sum(P)
        lam = 2 * math.pi * float(f[min(np.searchsorted(cum, 0.9), f.size - 1)])
    lam = float(np.clip(lam, lo, max(hi, lo)))
    return LTIFilter([lam * lam], [1.0, 2 * lam, lam * lam])


def _names_for(model, names):
    if type(model).__name__ == "DissipativeModel":
        outs = tuple(str(s) for s in model.output_symbols)
        return (tuple(map(str, model.states)), tuple(map(str, model.ports)), outs)
    names = names or {}
    return tuple(map(str, names.get("states", ()))), tuple(map(str, names.get("ports", ()))), \
        tuple(map(str, names.get("outputs", ())))


def _combination(v, names, rel):
    v = v / np.max(np.abs(v))
    keep = np.flatnonzero(np.abs(v) > 0.05)
    return {"parameters": [names[i] for i in keep],
            "combination": " + ".join(f"{v[i]:.3g}*d{names[i]}/{names[i]}" for i in keep),
            "relative_information": float(rel)}


def _unidentified(info, scale, names, tol):
    """Excitation report (A7) of an information matrix in relative coordinates.

    Returns the combinations whose information is below ``tol`` times the
    largest (the data cannot separate them), the relative eigenvalues, and
    the worst-identified combination (smallest eigenvalue) whatever its size.
    """
    Is = info * np.outer(scale, scale)
    w, V = np.linalg.eigh(0.5 * (Is + Is.T))
    top = max(float(w[-1]), 1e-300)
    weak = [_combination(V[:, k], names, w[k] / top) for k in np.flatnonzero(w < tol * top)]
    return weak, (w / top).tolist(), _combination(V[:, 0], names, w[0] / top)


def identify(model, data, *, method: str = "auto", filter=None, columns=None, names=None, bounds=None,
             fit_x0: bool = True, gaps: str = "error", iv_iterations: int = 4, input_hold: str = "cubic",
             **kwargs) -> Identification:
    """Identify the parameters of a dissipative model from a measured log.

    Parameters
    ----------
    model : DissipativeModel, PowerBalance, a model with ``power_balance`` and ``names`` (e.g.
        :func:`powerbalance.robot_model`), or str / path
        The model (eq. (powbal), A3); a string or path is read by
        :func:`powerbalance.load_model` (a model file, or a shipped name such as ``"pendulum"``). A core ``PowerBalance`` needs ``names``
        and allows only ``method="ls"`` (no dynamics to simulate).
    data : pandas.DataFrame or path (.csv, .parquet)
        Column ``t`` and one column per state, control, source (and output
        symbol used by the supply), named after the model's symbols.
    method : {"auto", "ls", "iv", "oe"}
        ``"auto"``: ``"oe"`` when the model has dynamics, else ``"ls"``.
    filter : float, (num, den), LTIFilter, optional
        Regression filter (remark P8); default :func:`default_filter`.
    columns : dict, optional
        ``{column in the data: model name}``.
    names : dict, optional
        For a core ``PowerBalance``: ``params``, ``states``, ``ports`` (and ``outputs``).
    bounds : dict name -> (lo, hi), optional
        Parameter bounds (default: positive parameters in ``(0, inf)``).
    fit_x0 : bool
        Fit the initial state in the output-error step (the measured ``x(0)`` is noisy).
    gaps : {"error", "keep"}
        Time steps longer than 10 x the median: refused, or integrated across.
    iv_iterations : int
        Maximum instrumental-variable iterations.
    input_hold : {"cubic", "foh", "zoh"}
        How the inputs behave between samples in the simulations of the IV and
        output-error steps: the cubic through the four neighbouring samples
        (``"cubic"``, a sampled smooth signal), linear (``"foh"``) or held
        (``"zoh"``, a digital controller's DAC). A wrong choice leaves a bias
        the intervals do not cover: of order ``h u'`` when a held input is
        taken as smooth, ``h^2 u''`` for linear interpolation of a smooth one.

    Returns
    -------
    Identification

    Raises
    ------
    LogError
        A column or row of the log that cannot be used (named).
    IdentificationError
        Parameters the data cannot separate (named), or a method the model cannot support.

    Examples
    --------
    >>> import powerbalance as pb
    >>> from powerbalance.examples import rigs
    >>> log = rigs.make_log("pendulum", snr_db=40, t_final=20.0, rate=500.0)
    >>> res = pb.identify(pb.load_model("pendulum"), log)          # doctest: +SKIP
    >>> res.theta.round(3).to_dict()                                # doctest: +SKIP
    {'m': 0.8, 'l': 0.6, 'b': 0.15}
    >>> res.ci(0.95)                                                # doctest: +SKIP
    """
    import pandas as pd

    reject_unknown("identify", kwargs)
    if isinstance(model, (str, os.PathLike)):
        from ..modelfile import load_model

        model = load_model(model)
    robot = getattr(model, "power_balance", None)
    if robot is not None and getattr(model, "names", None) is not None and not hasattr(model, "separation"):
        # a model object carrying its power balance and names (e.g. pb.robot_model): its balance, its names
        if names is None:
            names = model.names
        model = robot
    if method not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, got {method!r}")
    if not (isinstance(iv_iterations, int) and iv_iterations >= 1):
        raise ValueError(f"iv_iterations: expected a positive integer, got {iv_iterations!r}")
    if input_hold not in HOLDS:
        raise ValueError(f"input_hold: expected one of {list(HOLDS)}, got {input_hold!r}")
    hold = HOLDS[input_hold]
    problem = Problem(model, names=names, bounds=bounds)
    states, ports, outputs = _names_for(model, names)
    log = read_log(data, states=states, ports=ports, outputs=outputs, columns=columns, gaps=gaps)
    notes = list(log.notes)
    if method in ("iv", "oe") and not problem.has_dynamics:
        raise IdentificationError(f"method: {method!r} simulates the model, but {problem.name!r} has no dynamics; "
                                  "give dynamics= (or a model file's `dynamics`) or use method='ls'")
    if not problem.has_dynamics:
        notes.append(f"power balance {problem.verification}: the estimate assumes the model is right")
    F = as_filter(filter) if filter is not None else default_filter(log.t, log.x)
    problem.set_filter(F)
    t, x, u_p, y_p = log.t, log.x, log.u_p, log.y_p
    sigma = noise_std(x)
    steps = []
    Y, Omega = regression_from_log(problem, t, x, u_p, y_p)
    fit = least_squares_G(Y, Omega)
    rel_residual = float(np.sqrt(np.mean(fit.residuals ** 2) / max(np.mean(Y ** 2), 1e-300)))
    by_differences = bool(np.all(sigma <= NOISE_FREE * np.maximum(np.std(x, axis=0), 1e-300)))
    clean = rel_residual <= NOISE_FREE or by_differences
    chosen = method
    if method == "auto":
        chosen = "oe" if (problem.has_dynamics and not clean) else "ls"
    why = {"oe": "the model has dynamics: output error (consistent under white measurement noise) started from "
                 "instrumental variables started from PBEP least squares",
           "iv": "asked for: PBEP least squares, then iterated instrumental variables",
           "ls": "PBEP least squares" + (
               f" (the log is noise-free: the regression residual is {rel_residual:.2g} of Y, and the regression "
               "is then exact)" if clean and method == "auto" else
               "" if problem.has_dynamics else
               " (the model has no dynamics: instruments and output error need them)")}
    if not np.any(np.abs(Omega) > 0.0):
        raise IdentificationError(f"data: the regressor Omega is zero over the whole log (a log without motion or "
                                  f"input?): nothing identifies {list(problem.params)}; excite the system")
    gscale = np.maximum(np.abs(fit.G), 1e-12 * max(1.0, float(np.max(np.abs(fit.G)))))
    weak_G, sv_G, worst_G = _unidentified(fit.info, gscale, list(problem.G_names), IDENTIFIABILITY_TOL)
    theta = second_stage(problem, fit, default_starts(problem, fit))
    steps.append({"step": "least squares", "theta": theta.tolist(), "G": fit.G.tolist()})
    substeps = None
    if chosen in ("iv", "oe"):
        rhs = problem.rhs_kernel()
        substeps = choose_substeps(rhs, t, x, u_p, theta)
        for it in range(iv_iterations):
            try:
                Z, _, dY, dOmega = instruments(problem, t, u_p, x[0], theta, substeps, sigma=sigma, hold=hold)
            except SimulationError as exc:
                notes.append(f"instrumental variables stopped at iteration {it + 1}: {exc}")
                break
            fit_iv = instrumental_G(Y, Omega, Z) if dY is None else instrumental_G(Y - dY, Omega - dOmega, Z)
            new = second_stage(problem, fit_iv, [theta])
            change = float(np.max(np.abs(new - theta) / np.maximum(np.abs(theta), 1e-12)))
            theta, fit = new, fit_iv
            steps.append({"step": f"instrumental variables {it + 1}", "theta": theta.tolist(),
                          "G": fit.G.tolist(), "relative_change": change})
            if change < 1e-7:
                break
    x0 = None
    state_res = None
    x_sim = None
    residual_to_noise = mismatch = None
    if chosen == "oe":
        oe = output_error(problem, t, x, u_p, theta, x[0], sigma, substeps=substeps, fit_x0=fit_x0, hold=hold)
        theta = oe.theta
        cov = oe.cov[:problem.q, :problem.q]
        x0 = pd.Series(oe.x0, index=list(states), name="x0")
        state_res = x - oe.x_sim
        x_sim = oe.x_sim
        residual_to_noise, mismatch = _mismatch(states, state_res, sigma, x)
        if mismatch is not None:
            notes.append(mismatch)
        sigma = oe.sigma
        JtJ = oe.jacobian.T @ oe.jacobian
        q = problem.q
        info = JtJ[:q, :q]
        if fit_x0:   # information on theta once x(0) is fitted too (Schur complement)
            info = info - JtJ[:q, q:] @ np.linalg.pinv(JtJ[q:, q:]) @ JtJ[q:, :q]
        steps.append({"step": "output error", "theta": theta.tolist(), "nfev": oe.nfev, "message": oe.message,
                      "cost": oe.cost})
        JG = problem.G_jacobian(theta)
        G_hat = problem.G(theta)
        G_cov = JG @ cov @ JG.T
    else:
        JG = problem.G_jacobian(theta)
        Wg = np.linalg.pinv(fit.cov)
        info = JG.T @ Wg @ JG
        cov = np.linalg.pinv(info)
        G_hat, G_cov = fit.G, fit.cov
        if chosen == "ls" and not clean:
            notes.append("least squares on noisy data is biased (errors in variables); with dynamics, "
                         "method='oe' removes it")
    tscale = np.maximum(np.abs(theta), 1e-12)
    weak, sv, worst = _unidentified(info, tscale, list(problem.params), IDENTIFIABILITY_TOL)
    if weak:
        desc = "; ".join(f"{w['combination']} (relative information {w['relative_information']:.2g})" for w in weak)
        raise IdentificationError(
            f"identify: the data cannot separate parameter(s) {sorted({p for w in weak for p in w['parameters']})}: "
            f"{desc}. " + (f"But first: {mismatch}" if mismatch is not None else
                           "Fix some of them (constants=), reparameterise, or excite the system more"))
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(cov))):
        raise IdentificationError(f"identify: the estimate is not finite ({theta.tolist()})")
    P = list(problem.params)
    res = {"t": t, "regression": Y - Omega @ G_hat}
    fitdf = {"t": t, "Y": Y, "Omega^T G_hat": Omega @ G_hat}
    if state_res is not None:
        for k, s in enumerate(states):
            res[s] = state_res[:, k]
            fitdf[s] = x[:, k]
            fitdf[f"{s} (simulated)"] = x_sim[:, k]
    excitation = {"G": {"names": list(problem.G_names), "relative_eigenvalues": sv_G, "weak": weak_G,
                        "worst": worst_G, "information": "Omega^T Omega of the PBEP regression"},
                  "theta": {"names": P, "relative_eigenvalues": sv, "weak": weak, "worst": worst,
                            "information": "J^T J of the output error" if chosen == "oe" else
                                           "dG^T cov(G_hat)^-1 dG"}}
    meth = {"name": chosen, "asked": method, "why": why[chosen], "steps": steps,
            "filter": {"num": F.num.tolist(), "den": F.den.tolist()},
            "substeps": substeps, "fit_x0": bool(fit_x0 and chosen == "oe"), "input_hold": input_hold,
            "regression_relative_residual": rel_residual, "residual_to_noise": residual_to_noise}
    return Identification(
        theta=pd.Series(theta, index=P, name="theta"),
        cov=pd.DataFrame(cov, index=P, columns=P),
        G_hat=pd.Series(G_hat, index=list(problem.G_names), name="G_hat"),
        G_cov=pd.DataFrame(G_cov, index=list(problem.G_names), columns=list(problem.G_names)),
        x0=x0, noise=pd.Series(sigma, index=list(states), name="noise_std"), method=meth,
        excitation=excitation, residuals=pd.DataFrame(res).set_index("t"), fit=pd.DataFrame(fitdf).set_index("t"),
        notes=notes, model=problem.name, verification=problem.verification, n_samples=log.n_samples)


def _mismatch(states, state_res, sigma, x) -> tuple[dict, str | None]:
    """``(ratios, message)``: each state's output-error residual (rms) over the noise its fourth differences
    show, and where one exceeds :data:`MISMATCH_RATIO` (and is not numerically zero) the message, also warned
    (:class:`ModelMismatchWarning`); None otherwise."""
    rms = np.sqrt(np.mean(state_res ** 2, axis=0))
    ratio = rms / np.maximum(sigma, 1e-300)
    floor = 10.0 * NOISE_FREE * np.std(x, axis=0)
    off = [k for k in range(len(states)) if ratio[k] > MISMATCH_RATIO and rms[k] > floor[k]]
    msg = None
    if off:
        what = ", ".join(f"{states[k]} {ratio[k]:.3g} times" for k in off)
        msg = (f"the model does not explain the data: the output-error residual of {what} the noise the log's "
               "fourth differences show; check the units (time in seconds?), signs, delays and missing terms "
               "(the estimate and its intervals assume the model is right)")
        warnings.warn(msg, ModelMismatchWarning, stacklevel=user_stacklevel())
    return {s: float(r) for s, r in zip(states, ratio)}, msg
