""":func:`simulate_fast`: checks, the build of a loop's compiled model, the run, and the result."""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from numba.core.errors import NumbaExperimentalFeatureWarning

from .._validation import (
    integer_arg,
    max_step_arg,
    nonnegative_scalar,
    output_times,
    positive_scalar,
    reject_unknown,
    tolerance_arg,
)
from ..control import CertaintyEquivalentController, DynamicController
from ..estimators.base import AbstractEstimator
from ..estimators.gd import GDEstimator, NormalizedGDEstimator
from ..estimators.gradient import GradientEstimator
from ..loop import ClosedLoop
from ..model import Plant
from ..regression import PBEP, FilteredRegression, StandardLRE
from ..results import SimulationResult, assemble_result, cut_at_nonfinite
from . import prebuild
from .codegen import _as_dispatcher, _probe
from .controller import controller_key
from .driver import _driver
from .layout import (
    KOUT,
    NCORR,
    NFEV,
    NJEV,
    NLU,
    NREJ,
    NSTEPS,
    STATUS,
    Dims,
    Opts,
    Outputs,
    Tableau,
)
from .model import _assembly_maps, _generate
from .status import _MESSAGES, _NONFINITE, _START_NONFINITE, FastCompileError
from .tableaus import _METHODS, _RADAU_A, _RADAU_C, _RADAU_DD, _RADAU_U1

_DRIVER_CACHE: dict = {}
_PREDICTOR_POINTS = 4  # points of the first-stage predictor (the last collocation polynomial; more extrapolate worse)


def simulate_fast(plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
                  controller: CertaintyEquivalentController | DynamicController, *, theta, x0, t_final: float,
                  sources=None, t_eval=None, n_points: int = 2001, rtol: float | None = None, atol: float | None = None,
                  dt: float | None = None,
                  first_step: float = 1e-5, max_step: float = np.inf, min_step: float = 1e-12,
                  corr_tol: float = 0.3, method: str = "rodas5p", max_steps: int = 10_000_000,
                  scheme: str = "auto", theta_true_estimate=None, settings: dict | None = None,
                  **kwargs) -> SimulationResult:
    """Simulate the adaptive closed loop with the compiled partitioned scheme (see the module docstring).

    Same inputs and result as :func:`powerbalance.simulate`; the integrator
    options differ.

    Parameters
    ----------
    plant, regression, estimator, controller
        The layers (``PBEP`` or ``StandardLRE``; ``GDEstimator`` or
        ``GradientEstimator``; a static or a dynamic certainty-equivalent
        controller); their functions must be numba-compilable.
        The estimator starts from its current state and is not modified. The
        states ``xc`` of a :class:`~powerbalance.control.DynamicController`
        (remark P1) are integrated in the smooth block with the plant's and
        returned as ``result.xc``, named in ``settings["names"]["xc"]``.
    theta : array_like (q,)
        True plant parameters.
    x0 : array_like (n,)
    t_final : float > 0
    sources : callable ``t -> (n_p - m,)`` (compilable) or array_like, optional
    t_eval : array_like, optional
        Output times (finite, strictly increasing, from 0, at most ``t_final``);
        default ``n_points`` (an integer >= 2) equally spaced on ``[0, t_final]``.
    rtol, atol : float, optional
        Tolerances of the local error estimates (smooth block, first stage and
        the prediction of the first stage inside a step), on every state
        component. Defaults: ``3e-7, 3e-9`` (G+D, normalised G+D, gradient), ``1.5e-7, 1.5e-9``
        (LS+D, DREM partitioned), ``3e-8, 3e-10`` for LS+D, DREM in the block
        (whose Jacobian leaves out the first stage's effect on ``theta_hat``).
        They give ``|theta_hat - ref| < 5e-7`` and ``|x - ref| < 1e-5`` on the
        paper's circuit (BENCHMARKS.md).
    dt : float, optional
        Fixed step instead of error control (the outputs are interpolated as
        in the adaptive mode). Both methods are L-stable for linear problems, but
        the loop is nonlinear: a fixed ``dt`` too large for its transients can make
        the Newton iterations fail and the run end non-finite (measured on the
        circuit: ``dt = 0.02`` runs, ``dt = 0.1`` fails); the coupling of the two blocks
        makes the error third order in ``dt``. Prefer the adaptive mode.
    first_step, max_step, min_step : float
        Step-size bounds of the adaptive mode.
    corr_tol : float
        Redo a smooth step with the new first-stage polynomial when the
        prediction error exceeds ``corr_tol`` times the tolerance.
    method : {"rodas5p", "rodas4", "ros34pw2"}
        Rosenbrock method of the smooth block.
    max_steps : int
    scheme : {"auto", "partitioned", "block"}
        Where the estimator's first stage is integrated: ``"partitioned"`` -- its
        own collocation step outside the Rosenbrock block, driven by the
        interpolated signals (G+D always; LS+D and DREM through
        ``compiled_field().first_step``), ``"block"`` -- the whole estimator
        state inside the block (the gradient always; LS+D, DREM on request).
        ``"auto"``: partitioned where the estimator offers it.
    theta_true_estimate : array_like, optional
        True value of what the estimator estimates, stored in the result.
    settings : dict, optional
        Merged into ``result.settings``.

    Returns
    -------
    SimulationResult
        ``engine="fast"``; ``nsteps`` accepted steps, ``nfev`` evaluations of the
        smooth block's field (finite-difference columns included), ``njev``
        Jacobians, ``nlu`` factorisations; ``settings`` records the method,
        tolerances, step sizes used, rejected and corrected steps, build and run
        times. ``status < 0`` with a message if the run stopped early (state or
        signals non-finite, step size too small, ``max_steps``, an exception in
        a user function); the outputs then end at the last output time reached
        and never contain NaN. When the step size collapsed on a non-finite
        field (status -1) the message names the signal where it can be told
        from the last accepted ``(x, estimate)`` (``u (controller output)``,
        ``sources``, ``y_p``, ``plant f``/``g``), else "non-finite state or
        estimate", and the time; ``result.nonfinite`` holds both.

        All options (tolerances, step bounds, ``n_points``, ``t_eval``,
        ``max_steps``, ``method``) are checked before anything is compiled, and
        the signals at t = 0 must be finite (``ValueError`` naming the signal).

    Raises
    ------
    FastCompileError
        A user function cannot be compiled by numba (the message names it), or
        an estimator / regression type is not supported.
    """
    reject_unknown("simulate_fast", kwargs)
    t_final = _positive("t_final", t_final)
    fs, field = scheme_of(estimator, scheme)
    gd = fs != 0
    rtol_default = {0: 3e-8 if field is not None else 3e-7, 1: 3e-7, 2: 1.5e-7, 3: 3e-7}[fs]
    rtol = _positive("rtol", rtol_default if rtol is None else rtol, tolerance_arg)
    atol = _positive("atol", rtol_default * 1e-2 if atol is None else atol, tolerance_arg)
    first_step = _positive("first_step", first_step)
    max_step = math.inf if type(max_step) is float and max_step == math.inf else max_step_arg(max_step)
    min_step = nonnegative_scalar("min_step", min_step)
    corr_tol = _positive("corr_tol", corr_tol)
    if dt is not None:
        dt = positive_scalar("dt", dt)
    max_steps = max_steps if type(max_steps) is int and max_steps >= 1 else integer_arg("max_steps", max_steps, 1)
    if not isinstance(method, str) or method not in _METHODS:
        raise ValueError(f"method: expected one of {sorted(_METHODS)}, got {method!r}")
    tab = _METHODS[method]
    t_eval = _output_grid(t_eval, n_points, t_final)
    if not isinstance(controller, (CertaintyEquivalentController, DynamicController)):
        raise FastCompileError(f"engine='fast': controller: an input of type {type(controller).__name__} (open "
                               "loop) is not implemented in the compiled loop; use engine='scipy'")
    proj = _projection(estimator)
    prebuild.start(fs)   # the driver is compiled in this call: a second process compiles kernels from here on
    loop = ClosedLoop(plant, regression, estimator, controller, theta=theta, sources=sources)
    e0 = estimator.state
    est0 = estimator.output(e0).copy()
    key = _build_key(plant, regression, estimator, controller, sources, est0, gd, field, fs,
                     0 if proj is None else proj.size)
    # The run checks the field at t = 0 (Opts.check_start); the Python check, which names a bad signal, runs only
    # if the run stops there (:func:`_run`): the same errors, ~0.1 ms less a call, and no compile of the
    # estimator's Python-side kernels (4-6 s when they are not in numba's cache: on the critical path of a first
    # compile, and after an engine="fast" run on a fresh install, in the next process's first call).
    s0 = loop.start(x0, check_field=False)

    t_build = time.perf_counter()
    funcs, L, info = _build(key, plant, regression, estimator, controller, sources, est0, s0[:plant.n], loop.theta,
                            gd, field, fs, 0 if proj is None else proj.size)
    t_build = time.perf_counter() - t_build
    y0, b0, P, z_size = _initial_state(loop, sources, s0, e0, est0, L, info, field, fs, proj)
    dims = Dims(n=L.n, nz=L.nz, ne=L.ne, nb=L.nb, p=L.p, q=L.q, m=L.m, my=L.my, q_used=L.q_used, nch=L.nch,
                r=L.r, max_steps=max_steps, o_u=L.o_u, o_thu=L.o_thu, o_Y=L.o_Y, o_Om=L.o_Om, o_v=L.o_v,
                nv=L.nch_full, o_est=L.o_est, o_A=L.o_A, fs=fs, o_out=L.o_out)
    dims = Dims(*(int(v) for v in dims))
    opts = Opts(gam=float(tab.gamma), rtol=float(rtol), atol=float(atol), h_first=float(first_step),
                h_max=float(min(max_step, t_final)), h_min=float(min_step), dt_fixed=0.0 if dt is None else float(dt),
                corr_tol=float(corr_tol), U1=float(_RADAU_U1), expo=1.0 / (tab.order_err + 1),
                autonomous=bool(info["autonomous"]), n_pred_max=_PREDICTOR_POINTS, check_start=True,
                refresh_first_stage=fs != 2)
    N = t_eval.size
    out = Outputs(t_eval=t_eval, t=np.zeros(N), x=np.zeros((N, L.n)), u=np.zeros((N, L.m)),
                  est=np.zeros((N, est0.size if gd else L.ne)), thu=np.zeros((N, L.q_used)), delta=np.zeros(N),
                  y=np.zeros((N, L.my)), om=np.zeros((N, L.p * L.my)), counters=np.zeros(8, dtype=np.int64),
                  fstate=np.zeros(3 + y0.size))     # t, h_min and h_max used, the last accepted smooth state
    prebuild.finish()
    t_run = time.perf_counter()
    status, error = _run(loop, x0, (y0, b0, P, L.nW, dims, opts, _tableau(tab), out, funcs["model"], L.ch_src))
    t_run = time.perf_counter() - t_run
    sl, status, message, nonfinite = _outcome(out, status, error, loop, estimator, gd, z_size, min_step, max_steps)
    n, n_c = plant.n, loop.nc
    if field is not None and not gd:     # the estimator's whole state was integrated: report its estimate
        sl["est"] = sl["est"][:, L.o_out:]
    c = out.counters
    settings = dict(settings or {}, engine="fast",
                    method=(f"{tab.name} (x, {'xc, ' if n_c else ''}z, estimate) + Radau IIA (first stage)" if gd
                            else tab.name),
                    scheme=("partitioned" if gd else "block") + f" ({type(estimator).__name__})",
                    rtol=rtol, atol=atol, dt=dt, first_step=first_step, max_step=max_step, min_step=min_step,
                    corr_tol=corr_tol, h_min_used=float(out.fstate[1]) if np.isfinite(out.fstate[1]) else None,
                    h_max_used=float(out.fstate[2]), n_rejected=int(c[NREJ]), n_corrected=int(c[NCORR]),
                    build_seconds=t_build, run_seconds=t_run)
    return assemble_result(
        loop, sl["t"], x=sl["x"][:, :n].copy() if n_c else sl["x"], u=sl["u"], theta_hat=sl["est"],
        theta_used=sl["thu"], delta=sl["delta"] if gd or field is not None else None, y=sl["y"],
        omega=sl["om"].reshape(-1, L.p, L.my), xc=sl["x"][:, n:].copy() if n_c else None, settings=settings,
        theta_true=theta_true_estimate, status=status, message=message, nfev=int(c[NFEV]), njev=int(c[NJEV]),
        nlu=int(c[NLU]), nsteps=int(c[NSTEPS]), engine="fast", nonfinite=nonfinite)


def _positive(name, value, check=positive_scalar):
    """``check(name, value)`` (a finite value > 0 as a float), at once for a plain finite float > 0."""
    if type(value) is float and 0.0 < value < math.inf:
        return value
    return check(name, value)


_GRIDS: dict = {}       # (t_final, n_points) -> the default output grid (never written: read by the loop only)


def _output_grid(t_eval, n_points, t_final):
    """:func:`.._validation.output_times` from 0, C-contiguous; the default grid of ``n_points`` built once."""
    if t_eval is not None or type(n_points) is not int or n_points < 2:
        return np.ascontiguousarray(output_times(t_eval, n_points, t_final, from_zero=True))
    grid = _GRIDS.get((t_final, n_points))
    if grid is None:
        if len(_GRIDS) > 64:
            _GRIDS.clear()
        grid = _GRIDS[(t_final, n_points)] = np.linspace(0.0, t_final, n_points)
    return grid


def _run(loop, x0, args):
    """Run the compiled loop on ``args`` (those of :func:`.driver._driver`'s ``run``, ``W`` by its size);
    ``(status, error)``, ``error`` an arithmetic or value error raised inside (status ``_NONFINITE``).

    With ``opts.check_start`` (the Python check of the field at t = 0 was skipped, see :func:`simulate_fast`),
    a run that stops before its first step runs that check (``ClosedLoop.start``), which raises the error
    naming the signal; a run that the start check stopped but Python finds finite runs again without it.
    """
    y0, b0, P, nW, dims, opts, tab, out, model, ch_src = args
    error = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)  # first-class functions, see _driver
            _driver()(y0, b0, P, np.zeros(nW), dims, opts, tab, out, model, ch_src)
        status = int(out.counters[STATUS])
    except (ArithmeticError, ValueError) as exc:  # e.g. ZeroDivisionError raised in a user function
        error = exc
        status = _NONFINITE
    except Exception:
        if opts.check_start and out.counters[NSTEPS] == 0:
            loop.start(x0)
        raise
    if opts.check_start and out.counters[NSTEPS] == 0 and (status < 0 or error is not None):
        loop.start(x0)
        if status == _START_NONFINITE:
            return _run(loop, x0, args[:5] + (opts._replace(check_start=False),) + args[6:])
    return status, error


def scheme_of(estimator, scheme: str = "auto"):
    """``(fs, field)``: where the estimator's first stage runs (``Dims.fs``: 0 in the Rosenbrock block, 1 G+D's
    Radau step, 2 the estimator's own step, 3 normalised G+D's) and its compiled faces, if any."""
    if scheme not in ("auto", "partitioned", "block"):
        raise ValueError(f"scheme: expected 'auto', 'partitioned' or 'block', got {scheme!r}")
    if isinstance(estimator, (GDEstimator, NormalizedGDEstimator)):
        if scheme == "block":
            raise ValueError("scheme: G+D runs only in the partitioned scheme (its first stage is too stiff for the "
                             "block); use scheme='auto'")
        return (1 if isinstance(estimator, GDEstimator) else 3), None
    if isinstance(estimator, GradientEstimator):
        if scheme == "partitioned":
            raise ValueError("scheme: the gradient estimator has no first stage to partition; use scheme='auto'")
        return 0, None
    try:
        field = estimator.compiled_field()
    except (AttributeError, TypeError) as exc:
        raise FastCompileError(f"engine='fast': estimator of type {type(estimator).__name__} is not supported "
                               f"({exc}); use engine='scipy'") from None
    fs = 2 if field.first_step is not None and scheme != "block" else 0
    if scheme == "partitioned" and fs == 0:
        raise ValueError(f"scheme: {type(estimator).__name__} offers no separate first-stage step; "
                         "use scheme='auto'")
    return fs, field


def _projection(estimator):
    """The compiled form of the estimator's parameter projection (None without one)."""
    if getattr(estimator, "projection", None) is None:
        return None
    try:
        return estimator.compiled_projection()
    except (AttributeError, TypeError) as exc:
        raise FastCompileError(f"engine='fast': the estimator's parameter projection is not implemented in the "
                               f"compiled loop ({exc}); use engine='scipy', a Box or projection=None") from None


def _initial_state(loop, sources, s0, e0, est0, L, info, field, fs, proj):
    """``(y0, b0, P, nz)``: the smooth block's and the first stage's initial states, the constants of the
    generated model (:func:`.model._generate` lays them out) and the size of the integrated filter state."""
    regression, estimator = loop.regression, loop.estimator
    n = loop.plant.n
    x0 = s0[:n]
    xc0 = loop.controller_state(s0)             # empty for a static controller
    Z0 = s0[n:n + regression.n_states].reshape(L.r, L.nch_full)
    z0 = np.ascontiguousarray(Z0[:, L.ch_src].T).ravel()          # channel-major
    if fs != 0:
        b0 = e0[:L.nb].copy()
        y0 = np.concatenate([x0, xc0, z0, est0])
    else:
        b0 = np.zeros(1)
        y0 = np.concatenate([x0, xc0, z0, e0])
    F = regression.filter
    r = L.r
    P = np.zeros(L.nP)
    P[L.o_theta:L.o_theta + L.q_pl] = loop.theta
    if L.nE:
        P[L.o_E:L.o_E + L.nE] = info["E0"] if not callable(sources) else 0.0
    P[L.o_A:L.o_A + r * r] = np.asarray(F.A, dtype=float).ravel()
    P[L.o_B:L.o_B + r] = F.B
    P[L.o_C:L.o_C + r] = F.C
    if fs == 1 or fs == 3:
        P[L.o_est:L.o_est + estimator.constants.size] = estimator.constants
    elif field is not None:
        P[L.o_est:L.o_est + field[2].size] = field[2]
    else:
        P[L.o_est:L.o_est + 2] = (0.0, estimator.gamma)
    if proj is not None:
        P[L.o_proj:L.o_proj + proj.size] = proj
    return y0, b0, P, z0.size


def _tableau(tab) -> Tableau:
    """The named constants of a Rosenbrock method (:mod:`.tableaus`) and of Radau IIA for the driver."""
    c = np.ascontiguousarray
    return Tableau(a=c(tab.a, dtype=float), C=c(tab.C, dtype=float), m=c(tab.m, dtype=float),
                   e=c(tab.e, dtype=float), c=c(tab.c, dtype=float), d=c(tab.d, dtype=float),
                   H=c(tab.H, dtype=float), radau_c=_RADAU_C, radau_a=_RADAU_A, radau_dd=_RADAU_DD)


def _outcome(out, status, error, loop, estimator, gd, nz, min_step, max_steps):
    """``(rows, status, message, nonfinite)``: the output rows the run reached, ending at the last finite one,
    the final status, its message and the diagnosis of a non-finite stop."""
    k = int(out.counters[KOUT])
    t_out = out.t
    nonfinite = None
    if error is not None:
        message = (f"stopped: {type(error).__name__} raised inside the compiled loop ({error}); "
                   f"outputs end at t = {t_out[max(k - 1, 0)]:.6g}")
    elif status == _NONFINITE:
        nonfinite = _diagnose_nonfinite(loop, estimator, gd, out.fstate, loop.plant.n, loop.nc, nz, min_step)
        what = (f"{nonfinite['signal']} became non-finite (NaN or inf)" if nonfinite["signal"] != _UNKNOWN
                else f"non-finite {_UNKNOWN} (NaN or inf)")
        message = (f"stopped: {what} at t = {nonfinite['t']:.6g} (the step size collapsed there); "
                   f"outputs end at t = {t_out[max(k - 1, 0)]:.6g}, the last output time before it")
    else:
        message = _MESSAGES[status].format(t=out.fstate[0], hmin=min_step, max_steps=max_steps)
    sl = {key: getattr(out, key)[:k] for key in ("x", "u", "est", "thu", "y", "om", "t", "delta")}
    sl, first = cut_at_nonfinite(sl, unchecked=("t",))
    if first is not None:
        k = first[1]
        status = min(status, _NONFINITE)
        if error is None and nonfinite is None and status == _NONFINITE:
            message = _MESSAGES[_NONFINITE].format(t=sl["t"][-1] if k else 0.0)
            nonfinite = dict(signal="state or estimate", t=float(sl["t"][-1]) if k else 0.0,
                             t_last_step=float(sl["t"][-1]) if k else 0.0)
    return sl, status, message, nonfinite


_UNKNOWN = "state or estimate (or the regression signals Y, Omega)"


def _diagnose_nonfinite(loop: ClosedLoop, estimator, gd: bool, fstate, n: int, n_c: int, nz: int,
                        min_step: float) -> dict:
    """Which signal made the compiled loop's step collapse just after its last accepted time ``fstate[0]``.

    The kernel only knows that the field of the trial steps was non-finite for every step size down to
    ``min_step``; the signals that can be computed from ``(x, xc, estimate)`` alone (``u``, sources, ``y_p``,
    the plant field, a dynamic controller's field) are evaluated at the last accepted state and just after
    it (the last step sizes tried, ``x`` frozen and Euler-extrapolated, ``xc`` frozen); when none is
    non-finite there the state, the estimate or the regression signals are blamed together.
    """
    t = float(fstate[0])
    a = np.asarray(fstate[3:], dtype=float)
    x = a[:n]
    xc = a[n:n + n_c] if n_c else None
    tail = a[n + n_c + nz:]
    found = None
    try:
        estimate = tail if gd else np.asarray(estimator.output(tail), dtype=float)
        found = loop.first_nonfinite(t, x, estimate, xc)
        if found is None:
            _, u_p = loop._controls(t, x, estimate, xc)
            dx = loop.dynamics(t, x, u_p)
            # the step sizes the kernel tried last (it gave up below min_step, reducing by at most 5x) up to
            # the time increment of its finite-difference Jacobian, at the last state and its Euler extrapolation
            dl = 1.4901161193847656e-08 * max(abs(t), 1e-3)
            h, hs = max(min_step, 4.0 * np.finfo(float).eps * max(1.0, abs(t))), []
            while h < 2.0 * dl:
                hs.append(h)
                h *= 5.0
            for h in sorted(hs + [dl]):
                for xk in (x, x + h * dx):
                    found = loop.first_nonfinite(t + h, xk, estimate, xc)
                    if found is not None:
                        break
                if found is not None:
                    break
    except Exception:   # the diagnosis must not mask the failure (a user function refusing the probe)
        found = None
    if found is None:
        found = _UNKNOWN
    return dict(signal=found, t=t, t_last_step=t)


def _regression_key(regression):
    if isinstance(regression, PBEP):
        pb = regression.power_balance
        return ("pbep", tuple((t.name, t.phi, t.G, t.size, t.sign, t.highpass, t.args) for t in pb.terms),
                tuple(pb.known_terms), pb.b_S, pb.combined_form)
    if isinstance(regression, StandardLRE):
        return ("lre", regression.w_f, regression.b_f, regression.phi_g, regression.B_g, regression.n,
                regression.n_p, regression.n_w)
    return ("other", id(regression))


def _build_key(plant, regression, estimator, controller, sources, est0, gd, field=None, fs=None, n_proj=0):
    """The key of a loop's model in ``_DRIVER_CACHE``: the identity of the user's functions and the structure."""
    G = estimator.G if gd or field is not None else None
    kernels = None if field is None else (field.field, field.mix, field.params.size, field.n1, field.first_step)
    src_key = sources if callable(sources) else ("const", None if sources is None else np.size(sources))
    return (plant.f, plant.g, plant.h, plant.j, plant.n, plant.m, plant.n_p, plant.q, controller_key(controller),
            src_key, _regression_key(regression), regression.filter.order,
            regression.n_low, regression.n_high, regression.p, regression.m, G, gd, est0.size, estimator.p, kernels,
            fs, n_proj)


def _build(key, plant, regression, estimator, controller, sources, est0, x0, theta, gd, field=None, fs=None,
           n_proj=0):
    """Generated and compiled model code, cached on ``key`` (:func:`_build_key`)."""
    G = estimator.G if gd or field is not None else None
    hit = _DRIVER_CACHE.get(key)
    if hit is None:
        Om_map, Y_map = _assembly_maps(regression)
        G_disp = None
        if G is not None:
            G_disp = _as_dispatcher("G", G)
            _probe("G", G_disp, (est0.copy(),))
        hit = _generate(plant, regression, controller, sources, est0, x0, theta, gd, G_disp, Om_map, Y_map, field,
                        estimator.constants.size if fs == 3 else None, n_proj)
        _DRIVER_CACHE[key] = hit
    funcs, L, info = hit
    info = dict(info)
    if plant.n_sources and not callable(sources):
        info["E0"] = np.asarray(sources, dtype=float).reshape(plant.n_sources)
    return funcs, L, info
