"""Compiled closed-loop simulation that exploits the loop's structure (``engine="fast"``).

The adaptive loop of Proposition 3 splits into two blocks:

* the *smooth block* ``a = (x, z, theta_hat)``: plant, regression filters and
  the second stage of G+D (eq. (thet)). It is stiff with the paper's gains
  (closed-loop plant modes near -7.3e3 1/s next to -0.46 1/s), but small;
* the *first stage* ``b = (theta_g, Phi)`` of G+D (eqs. (thegt), (phit)): a
  linear ODE ``b' = A(t) b + f(t)`` with ``A = -gamma_g Omega Omega^T``,
  ``f = gamma_g Omega Y``, rates ``gamma_g |Omega|^2`` up to ~5e6 1/s, whose
  stiff direction turns with ``Omega``.

Each step of :func:`simulate_fast` (G+D) does

1. a step of ``a`` with an L-stable, stiffly accurate Rosenbrock method
   (default Rodas5P, order 5 with an embedded order-4 estimate; Rodas4 and the
   W-method ROS34PW2 are available). ``theta_hat``'s field needs ``Delta`` and
   ``calY`` inside the step: they are extrapolated from the first stage's
   collocation polynomial of the previous step, and the step is redone with
   the new polynomial when the prediction error, measured on ``theta_hat``'s
   field at the end of the step, exceeds ``corr_tol`` times the tolerance
   (predictor-corrector coupling);
2. a step of ``b`` with the 3-stage Radau IIA collocation method (order 5,
   stiffly accurate), reduced to a ``3m x 3m`` solve because ``A`` has rank
   ``m``, with the RADAU5 error estimate. ``(Y, Omega)`` at the collocation
   nodes come from the quintic Hermite interpolant of the *signals* through
   the last three accepted points (values and exact time derivatives), never
   from interpolated states: the interpolation is linear in the signals, so
   ``Y = Omega^T G(theta)`` holds at the nodes as well as at the points, and
   Radau IIA -- a linear method applied alike to ``theta_g`` and to the columns
   of ``Phi`` -- keeps ``theta_g - Phi theta_g0 = (I - Phi) G(theta)``, the
   identity that makes G+D converge, while following the turning stiff
   direction to high order.

Outputs between steps come from the Rosenbrock method's continuous extension
(``x``, ``theta_hat``, and ``u`` recomputed from them), the signals' Hermite
interpolant (``Y``, ``Omega``) and the collocation polynomial (``Delta``).
For the gradient estimator (eq. (graest)) the estimate is part of ``a`` and
each step is a single Rosenbrock step of the whole loop.

Every other mixing estimator (LS+D, DREM) gives the engine its compiled
faces (:meth:`~powerbalance.estimators.mixing.MixingEstimator.compiled_field`):
its first stage is then partitioned like G+D's, with the estimator's own
collocation step (:func:`powerbalance.estimators._fields.information_first_step`:
the first stages of LS+D and DREM are linear with a constant Jacobian, so the
Radau IIA step is a weighted quadrature of the interpolated signals) and
mixing (ops 8 and 7 of the generated model), or, with ``scheme="block"``,
the whole estimator state rides in the Rosenbrock block (measured on the
circuit: 226 steps, 1.9 ms partitioned against 2080 steps, 36 ms in the block
for the same accuracy; BENCHMARKS.md).

Why not the held-``(Y, Omega)`` exact step of :mod:`powerbalance.linalg`? It is
exact for a sampled-data loop, but as an integrator of the continuous-time
G+D it is only first-order accurate where ``gamma_g |Omega|^2 h >> 1`` and
``Omega`` turns: each step projects out the current ``Omega`` direction, which
shrinks the transported part of ``Phi`` by ``cos(angle turned)`` per step, an
error ``~ h * int |d(Omega/|Omega|)/dt|^2 dt / 2`` (measured on the paper's
circuit: 5e-4 in ``Delta`` at ``h = 1e-3``, first order). Those kernels remain
the sampled-data face (:meth:`AbstractEstimator.update`); here the
continuous-time fields of :mod:`powerbalance.estimators._kernels`
(``mixing``, ``second_stage_field``, ``first_stage_field``) are shared with ``rhs``.

Structure exploited: the filters are linear and nothing upstream depends on
their state, so only the ``n + q`` columns of ``(x, theta_hat)`` (and, for a
time-varying model, of time) of the smooth block's Jacobian are taken by
finite differences, the filter block is exact and, for G+D, the linear
systems are solved block-wise (``(n + q) x (n + q)`` core, ``r x r`` per
filter channel); the first stage's Jacobian is known exactly; structurally
zero or unused filter channels are not integrated.

Compilation: the code that evaluates the model, the filter bank and the
assembly of ``(Y, Omega)`` is generated from the objects' term lists (sizes,
channels and assembly coefficients as literals; gains, filter coefficients
and parameters in a constant array, so changing them does not recompile) and
compiled per model; the driver receives it as first-class functions and is
compiled once and kept in numba's on-disk cache. The plant, power balance or
standard LRE, controller and ``G`` must be numba-compilable (``@njit``
dispatchers, or plain functions numba can compile); one that cannot raises
:class:`FastCompileError` naming it -- use ``engine="scipy"`` for such models.

Allocation and reference counting, the two costs that dominated a step
(measured: a field evaluation of the paper's circuit went from 784 ns to
40 ns, the whole run from ~11 ms to ~2.6 ms): a user function returning a new
array is called through an allocation-free variant that writes into a slice
of the work array (:func:`powerbalance._into.into_variant`, a source rewrite
accepted only where it returns the same values at probe points; other
functions are called as they are), and the integration loop, its kernels and
the generated model are compiled without numba's reference counting
(``_nrt=False``), which otherwise increfs and decrefs every array argument
of every call wherever numba's pruning gives up. Only :func:`_run`, which
allocates the work arrays, counts references. Every user function is
compiled (counted) by the probes before the model is, so none is ever
compiled for the first time from uncounted code (it would inherit the
setting, and fail, if it allocates).
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Callable

import numpy as np
from numba import njit, types
from numba.core.errors import NumbaError, NumbaExperimentalFeatureWarning
from numba.core.registry import CPUDispatcher

from ._gencache import generated_file as _generated_file
from ._into import into_variant
from ._numba_compat import cache_wrapper_address
from ._validation import (integer_arg, max_step_arg, nonnegative_scalar, output_times, positive_scalar,
                          reject_unknown, tolerance_arg)
from .control import CertaintyEquivalentController
from .estimators import _fields
from .estimators import _kernels as K
from .estimators.base import AbstractEstimator
from .estimators.gd import GDEstimator, NormalizedGDEstimator
from .estimators.gradient import GradientEstimator
from .linalg import det_adj_into, det_adj_small_into
from .model import Plant
from .regression import PBEP, FilteredRegression, StandardLRE
from .results import SimulationResult
from .loop import ClosedLoop

__all__ = ["FastCompileError", "simulate_fast", "ROS34PW2", "RODAS4", "RODAS5P"]

# status codes written by the compiled loop
_OK, _NONFINITE, _STEP_TOO_SMALL, _KERNEL_INPUT, _SINGULAR, _MAX_STEPS = 0, -1, -2, -3, -4, -5
_MESSAGES = {
    _OK: "The solver successfully reached the end of the integration interval.",
    _NONFINITE: "stopped: non-finite state or estimate (NaN or inf) at t = {t:.6g}; outputs end at the last finite point",
    _STEP_TOO_SMALL: "stopped: the step size fell below min_step = {hmin:.3g} at t = {t:.6g} (error control cannot be met)",
    _KERNEL_INPUT: "stopped: the regression signals (Y, Omega) became non-finite near t = {t:.6g}",
    _SINGULAR: "stopped: singular iteration matrix at t = {t:.6g}",
    _MAX_STEPS: "stopped: max_steps = {max_steps} steps taken before t_final (last t = {t:.6g})",
}


#: Decorator of the generic compiled kernels (no user code inside): cached on disk; numpy's error
#: model (a division by zero gives inf/NaN, caught by the finiteness checks, instead of a branch
#: raising ZeroDivisionError at every division).
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}   # no 'nnan'/'ninf': the finiteness checks must stay
_kernel = njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
#: Decorator of the kernels called per step or per stage, which allocate nothing: compiled without numba's
#: reference counting (``_nrt=False``). With it, every array argument is incref'd on entry and decref'd on
#: exit wherever numba's pruning pass gives up -- two atomic calls per array per call, measured at ~70 ns for
#: a call passing five arrays, more than the work of most of these kernels.
_hot = njit(cache=True, error_model="numpy", fastmath=_FASTMATH, _nrt=False)
#: Decorator of the small helpers called per stage or per output: inlined into their callers at numba IR
#: level (measured: a call passing array views costs ~0.1 us, more than a 1x1 or 4x4 solve itself).
_inline = njit(error_model="numpy", fastmath=_FASTMATH, inline="always")


class FastCompileError(TypeError):
    """A user function (or object) cannot be compiled for ``engine="fast"``."""


# ----------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------
class _RosenbrockTableau:
    """Coefficients of a Rosenbrock(-W) method in the transformed form of Hairer & Wanner (IV.7, (7.4')).

    ``(I/(h gamma) - J) u_i = f(t + c_i h, y + sum_j a_ij u_j) + sum_j (C_ij / h) u_j + d_i h f_t``,
    ``y1 = y + sum_i m_i u_i``; the local error estimate is ``sum_i e_i u_i``
    (of order ``order_err + 1``).
    """

    def __init__(self, name, order, order_err, gamma, a, C, m, e, c, d, H=None, w_method=False):
        self.name, self.order, self.order_err, self.gamma = name, order, order_err, float(gamma)
        # dense output y(s) = (1-s) y0 + s (y1 + (1-s)(k_1 + s (k_2 + s k_3 ...))), k_j = sum_i H[j, i] u_i;
        # no H: cubic Hermite from y0, y1 and the fields at both ends
        self.H = np.zeros((0, len(m))) if H is None else np.asarray(H, dtype=float)
        self.a, self.C = np.asarray(a, dtype=float), np.asarray(C, dtype=float)
        self.m, self.e = np.asarray(m, dtype=float), np.asarray(e, dtype=float)
        self.c, self.d = np.asarray(c, dtype=float), np.asarray(d, dtype=float)
        self.stages = self.m.size
        self.w_method = w_method   # any Jacobian approximation keeps the order (informational)

    @classmethod
    def from_standard(cls, name, order, order_err, gamma, alpha, Gamma_lower, b, b_hat, w_method=False):
        """From ``(alpha_ij, gamma_ij, b, b_hat)`` of ``(I - h gamma J) k_i = h f(y + sum alpha_ij k_j) + h J sum gamma_ij k_j``."""
        s = len(b)
        Gam = np.diag(np.full(s, gamma)) + np.asarray(Gamma_lower, dtype=float)
        al = np.asarray(alpha, dtype=float)
        Ginv = np.linalg.inv(Gam)
        b, b_hat = np.asarray(b, dtype=float), np.asarray(b_hat, dtype=float)
        return cls(name, order, order_err, gamma, al @ Ginv, np.diag(1.0 / np.diag(Gam)) - Ginv, b @ Ginv,
                   (b - b_hat) @ Ginv, al.sum(axis=1), Gam.sum(axis=1), w_method=w_method)

    def arrays(self):
        return (self.a, self.C, self.m, self.e, self.c, self.d, self.H)


_G34 = np.zeros((4, 4))
_G34[1, 0] = -0.87173304301691801
_G34[2, 0] = -0.90338057013044082
_G34[2, 1] = 0.054180672388095326
_G34[3, 0] = 0.24212380706095346
_G34[3, 1] = -1.2232505839045147
_G34[3, 2] = 0.54526025533510214
_A34 = np.zeros((4, 4))
_A34[1, 0] = 0.87173304301691801
_A34[2, 0] = 0.84457060015369423
_A34[2, 1] = -0.11299064236484185
_A34[3, 2] = 1.0
#: ROS34PW2 (Rang & Angermann, BIT 45 (2005) 761-787): Rosenbrock-W, 4 stages, order 3(2),
#: L-stable, stiffly accurate; any Jacobian approximation keeps the order.
ROS34PW2 = _RosenbrockTableau.from_standard(
    "ROS34PW2", 3, 2, 0.43586652150845900, _A34, _G34,
    b=[0.24212380706095346, -1.2232505839045147, 1.5452602553351020, 0.43586652150845900],
    b_hat=[0.37810903145819369, -0.096042292212423178, 0.5, 0.21793326075422950], w_method=True,
)


def _rodas4():
    a = np.zeros((6, 6))
    a5 = [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950]
    a[1, 0] = 1.544000000000000
    a[2, :2] = [0.9466785280815826, 0.2557011698983284]
    a[3, :3] = [3.314825187068521, 2.896124015972201, 0.9986419139977817]
    a[4, :4] = a5
    a[5, :5] = a5 + [1.0]
    C = np.zeros((6, 6))
    C[1, 0] = -5.668800000000000
    C[2, :2] = [-2.430093356833875, -0.2063599157091915]
    C[3, :3] = [-0.1073529058151375, -9.594562251023355, -20.47028614809616]
    C[4, :4] = [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160]
    C[5, :5] = [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054]
    H = [[10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662, 0.0],
         [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872, 0.0]]
    return _RosenbrockTableau("Rodas4", 4, 3, 0.25, a, C, a5 + [1.0, 1.0], [0, 0, 0, 0, 0, 1.0],
                              [0, 0.386, 0.21, 0.63, 1.0, 1.0], [0.25, -0.1043, 0.1035, -0.03620000000000023, 0, 0],
                              H=H)


def _rodas5p():
    a = np.zeros((8, 8))
    a6 = [-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946]
    a[1, 0] = 3.0
    a[2, :2] = [2.849394379747939, 0.45842242204463923]
    a[3, :3] = [-6.954028509809101, 2.489845061869568, -10.358996098473584]
    a[4, :4] = [2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641]
    a[5, :5] = a6
    a[6, :6] = a6 + [1.0]
    a[7, :7] = a6 + [1.0, 1.0]
    C = np.zeros((8, 8))
    C[1, 0] = -14.155112264123755
    C[2, :2] = [-17.97296035885952, -2.859693295451294]
    C[3, :3] = [147.12150275711716, -1.41221402718213, 71.68940251302358]
    C[4, :4] = [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306]
    C[5, :5] = [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125, -0.6610691825249471]
    C[6, :6] = [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783, -19.097331116725623,
                -28.087943162872662]
    C[7, :7] = [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047, -40.06618937091002,
                -54.66780262877968, -9.48861652309627]
    return _RosenbrockTableau(
        "Rodas5P", 5, 4, 0.21193756319429014, a, C, a6 + [1.0, 1.0, 1.0], [0, 0, 0, 0, 0, 0, 0, 1.0],
        [0, 0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664, 1.0, 1.0, 1.0],
        [0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734, 2.325825639765069, 0, 0, 0],
        H=[[25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204, 0.524948541321073,
            1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
           [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796, 20.176138334709044,
            15.98066361424651, -6.789040303419874, -6.710236069923372],
           [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643, -52.072871366152654,
            -59.78993625266729, -0.15582684282751913, 4.883087185713722]])


#: Rodas4 (Hairer & Wanner, rodas.f): 6 stages, order 4(3), L-stable, stiffly accurate.
RODAS4 = _rodas4()
#: Rodas5P (Steinebach 2023): 8 stages, order 5(4), L-stable, stiffly accurate.
RODAS5P = _rodas5p()
_METHODS = {"ros34pw2": ROS34PW2, "rodas4": RODAS4, "rodas5p": RODAS5P}

# Radau IIA, 3 stages (order 5), and the error estimate of Hairer & Wanner's RADAU5.
_S6 = np.sqrt(6.0)
_RADAU_C = np.array([(4.0 - _S6) / 10.0, (4.0 + _S6) / 10.0, 1.0])
_RADAU_A = np.array([
    [(88.0 - 7.0 * _S6) / 360.0, (296.0 - 169.0 * _S6) / 1800.0, (-2.0 + 3.0 * _S6) / 225.0],
    [(296.0 + 169.0 * _S6) / 1800.0, (88.0 + 7.0 * _S6) / 360.0, (-2.0 - 3.0 * _S6) / 225.0],
    [(16.0 - _S6) / 36.0, (16.0 + _S6) / 36.0, 1.0 / 9.0],
])
_RADAU_DD = np.array([-(13.0 + 7.0 * _S6) / 3.0, (-13.0 + 7.0 * _S6) / 3.0, -1.0 / 3.0])
_RADAU_U1 = 30.0 / (6.0 + 81.0 ** (1.0 / 3.0) - 9.0 ** (1.0 / 3.0))


# ----------------------------------------------------------------------------
# Build time: compile and probe the user's functions, generate the model code
# ----------------------------------------------------------------------------
def _label(func) -> str:
    py = getattr(func, "py_func", func)
    mod = getattr(py, "__module__", None)
    qn = getattr(py, "__qualname__", None) or type(py).__name__
    return f"{mod}.{qn}" if mod else qn


def _compile_error(name, func, exc) -> FastCompileError:
    lines = [ln.strip() for ln in str(exc).strip().splitlines()]
    detail = next((ln for ln in lines if ln and not ln.startswith("Failed in")), type(exc).__name__)
    return FastCompileError(
        f"engine='fast': {name} ({_label(func)}) cannot be compiled with numba: {detail} "
        f"Make it numba-compilable (e.g. decorate it with @numba.njit and use numpy only), "
        f"or run this model with engine='scipy' (powerbalance.simulate)."
    )


def _as_dispatcher(name: str, func: Callable):
    if isinstance(func, CPUDispatcher):
        return func
    if not callable(func):
        raise FastCompileError(f"engine='fast': {name}: expected a callable, got {type(func).__name__}")
    try:
        return njit(func)
    except Exception as exc:  # njit refuses some callables outright (classes, builtins)
        raise _compile_error(name, func, exc) from exc


def _probe(name: str, disp, args) -> np.ndarray:
    """Compile ``disp`` for ``args`` by calling it; return its value as an array."""
    try:
        out = disp(*args)
    except NumbaError as exc:
        raise _compile_error(name, disp, exc) from exc
    except Exception as exc:
        raise FastCompileError(
            f"engine='fast': {name} ({_label(disp)}) raised {type(exc).__name__} at the initial point: {exc}"
        ) from exc
    arr = np.asarray(out)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise FastCompileError(f"engine='fast': {name} ({_label(disp)}) returned {arr.dtype}; expected real numbers")
    return arr


def _probes(args: tuple) -> list[tuple]:
    """``args`` and three seeded perturbations of it (the points where a rewritten function is checked)."""
    rng = np.random.default_rng(20261213)
    out = [args]
    for _ in range(3):
        pert = []
        for a in args:
            if isinstance(a, np.ndarray):
                pert.append(a * (1.0 + 0.1 * rng.standard_normal(a.shape)) + 0.5 * rng.standard_normal(a.shape))
            else:
                pert.append(float(a) + abs(rng.standard_normal()))
        out.append(tuple(pert))
    return out


class _Codegen:
    """Source lines of generated functions and the dispatchers they call (as globals)."""

    def __init__(self):
        self.lines: list[str] = []
        self.globals: dict = {"np": np}
        self._names: dict = {}
        self._into: dict = {}
        self._scratch: dict = {}
        self._flat: dict = {}
        self.scratch_size = 0
        #: a call in the generated code returns a new array (no allocation-free variant): the model then
        #: needs numba's reference counting to free it
        self.allocating = False

    def scratch(self, key, size: int) -> int:
        """Offset (from ``_SCR0``, the end of the work array's fixed layout) of a buffer of ``size`` floats."""
        if key not in self._scratch:
            self._scratch[key] = self.scratch_size
            self.scratch_size += int(size)
        return self._scratch[key]

    def buffer(self, key, size: int) -> str:
        """Source of the flat scratch buffer ``key`` of ``size`` floats (a slice of ``_S``, the work array).

        Never reshaped: a ``reshape`` anywhere in the model function costs ~50 ns
        per call of it (measured), more than the allocation it would save.
        """
        o = self.scratch(key, size)
        return f"_S[_SCR0 + {o}:_SCR0 + {o + int(size)}]"

    def ix(self, var: str, *idx: str) -> str:
        """Source of ``var[idx]``, row-major flattened when ``var`` holds a flat buffer of a matrix value."""
        shape = self._flat.get(var)
        if shape is None or len(idx) == 1:
            return f"{var}[{', '.join(idx)}]"
        flat = f"({idx[0]})"
        for i, nk in zip(idx[1:], shape[1:]):
            flat = f"({flat} * {int(nk)} + {i})"
        return f"{var}[{flat}]"

    def value(self, var: str, label: str, disp, args: str, probes, val: np.ndarray, indent: int = 1):
        """Emit ``var = disp(args)``; allocation-free through :func:`~powerbalance._into.into_variant` when it applies.

        ``probes``: argument tuples at which a rewritten variant must agree with ``disp``;
        ``val``: ``disp``'s value at the first of them. Returns True if the call is allocation-free.
        """
        key = id(disp)
        if val.ndim >= 1 and val.size and key not in self._into:
            self._into[key] = into_variant(disp, probes, val.shape)
        into = self._into.get(key)
        self._flat.pop(var, None)
        if into is None:
            self.allocating |= val.ndim >= 1
            self.emit(f"{var} = {self.fn(label, disp)}({args})", indent)
            return False
        if val.ndim > 1:
            self._flat[var] = val.shape
        self.emit(f"{var} = {self.buffer(key, val.size)}", indent)
        self.emit(f"{self.fn(label + '__into', into)}({args}, {var})", indent)
        return True

    def fn(self, label: str, disp) -> str:
        key = id(disp)
        if key not in self._names:
            nm = f"_f{len(self._names)}_{label}"
            self._names[key] = nm
            self.globals[nm] = disp
        return self._names[key]

    def const(self, name: str, value):
        self.globals[name] = value
        return name

    def emit(self, line: str, indent: int = 1):
        self.lines.append("    " * indent + line)

    def copy(self, dst: str, offset, var: str, arr: np.ndarray, sign: float = 1.0, indent: int = 1):
        """``dst[offset + i] = sign * var.ravel()[i]`` for a value shaped like ``arr``."""
        sg = "" if sign == 1.0 else f"{sign!r} * "
        if arr.ndim == 0:
            self.emit(f"{dst}[{offset}] = {sg}{var}", indent)
        elif arr.ndim == 1:
            self.emit(f"for _i in range({arr.shape[0]}):", indent)
            self.emit(f"{dst}[{offset} + _i] = {sg}{var}[_i]", indent + 1)
        elif arr.ndim == 2:
            self.emit(f"for _i in range({arr.shape[0]}):", indent)
            self.emit(f"for _j in range({arr.shape[1]}):", indent + 1)
            self.emit(f"{dst}[{offset} + _i * {arr.shape[1]} + _j] = {sg}{self.ix(var, '_i', '_j')}", indent + 2)
        else:
            raise FastCompileError(f"engine='fast': cannot use a {arr.ndim}-d value here")

    @staticmethod
    def scalar(var: str, arr: np.ndarray) -> str:
        if arr.size != 1:
            raise FastCompileError(f"engine='fast': expected a scalar, got shape {arr.shape}")
        return var if arr.ndim == 0 else f"{var}[{', '.join('0' * arr.ndim)}]"

    def compile(self, names, inline=(), signatures=None):
        """Exec the source; njit the functions in ``names`` (dependency order), eagerly for ``signatures``.

        Without reference counting (see ``_hot``) unless a call in the code
        returns a new array, or the code does not compile so (then with it).

        Every function the code calls must already be compiled, with reference
        counting, for the argument types of the call (float64 scalars and
        contiguous float64 vectors: :func:`_probe` and
        :func:`~powerbalance._into.into_variant` do that): one compiled for the
        first time from code without counting inherits that setting, and if it
        allocates, the failed compile leaves its dispatcher unusable for the
        rest of the process.
        """
        src = "\n".join(self.lines)
        signatures = signatures or {}
        disk = {"on": True}

        def build(nrt):
            # one file (hence one disk-cache entry) per reference-counting setting: numba's cache index does
            # not record it, and code compiled with counting must never be loaded into a dispatcher without it
            text = f"{src}\n# _nrt = {nrt.get('_nrt', True)}\n"
            path = _generated_file(text, self.globals) if disk["on"] else None
            ns = dict(self.globals)
            # numba rebuilds a cached function's environment by importing its module: name a real one
            ns["__name__"] = __name__
            exec(compile(text, path or "<powerbalance.fast generated>", "exec"), ns)
            out = {}
            cache = {"cache": True} if path else {}
            for nm in names:  # the functions share ``ns`` as globals: each sees the others' dispatchers
                if nm in inline:
                    out[nm] = njit(inline="always", **nrt)(ns[nm])
                elif nm in signatures:      # the entry point: cached on disk with the generated file
                    out[nm] = njit(signatures[nm], **nrt, **cache)(ns[nm])
                else:
                    out[nm] = njit(**nrt)(ns[nm])
                ns[nm] = out[nm]
            return out

        def build_any(nrt):
            try:
                return build(nrt)
            except NumbaError:
                raise
            except Exception as exc:   # an unreadable disk-cache entry: compile without the disk cache
                if not disk["on"]:
                    raise
                warnings.warn(f"engine='fast': a cached compiled model could not be loaded "
                              f"({type(exc).__name__}: {exc}); compiling it again", RuntimeWarning, stacklevel=4)
                disk["on"] = False
                return build(nrt)

        if not self.allocating:
            try:
                return build_any({"_nrt": False}), src
            except NumbaError:      # the generated code itself needs reference counting
                pass
        return build_any({}), src


def _b_name(pb, func) -> str:
    for sign, b, args in pb._b_low:
        if b is func:
            return "b_sd" if pb.combined_form else ("b_s" if args == "all" else "b_d")
    return "b"


def _emit_inputs(cg: _Codegen, plant: Plant, regression, x0, up0, yp0, high_only: bool, indent=1):
    """Code filling the filter inputs ``v`` (all channels, or the high-pass ones only).

    The compiled counterpart of ``regression.inputs``; returns the list of
    channels that are structurally zero (absent ``b`` terms).
    """
    n, n_p = plant.n, plant.n_p
    zero: list[int] = []
    x_probes = _probes((x0.copy(),))                 # where the variants of functions of x alone are checked
    if isinstance(regression, PBEP):
        pb = regression.power_balance
        k = 0
        for term in (tm for tm in pb.terms if not tm.highpass):
            if not high_only:
                d = _as_dispatcher(f"phi_{term.name}", term.phi)
                args = (x0.copy(),) if term.args == "x" else (x0.copy(), up0.copy(), yp0.copy())
                val = _probe(f"phi_{term.name}", d, args)
                call = "x" if term.args == "x" else "x, up, yp"
                cg.value("_p", "phi_" + term.name, d, call, _probes(args), val, indent)
                cg.copy("v", k, "_p", val.reshape(term.size), sign=term.sign, indent=indent)
            k += term.size
        if pb._b_low:
            if not high_only:
                cg.emit("_acc = 0.0", indent)
                for sign, func, args in pb._b_low:
                    name = _b_name(pb, func)
                    d = _as_dispatcher(name, func)
                    pargs = (x0.copy(),) if args == "x" else (x0.copy(), up0.copy(), yp0.copy())
                    val = _probe(name, d, pargs)
                    call = "x" if args == "x" else "x, up, yp"
                    cg.value("_bv", name, d, call, _probes(pargs), val, indent)
                    cg.emit(f"_acc += {sign!r} * {cg.scalar('_bv', val)}", indent)
                cg.emit(f"v[{k}] = _acc", indent)
        else:
            zero.append(k)
            if not high_only:
                cg.emit(f"v[{k}] = 0.0", indent)
        k += 1
        for term in (tm for tm in pb.terms if tm.highpass):
            d = _as_dispatcher(f"phi_{term.name}", term.phi)
            val = _probe(f"phi_{term.name}", d, (x0.copy(),))
            cg.value("_p", "phi_" + term.name, d, "x", x_probes, val, indent)
            cg.copy("v", k, "_p", val.reshape(term.size), sign=term.sign, indent=indent)
            k += term.size
        if pb.b_S is not None:
            d = _as_dispatcher("b_S", pb.b_S)
            val = _probe("b_S", d, (x0.copy(),))
            cg.value("_bv", "b_S", d, "x", x_probes, val, indent)
            cg.emit(f"v[{k}] = {cg.scalar('_bv', val)}", indent)
        else:
            zero.append(k)
            cg.emit(f"v[{k}] = 0.0", indent)
    elif isinstance(regression, StandardLRE):
        nw = regression.n_w
        nW = n * nw
        if not high_only:
            d = _as_dispatcher("w_f", regression.w_f)
            val = _probe("w_f", d, (x0.copy(),))
            cg.value("_w", "w_f", d, "x", x_probes, val, indent)
            cg.copy("v", 0, "_w", val.reshape(n, nw), indent=indent)
            if regression.phi_g is not None:
                d = _as_dispatcher("phi_g", regression.phi_g)
                val = _probe("phi_g", d, (x0.copy(),))
                cg.value("_pg", "phi_g", d, "x", x_probes, val, indent)
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"for _k in range({nw}):", indent + 1)
                cg.emit("_s = 0.0", indent + 2)
                cg.emit(f"for _j in range({n_p}):", indent + 2)
                cg.emit(f"_s += {cg.ix('_pg', '_i', '_j', '_k')} * up[_j]", indent + 3)
                cg.emit(f"v[_i * {nw} + _k] += _s", indent + 2)
            if regression.b_f is not None:
                d = _as_dispatcher("b_f", regression.b_f)
                val = _probe("b_f", d, (x0.copy(),))
                cg.value("_bf", "b_f", d, "x", x_probes, val, indent)
                cg.copy("v", nW, "_bf", val.reshape(n), indent=indent)
            else:
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"v[{nW} + _i] = 0.0", indent + 1)
            if regression.B_g is not None:
                d = _as_dispatcher("B_g", regression.B_g)
                val = _probe("B_g", d, (x0.copy(),))
                cg.value("_Bg", "B_g", d, "x", x_probes, val, indent)
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"for _j in range({n_p}):", indent + 1)
                cg.emit(f"v[{nW} + _i] += {cg.ix('_Bg', '_i', '_j')} * up[_j]", indent + 2)
        if regression.b_f is None and regression.B_g is None:
            zero.extend(range(nW, nW + n))
        cg.emit(f"for _i in range({n}):", indent)
        cg.emit(f"v[{nW + n} + _i] = x[_i]", indent + 1)
    else:
        raise FastCompileError(
            f"engine='fast': regression of type {type(regression).__name__} is not supported (PBEP and StandardLRE "
            "are); use engine='scipy'"
        )
    return zero


def _assembly_maps(regression: FilteredRegression):
    """Linear maps ``Omega = A_low F_low + A_high pF_high``, ``Y = B_low F_low + B_high pF_high``.

    Obtained by probing ``regression.assemble`` with unit vectors (it is linear
    by construction), so any assembly the regression defines is reproduced.
    Returns dense matrices over the full channel list ``(low..., high...)``.
    """
    nl, nh = regression.n_low, regression.n_high
    p, my = regression.p, regression.m
    nch = nl + nh
    Om_map = np.zeros((p * my, nch))
    Y_map = np.zeros((my, nch))
    for c in range(nch):
        Fl, Fh = np.zeros(nl), np.zeros(nh)
        if c < nl:
            Fl[c] = 1.0
        else:
            Fh[c - nl] = 1.0
        Y, Om = regression.assemble(Fl, Fh)
        Om_map[:, c] = np.asarray(Om, dtype=float).reshape(p * my)
        Y_map[:, c] = np.asarray(Y, dtype=float).reshape(my)
    rng = np.random.default_rng(0)
    Fl, Fh = rng.standard_normal(nl), rng.standard_normal(nh)
    Y, Om = regression.assemble(Fl, Fh)
    vv = np.concatenate([Fl, Fh])
    if not (np.allclose(np.asarray(Om).reshape(-1), Om_map @ vv, atol=1e-12)
            and np.allclose(np.asarray(Y).reshape(-1), Y_map @ vv, atol=1e-12)):
        raise FastCompileError("engine='fast': regression.assemble is not linear in the filtered signals; "
                               "use engine='scipy'")
    return Om_map, Y_map


class _Layout:
    """Sizes and offsets of the state ``a``, the constants ``P`` and the work array ``W``."""

    def __init__(self, plant, regression, gd, n_est, q_used, ch_src, ch_high, n_params=2, o_out=0, nb=None):
        """``n_est``: size of the estimator state carried in ``a`` (``q`` for G+D, ``p`` for the gradient,
        the whole state for an estimator inside the block); ``n_params``: its constants in ``P`` (G+D: set
        here); ``o_out``: offset of the estimate (what the controller sees) within it; ``nb``: size of
        a partitioned first stage (G+D: ``p + p^2``)."""
        self.n, self.m, self.n_p, self.nE = plant.n, plant.m, plant.n_p, plant.n_sources
        self.q_pl = plant.q
        self.r = regression.filter.order
        self.p, self.my = regression.p, regression.m
        self.nch_full = regression.n_low + regression.n_high
        self.ch_src, self.ch_high = ch_src, ch_high
        self.nch = ch_src.size
        self.nz = self.nch * self.r
        self.gd = gd
        self.q = n_est if gd else 0
        self.ne = n_est                                    # estimate held in a
        self.o_out = o_out
        self.nb = (self.p + self.p ** 2 if nb is None else nb) if gd else 0    # first stage, e.g. (theta_g, Phi)
        self.na = self.n + self.nz + self.ne
        self.q_used = q_used
        o = 0
        self.o_theta = o; o += self.q_pl
        self.o_E = o; o += self.nE
        self.o_A = o; o += self.r * self.r
        self.o_B = o; o += self.r
        self.o_C = o; o += self.r
        self.o_est = o
        o += (2 + self.q * self.p + self.p) if gd and nb is None else n_params
        self.nP = o
        w = 0
        self.o_u = w; w += self.m
        self.o_up = w; w += self.n_p
        self.o_yp = w; w += self.n_p
        self.o_dx = w; w += self.n
        self.o_v = w; w += self.nch_full
        self.o_thu = w; w += q_used
        self.o_Y = w; w += self.my
        self.o_Om = w; w += self.p * self.my
        self.o_F = w; w += self.nch
        self.nW = w


def _generate(plant, regression, controller, sources, est0, x0, theta, gd, G_disp, Om_map, Y_map, field=None,
              n_params=None, n_proj=0):
    """Generate and compile the model, filter and assembly code for these objects.

    Functions (structure as literals, numbers in the constant array ``P``):

    * ``model_eval(t, x, est, theta, E, u, up, yp, dx, v, th_used)`` -- control,
      ports, outputs, plant field and filter inputs (``ClosedLoop.rhs`` up to the filters);
    * ``high_inputs(x, v)`` -- the high-pass filter inputs only;
    * ``plant_rows(t, y, P, W, out)`` -- rows of ``x`` and ``z`` of the smooth block;
    * ``signals(y, out, P, W)`` -- ``F[.]``, ``pF[.]`` and the assembly of ``(Y, Omega)``;
    * ``signals_rate(y, F, P, sd)`` -- ``d/dt (Y, Omega)`` along the field ``F``;
    * ``est_rows(y, P, bd, W, out)`` -- the estimate rows (eq. (thet) with
      ``bd = (Delta, calY)``, eq. (graest), or the whole field of an estimator
      inside the block, ``field = (kernel, mix, params, n1)`` of
      :meth:`~powerbalance.estimators.mixing.MixingEstimator.compiled_field`);
    * ``delta_at(y, P, W, out)`` -- ``Delta`` of the estimator state into ``out[0]``;
    * ``model(op, t, y, P, bd, W, out)`` -- the single entry the driver calls,
      dispatching on ``op`` to the functions above (compiled with an explicit
      signature; the others are inlined into it).
    """
    cg = _Codegen()
    n, m, n_p, nE = plant.n, plant.m, plant.n_p, plant.n_sources
    x0 = np.ascontiguousarray(x0, dtype=float)
    est0 = np.ascontiguousarray(est0, dtype=float)
    theta = np.ascontiguousarray(theta, dtype=float)

    cg.emit("def model_eval(t, x, est, theta, E, u, up, yp, dx, v, th_used, _S):", 0)
    # controller: th_used = recover(est); u = beta(x, th_used, t)
    if controller.recover is not None:
        rec = _as_dispatcher("recover", controller.recover)
        r0 = _probe("recover", rec, (est0.copy(),))
        th_used0 = np.asarray(r0, dtype=float).ravel()
        rec_probes = _probes((est0.copy(),))
        cg.value("_r", "recover", rec, "est", rec_probes, r0)
        cg.copy("th_used", 0, "_r", r0 if r0.ndim <= 1 else r0.ravel())
    else:
        th_used0 = est0.copy()
        cg.emit(f"for _i in range({est0.size}):")
        cg.emit("th_used[_i] = est[_i]", 2)
    beta = _as_dispatcher("beta", controller.beta)
    u0 = _probe("beta", beta, (x0.copy(), th_used0.copy(), 0.0))
    if u0.size != m:
        raise FastCompileError(f"engine='fast': beta returned shape {u0.shape}; expected ({m},)")
    u0_shape = u0 if u0.ndim <= 1 else u0.reshape(m)
    beta_probes = _probes((x0.copy(), th_used0.copy(), 0.0))
    cg.value("_b", "beta", beta, "x, th_used, t", beta_probes, u0_shape)
    cg.copy("u", 0, "_b", u0_shape)
    u0 = np.asarray(u0, dtype=float).reshape(m)
    cg.emit(f"for _i in range({m}):")
    cg.emit("up[_i] = u[_i]", 2)
    # sources E(t): constant (in P) or compiled callable
    if nE:
        if callable(sources):
            src_fn = _as_dispatcher("sources", sources)
            E0 = _probe("sources", src_fn, (0.0,))
            if E0.size != nE:
                raise FastCompileError(f"engine='fast': sources returned shape {E0.shape}; expected ({nE},)")
            cg.value("_E", "sources", src_fn, "t", _probes((0.0,)), E0)
            cg.copy("up", m, "_E", E0 if E0.ndim <= 1 else E0.reshape(nE))
            E0 = np.asarray(E0, dtype=float).reshape(nE)
        else:
            E0 = np.asarray(sources, dtype=float).reshape(nE)
            cg.emit(f"for _i in range({nE}):")
            cg.emit(f"up[{m} + _i] = E[_i]", 2)
    else:
        E0 = np.zeros(0)
    up0 = np.concatenate([u0, E0])
    # outputs y_p = h(x, theta) + j(x, theta) u_p
    xt_probes = _probes((x0.copy(), theta.copy()))    # where the variants of h, j, f, g are checked
    if plant.h is not None:
        h = _as_dispatcher("h", plant.h)
        yp0 = _probe("h", h, (x0.copy(), theta.copy()))
        cg.value("_h", "h", h, "x, theta", xt_probes, yp0)
        cg.copy("yp", 0, "_h", yp0.reshape(n_p))
        yp0 = np.asarray(yp0, dtype=float).reshape(n_p)
    else:
        yp0 = np.zeros(n_p)
        cg.emit(f"for _i in range({n_p}):")
        cg.emit("yp[_i] = 0.0", 2)
    if plant.j is not None:
        j = _as_dispatcher("j", plant.j)
        j0 = _probe("j", j, (x0.copy(), theta.copy()))
        cg.value("_jm", "j", j, "x, theta", xt_probes, j0)
        cg.emit(f"for _i in range({n_p}):")
        cg.emit("_s = 0.0", 2)
        cg.emit(f"for _k in range({n_p}):", 2)
        cg.emit(f"_s += {cg.ix('_jm', '_i', '_k')} * up[_k]", 3)
        cg.emit("yp[_i] += _s", 2)
        yp0 = yp0 + np.asarray(j0, dtype=float).reshape(n_p, n_p) @ up0
    # plant dx = f(x, theta) + g(x, theta) u_p
    f = _as_dispatcher("f", plant.f)
    g = _as_dispatcher("g", plant.g)
    f0 = _probe("f", f, (x0.copy(), theta.copy()))
    g0 = _probe("g", g, (x0.copy(), theta.copy()))
    cg.value("_fx", "f", f, "x, theta", xt_probes, f0)
    cg.value("_gx", "g", g, "x, theta", xt_probes, g0)
    cg.emit(f"for _i in range({n}):")
    cg.emit("_s = _fx[_i]", 2)
    cg.emit(f"for _k in range({n_p}):", 2)
    cg.emit(f"_s += {cg.ix('_gx', '_i', '_k')} * up[_k]", 3)
    cg.emit("dx[_i] = _s", 2)
    zero = _emit_inputs(cg, plant, regression, x0, up0, yp0, high_only=False)
    cg.emit("return")
    cg.emit("", 0)
    cg.emit("def control(t, x, est, u, th_used, _S):", 0)
    if controller.recover is not None:
        cg.value("_r", "recover", rec, "est", rec_probes, r0)
        cg.copy("th_used", 0, "_r", r0 if r0.ndim <= 1 else r0.ravel())
    else:
        cg.emit(f"for _i in range({est0.size}):")
        cg.emit("th_used[_i] = est[_i]", 2)
    cg.value("_b", "beta", beta, "x, th_used, t", beta_probes, u0_shape)
    cg.copy("u", 0, "_b", u0_shape)
    cg.emit("return")
    cg.emit("", 0)
    cg.emit("def high_inputs(x, v, _S):", 0)
    _emit_inputs(cg, plant, regression, x0, up0, yp0, high_only=True)
    cg.emit("return")

    # channels that are integrated: used by the assembly and not structurally zero
    used = (np.any(Om_map != 0.0, axis=0) | np.any(Y_map != 0.0, axis=0))
    used[zero] = False
    ch_src = np.flatnonzero(used).astype(np.int64)
    ch_high = ch_src >= regression.n_low
    pq = regression.p
    if field is None and gd:    # G+D: [gamma_g, gamma, PT, theta_g0]; normalised G+D: then mu
        base = n_params if n_params is not None else 2 + est0.size * pq + pq
        L = _Layout(plant, regression, gd, est0.size, th_used0.size, ch_src, ch_high, n_params=base + n_proj,
                    nb=pq + pq * pq)
    elif field is None:         # gradient: [unused, gamma]
        base = 2
        L = _Layout(plant, regression, gd, est0.size, th_used0.size, ch_src, ch_high, n_params=base + n_proj)
    elif gd:       # partitioned: the estimator's first stage outside the block (ops 7, 8)
        base = field.params.size
        L = _Layout(plant, regression, gd, est0.size, th_used0.size, ch_src, ch_high,
                    n_params=base + n_proj, nb=field.n1)
    else:          # the whole estimator state in the block
        base = field.params.size
        L = _Layout(plant, regression, gd, field.n1 + est0.size, th_used0.size, ch_src, ch_high,
                    n_params=base + n_proj, o_out=field.n1)
    L.o_proj = L.o_est + base               # the projection's constants (compiled_projection) follow
    r, nz, ne = L.r, L.nz, L.ne
    o_e = n + nz + L.o_out                 # the estimate (controller's input) in y

    def sl(name, o, k):
        return f"{name}[{o}:{o + k}]"

    # plant_rows
    cg.emit("", 0)
    cg.emit("def plant_rows(t, y, P, W, out):", 0)
    cg.emit(f"model_eval(t, y[0:{n}], y[{o_e}:{n + nz + ne}], {sl('P', L.o_theta, L.q_pl)}, {sl('P', L.o_E, nE)}, "
            f"{sl('W', L.o_u, m)}, {sl('W', L.o_up, n_p)}, {sl('W', L.o_yp, n_p)}, {sl('W', L.o_dx, n)}, "
            f"{sl('W', L.o_v, L.nch_full)}, {sl('W', L.o_thu, L.q_used)}, W)")
    cg.emit(f"for _i in range({n}):")
    cg.emit(f"out[_i] = W[{L.o_dx} + _i]", 2)
    for c, src in enumerate(ch_src):
        base = n + c * r
        cg.emit(f"_vc = W[{L.o_v + int(src)}]")
        cg.emit(f"for _i in range({r}):")
        cg.emit(f"_s = P[{L.o_B} + _i] * _vc", 2)
        cg.emit(f"for _k in range({r}):", 2)
        cg.emit(f"_s += P[{L.o_A} + _i * {r} + _k] * y[{base} + _k]", 3)
        cg.emit(f"out[{base} + _i] = _s", 2)
    cg.emit("return")

    cg.emit("", 0)
    cg.emit("def control_at(t, y, P, W):", 0)
    cg.emit(f"control(t, y[0:{n}], y[{o_e}:{n + nz + ne}], {sl('W', L.o_u, m)}, {sl('W', L.o_thu, L.q_used)}, W)")
    cg.emit("return")

    # signals: filtered values and assembly
    cg.emit("", 0)
    cg.emit("def signals(y, out, P, W):", 0)
    for c in range(L.nch):
        base = n + c * r
        srcarr = "out" if ch_high[c] else "y"
        cg.emit("_s = 0.0")
        cg.emit(f"for _i in range({r}):")
        cg.emit(f"_s += P[{L.o_C} + _i] * {srcarr}[{base} + _i]", 2)
        cg.emit(f"W[{L.o_F + c}] = _s")
    Om_u, Y_u = Om_map[:, ch_src], Y_map[:, ch_src]
    for dst in range(L.p * L.my):
        terms = [f"{Om_u[dst, c]!r} * W[{L.o_F + c}]" for c in range(L.nch) if Om_u[dst, c] != 0.0]
        cg.emit(f"W[{L.o_Om + dst}] = {' + '.join(terms) if terms else '0.0'}")
    for dst in range(L.my):
        terms = [f"{Y_u[dst, c]!r} * W[{L.o_F + c}]" for c in range(L.nch) if Y_u[dst, c] != 0.0]
        cg.emit(f"W[{L.o_Y + dst}] = {' + '.join(terms) if terms else '0.0'}")
    cg.emit("return")

    # signals_rate: d/dt (Y, Omega) along the flow, from the filter rows (exact) and the
    # high-pass inputs' rate (central difference of high_inputs along dx/dt)
    cg.emit("", 0)
    cg.emit("def signals_rate(y, F, P, _S, sd):", 0)
    cg.emit(f"_vp = {cg.buffer('rate_vp', L.nch_full)}")
    cg.emit(f"_vm = {cg.buffer('rate_vm', L.nch_full)}")
    cg.emit(f"_xp = {cg.buffer('rate_xp', n)}")
    cg.emit(f"_xm = {cg.buffer('rate_xm', n)}")
    cg.emit("_fm = 0.0")
    cg.emit("_xa = 1.0")
    cg.emit(f"for _i in range({n}):")
    cg.emit("_fm = max(_fm, abs(F[_i]))", 2)
    cg.emit("_xa = max(_xa, abs(y[_i]))", 2)
    cg.emit("_dl = 6.0554544523933395e-06 * _xa / _fm if _fm > 0.0 else 1.0")
    cg.emit(f"for _i in range({n}):")
    cg.emit("_xp[_i] = y[_i] + _dl * F[_i]", 2)
    cg.emit("_xm[_i] = y[_i] - _dl * F[_i]", 2)
    cg.emit("high_inputs(_xp, _vp, _S)")
    cg.emit("high_inputs(_xm, _vm, _S)")
    for c, src in enumerate(ch_src):
        base = n + c * r
        cg.emit(f"_r{c} = 0.0")
        if ch_high[c]:
            cg.emit(f"_vd = (_vp[{int(src)}] - _vm[{int(src)}]) / (2.0 * _dl)")
            cg.emit(f"for _i in range({r}):")
            cg.emit(f"_d = P[{L.o_B} + _i] * _vd", 2)
            cg.emit(f"for _k in range({r}):", 2)
            cg.emit(f"_d += P[{L.o_A} + _i * {r} + _k] * F[{base} + _k]", 3)
            cg.emit(f"_r{c} += P[{L.o_C} + _i] * _d", 2)
        else:
            cg.emit(f"for _i in range({r}):")
            cg.emit(f"_r{c} += P[{L.o_C} + _i] * F[{base} + _i]", 2)
    for dst in range(L.my):
        terms = [f"{Y_u[dst, c]!r} * _r{c}" for c in range(L.nch) if Y_u[dst, c] != 0.0]
        cg.emit(f"sd[{dst}] = {' + '.join(terms) if terms else '0.0'}")
    for dst in range(L.p * L.my):
        terms = [f"{Om_u[dst, c]!r} * _r{c}" for c in range(L.nch) if Om_u[dst, c] != 0.0]
        cg.emit(f"sd[{L.my + dst}] = {' + '.join(terms) if terms else '0.0'}")
    cg.emit("return")

    # est_rows
    cg.emit("", 0)
    cg.emit("def est_rows(y, P, bd, W, out):", 0)
    p, my, q = L.p, L.my, L.q
    if gd:
        cg.const("_second_stage_field_into", K.second_stage_field_into)
        G0 = _probe("G", G_disp, (est0.copy(),))
        cg.emit("_S = W")
        if not cg.value("_Gh", "G", G_disp, f"y[{n + nz}:{n + nz + ne}]", _probes((est0.copy(),)), G0):
            cg.emit("_Gh = np.asarray(_Gh, dtype=np.float64)")
        cg.emit(f"_second_stage_field_into(bd[0], bd[1:{1 + p}], _Gh, P[{L.o_est + 2}:{L.o_est + 2 + q * p}], "
                f"{q}, P[{L.o_est + 1}], out[{n + nz}:{n + nz + ne}])")
        th_rows = (n + nz, n + nz + ne)
    elif field is None:
        cg.const("_gradient_field_into", K.gradient_field_into)
        cg.emit(f"_gradient_field_into(y[{n + nz}:{n + nz + ne}], W[{L.o_Y}:{L.o_Y + my}], "
                f"W[{L.o_Om}:{L.o_Om + p * my}], {my}, P[{L.o_est + 1}], out[{n + nz}:{n + nz + ne}])")
    else:
        q_e = est0.size
        cg.const("_est_field", field[0])
        G0 = _probe("G", G_disp, (est0.copy(),))
        cg.emit("_S = W")
        if not cg.value("_Gh", "G", G_disp, f"y[{o_e}:{n + nz + ne}]", _probes((est0.copy(),)), G0):
            cg.emit("_Gh = np.asarray(_Gh, dtype=np.float64)")
        cg.emit(f"_est_field(y[{n + nz}:{n + nz + ne}], W[{L.o_Y}:{L.o_Y + my}], W[{L.o_Om}:{L.o_Om + p * my}], "
                f"{sl('P', L.o_est, field[2].size)}, {p}, {my}, {q_e}, _Gh, {cg.buffer('mix', _fields.SCRATCH(p))}, "
                f"out[{n + nz}:{n + nz + ne}])")
        th_rows = (o_e, n + nz + ne)
    if n_proj:     # the smooth projection of the estimate's field (Box.tangent), as in MixingEstimator.rhs
        q_e = est0.size
        cg.const("_box_tangent", _fields.box_tangent_flat)
        cg.emit(f"_box_tangent(y[{th_rows[0]}:{th_rows[1]}], out[{th_rows[0]}:{th_rows[1]}], "
                f"{sl('P', L.o_proj, n_proj)}, {q_e}, {cg.buffer('proj', _fields.PROJ_SCRATCH(q_e))})")
    cg.emit("return")

    cg.emit("", 0)
    cg.emit("def first_stage(op, t, y, P, bd, W, out):", 0)
    if field is not None and gd:
        npar = field.params.size
        cg.const("_fs_mix", field.mix)
        cg.const("_fs_step", field.first_step)
        cg.const("_RA", _RADAU_A)
        cg.const("_RDD", _RADAU_DD)
        cg.emit("_S = W")
        cg.emit("if op == 7:")
        buf = cg.buffer("fs_mix", _fields.SCRATCH(p))
        cg.emit(f"out[0] = _fs_mix(y, {sl('P', L.o_est, npar)}, {p}, {est0.size}, {buf})", 2)
        cg.emit(f"for _i in range({p}):", 2)
        cg.emit(f"out[1 + _i] = {buf}[{2 * p * p + p} + _i]", 3)
        cg.emit("else:")
        cg.emit(f"_fs_step(y, t, bd, {sl('P', L.o_est, npar)}, {p}, {my}, {est0.size}, _RA, _RDD, "
                f"{_RADAU_U1!r}, out)", 2)
    cg.emit("return")

    cg.emit("", 0)
    cg.emit("def delta_at(y, P, W, out):", 0)
    if field is None or gd:
        cg.emit("out[0] = 0.0")
    else:
        cg.const("_est_mix", field[1])
        cg.emit("_S = W")
        cg.emit(f"out[0] = _est_mix(y[{n + nz}:{n + nz + ne}], {sl('P', L.o_est, field[2].size)}, {p}, "
                f"{est0.size}, {cg.buffer('mix_d', _fields.SCRATCH(p))})")
    cg.emit("return")

    # the one function the driver calls: model(op, t, y, P, bd, W, out)
    cg.emit("", 0)
    cg.emit("def model(op, t, y, P, bd, W, out):", 0)
    cg.emit("if op == 0:        # field of the smooth block; u, th_used, v, Y, Omega left in W")
    cg.emit("plant_rows(t, y, P, W, out)", 2)
    cg.emit("signals(y, out, P, W)", 2)
    cg.emit("est_rows(y, P, bd, W, out)", 2)
    cg.emit("elif op == 1:      # plant and filter rows only")
    cg.emit("plant_rows(t, y, P, W, out)", 2)
    cg.emit("elif op == 2:      # (Y, Omega) from the filter states in y and their rates in out")
    cg.emit("signals(y, out, P, W)", 2)
    cg.emit("elif op == 3:      # estimate rows, with (Delta, calY) = bd")
    cg.emit("est_rows(y, P, bd, W, out)", 2)
    cg.emit("elif op == 4:      # d/dt (Y, Omega) into out, along the field passed as bd")
    cg.emit("signals_rate(y, bd, P, W, out)", 2)
    cg.emit("elif op == 6:      # Delta of the estimator state into out[0]")
    cg.emit("delta_at(y, P, W, out)", 2)
    cg.emit("elif op == 7 or op == 8:   # partitioned first stage: mixing of b = y / Radau step of length t")
    cg.emit("first_stage(op, t, y, P, bd, W, out)", 2)
    cg.emit("else:              # control and th_used into W")
    cg.emit("control_at(t, y, P, W)", 2)
    cg.emit("return")
    _, model_t = _driver_signature()
    names = ["model_eval", "control", "high_inputs", "plant_rows", "control_at", "signals", "signals_rate", "est_rows",
             "first_stage", "delta_at", "model"]
    cg.const("_SCR0", L.nW)            # scratch buffers of the allocation-free calls follow the fixed layout
    L.nW += cg.scratch_size
    funcs, src = cg.compile(names, inline=("model_eval", "control", "high_inputs", "plant_rows", "control_at",
                                           "signals", "signals_rate", "est_rows", "first_stage", "delta_at"),
                            signatures={"model": model_t.signature})
    cache_wrapper_address(funcs["model"], model_t.signature)
    info = dict(zero_channels=zero, E0=E0, source=src, th_used0=th_used0,
                autonomous=_time_invariant(beta, x0, th_used0, sources if callable(sources) and nE else None))
    return funcs, L, info


def _time_invariant(beta, x0, th0, sources) -> bool:
    """Whether ``beta`` (and compiled ``sources``) take the same value at a few unrelated times.

    Used only to skip the time column of the Jacobian (``d/dt`` of the model's
    rows is then taken as zero); a model whose explicit time dependence escapes
    this probe keeps full accuracy, the step control just works a little harder.
    """
    times = (0.0, 0.3183098861837907, 1.7071067811865475, 7.38905609893065, 23.140692632779267)
    try:
        ref = np.asarray(beta(x0.copy(), th0.copy(), times[0]), dtype=float)
        same = all(np.array_equal(np.asarray(beta(x0.copy(), th0.copy(), t), dtype=float), ref) for t in times[1:])
        if same and sources is not None:
            e0 = np.asarray(sources(times[0]), dtype=float)
            same = all(np.array_equal(np.asarray(sources(t), dtype=float), e0) for t in times[1:])
    except Exception:
        return False
    return bool(same)


# ----------------------------------------------------------------------------
# Generic compiled pieces (no user code)
# ----------------------------------------------------------------------------
@_inline
def _lu_factor_at(A, o, nn, piv):
    """:func:`powerbalance.linalg.lu_factor_inplace` of the block ``A[o:o + nn, :nn]``, pivots in ``piv[o:o + nn]``.

    Addressed by offset rather than through a view, so that it inlines into
    the per-stage code; returns False when a pivot is exactly zero.
    """
    for k in range(nn):
        pk = k
        amax = abs(A[o + k, k])
        for i in range(k + 1, nn):
            if abs(A[o + i, k]) > amax:
                amax = abs(A[o + i, k])
                pk = i
        piv[o + k] = pk
        if amax == 0.0:
            return False
        if pk != k:
            for j in range(nn):
                tmp = A[o + k, j]
                A[o + k, j] = A[o + pk, j]
                A[o + pk, j] = tmp
        inv = 1.0 / A[o + k, k]
        for i in range(k + 1, nn):
            A[o + i, k] *= inv
            lik = A[o + i, k]
            if lik != 0.0:
                for j in range(k + 1, nn):
                    A[o + i, j] -= lik * A[o + k, j]
    return True


@_inline
def _lu_solve_at(A, o, nn, piv, b, bo):
    """Solve with the factors of :func:`_lu_factor_at` (block at row ``o``), in place on ``b[bo:bo + nn]``."""
    for k in range(nn):
        pk = piv[o + k]
        if pk != k:
            tmp = b[bo + k]
            b[bo + k] = b[bo + pk]
            b[bo + pk] = tmp
    for i in range(nn):
        acc = b[bo + i]
        for j in range(i):
            acc -= A[o + i, j] * b[bo + j]
        b[bo + i] = acc
    for i in range(nn - 1, -1, -1):
        acc = b[bo + i]
        for j in range(i + 1, nn):
            acc -= A[o + i, j] * b[bo + j]
        b[bo + i] = acc / A[o + i, i]


@_inline
def _lu_inverse_at(A, o, nn, piv, Ai, oi, x):
    """``Ai[oi:oi + nn, :nn]`` = inverse of the matrix factored by :func:`_lu_factor_at` at row ``o``; ``x`` scratch."""
    for j in range(nn):
        for i in range(nn):
            x[i] = 0.0
        x[j] = 1.0
        _lu_solve_at(A, o, nn, piv, x, 0)
        for i in range(nn):
            Ai[oi + i, j] = x[i]


@_inline
def _all_finite(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


@_hot
def _dense_prepare(H, U, na, Kd):
    """Vectors ``k_j = sum_i H[j, i] u_i`` of a Rosenbrock step's continuous extension."""
    for j in range(H.shape[0]):
        for i in range(na):
            Kd[j, i] = 0.0
        for st in range(U.shape[0]):
            w = H[j, st]
            if w != 0.0:
                for i in range(na):
                    Kd[j, i] += w * U[st, i]


@_inline
def _dense(nk, Kd, y0, y1, F0, F1, h, sN, nout, out):
    """Continuous extension of a Rosenbrock step at ``t0 + sN h`` (first ``nout`` components).

    ``y(s) = (1-s) y0 + s (y1 + (1-s)(k_1 + s (k_2 + s k_3 ...)))`` with the
    vectors of :func:`_dense_prepare`; a cubic Hermite from the end values and
    fields when the method has no dense output (``nk = 0``).
    """
    if nk == 0:
        h00 = (1.0 + 2.0 * sN) * (1.0 - sN) ** 2
        h10 = sN * (1.0 - sN) ** 2
        h01 = sN * sN * (3.0 - 2.0 * sN)
        h11 = sN * sN * (sN - 1.0)
        for i in range(nout):
            out[i] = h00 * y0[i] + h10 * h * F0[i] + h01 * y1[i] + h11 * h * F1[i]
        return
    s1 = 1.0 - sN
    for i in range(nout):
        acc = Kd[nk - 1, i]
        for j in range(nk - 2, -1, -1):
            acc = Kd[j, i] + sN * acc
        out[i] = s1 * y0[i] + sN * (y1[i] + s1 * acc)


@_inline
def _hermite_newton(ts, t0, vals, ders, k0, npts, z, coef, Q):
    """Newton form of the Hermite interpolant of vector data (values and derivatives at ``npts`` times).

    The data are rows ``k0 ... k0 + npts - 1`` of ``ts`` (shifted by ``t0``),
    ``vals`` and ``ders``. Fills the nodes ``z`` (2 npts,) and coefficients
    ``coef`` (2 npts, nv), ``Q`` (2 npts,) is scratch; evaluate with
    :func:`_newton_eval`. Linear in the data, so signals interpolated this
    way keep any linear relation they satisfy at the data points (here
    ``Y = Omega^T G``).
    """
    mm = 2 * npts
    nv = vals.shape[1]
    for i in range(npts):
        z[2 * i] = ts[k0 + i] - t0
        z[2 * i + 1] = ts[k0 + i] - t0
    for c in range(nv):
        for i in range(mm):
            Q[i] = vals[k0 + i // 2, c]
        coef[0, c] = Q[0]
        # column j of the divided-difference table overwrites Q from the bottom up
        for j in range(1, mm):
            for i in range(mm - 1, j - 1, -1):
                if j == 1 and i % 2 == 1:
                    Q[i] = ders[k0 + i // 2, c]
                else:
                    Q[i] = (Q[i] - Q[i - 1]) / (z[i] - z[i - j])
            coef[j, c] = Q[j]


@_inline
def _newton_eval(z, coef, mm, tau, out):
    nv = coef.shape[1]
    for c in range(nv):
        acc = coef[mm - 1, c]
        for j in range(mm - 2, -1, -1):
            acc = acc * (tau - z[j]) + coef[j, c]
        out[c] = acc


@_inline
def _lagrange(ts, vals, tau, out):
    """Value at ``tau`` of the polynomial through ``(ts[i], vals[i])`` (rows of ``vals``)."""
    k = ts.shape[0]
    nv = vals.shape[1]
    for j in range(nv):
        out[j] = 0.0
    for i in range(k):
        num = 1.0
        den = 1.0
        for j in range(k):
            if j != i:
                num *= tau - ts[j]
                den *= ts[i] - ts[j]
        w = num / den
        for j in range(nv):
            out[j] += w * vals[i, j]


@_inline
def _lagrange_first(ts, vals, tau):
    """First component of :func:`_lagrange`."""
    k = ts.shape[0]
    acc = 0.0
    for i in range(k):
        num = 1.0
        den = 1.0
        for j in range(k):
            if j != i:
                num *= tau - ts[j]
                den *= ts[i] - ts[j]
        acc += num / den * vals[i, 0]
    return acc


@njit(types.float64(types.float64[:, ::1], types.float64[:, ::1]), cache=True, error_model="numpy",
      fastmath=_FASTMATH)
def _det_adj_large(A, adj):
    """:func:`powerbalance.linalg.det_adj_into` for ``p > 3`` (SVD: allocates).

    Compiled eagerly, with reference counting: a kernel compiled without it
    that calls a function not compiled yet passes that setting on, and the
    callee's allocations would then fail to compile.
    """
    return det_adj_into(A, adj)


@_hot
def _delta_calY(b, p, theta_g0, bd, work):
    """``bd = (Delta, calY)`` of a first-stage state ``b = (theta_g, Phi)`` (eq. (aydelt)); ``work`` (2p, p).

    The arithmetic of :func:`powerbalance.estimators._kernels.mixing`, on the flat layout.
    """
    I_Phi = work[:p]
    adj = work[p:]
    for i in range(p):
        for j in range(p):
            I_Phi[i, j] = -b[p + i * p + j]
        I_Phi[i, i] += 1.0
    bd[0] = det_adj_small_into(I_Phi, adj) if p <= 3 else _det_adj_large(I_Phi, adj)
    for i in range(p):
        s = 0.0
        for j in range(p):
            w = b[j]
            for k in range(p):
                w -= b[p + j * p + k] * theta_g0[k]
            s += adj[i, j] * w
        bd[1 + i] = s


@_kernel
def _radau_work(p, m):
    """Work arrays of :func:`_radau_first_stage` for ``p`` parameters and ``m`` outputs (allocated once per run)."""
    nK, nc = 3 * m, p + 1
    return (np.empty((p, nc)), np.empty((nK, nK)), np.empty((nK, nK)), np.empty((nK, nK)), np.empty((nK, nc)),
            np.empty((nK, nc)), np.empty((3, p, nc)), np.empty((m, m)), np.empty((m, m)),
            np.empty(nK, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty((p, nc)), np.empty((p, nc)),
            np.empty((p, nc)), np.empty((m, nc)), np.empty(nK))


@_hot
def _radau_first_stage(b0, h, Om_nodes, Y_nodes, Om0, Y0, gamma_g, mu, RA, DD, U1, B, err, work):
    """One Radau IIA step of ``b' = -g Omega Omega^T b + g Omega Y`` for ``b = (theta_g, Phi)``.

    ``g = gamma_g`` (G+D) or the normalised gain ``gamma_g / (1 + mu |Omega|_F^2)``
    of normalised G+D, taken at each node (the collocation of the time-varying
    linear field; ``mu = 0`` is G+D's arithmetic exactly).

    ``Om_nodes[i]`` (p, m) and ``Y_nodes[i]`` (m,) are the data at the three
    collocation nodes; ``Om0``, ``Y0`` at the start (for the error estimate).
    ``theta_g`` and every column of ``Phi`` share the collocation matrix, so
    the step is one linear map of ``b`` plus a term from ``Y``: with data
    ``Y = Omega^T G`` it keeps ``theta_g - Phi theta_g0 = (I - Phi) G``.

    The field has rank ``m``: with ``s_j = Omega_j^T B_j`` the collocation
    equations ``B_i = w + h sum_j a_ij gamma_g Omega_j (c Y_j - s_j)`` reduce
    to a ``3m x 3m`` system for the ``s_j`` (``K``), solved for all columns
    ``w`` at once (``c = 1`` for ``theta_g``, 0 for ``Phi``'s columns).
    Fills ``B`` (3, nb) with the stage values and ``err`` (nb,) with the
    RADAU5 error estimate; returns False if a matrix is singular. ``work``:
    from :func:`_radau_work`.
    """
    Wc, Gr, K, Ki, Rv, Sv, Bc, Wm, Wmi, pv, pw, E, base, T, Cw, x = work
    p, m = Om0.shape
    ncol = p + 1
    nK = 3 * m
    hg = h * gamma_g
    hw0, hw1, hw2, g0 = hg, hg, hg, gamma_g
    if mu > 0.0:
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for i in range(p):
            for al in range(m):
                s0 += Om_nodes[0, i, al] ** 2
                s1 += Om_nodes[1, i, al] ** 2
                s2 += Om_nodes[2, i, al] ** 2
                s3 += Om0[i, al] ** 2
        hw0 = hg / (1.0 + mu * s0)
        hw1 = hg / (1.0 + mu * s1)
        hw2 = hg / (1.0 + mu * s2)
        g0 = gamma_g / (1.0 + mu * s3)
    # columns of b: 0 = theta_g, c = Phi[:, c - 1]
    for i in range(p):
        Wc[i, 0] = b0[i]
        for c in range(1, ncol):
            Wc[i, c] = b0[p + i * p + (c - 1)]
    # K = I + h gamma_g [a_kj Omega_k^T Omega_j]; Gram blocks kept for the forcing
    for k in range(3):
        for al in range(m):
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[k, j]
                for be in range(m):
                    g = 0.0
                    for i in range(p):
                        g += Om_nodes[k, i, al] * Om_nodes[j, i, be]
                    Gr[k * m + al, j * m + be] = g
                    K[k * m + al, j * m + be] = w * g
    for i in range(nK):
        K[i, i] += 1.0
    if not _lu_factor_at(K, 0, nK, pv):
        return False
    _lu_inverse_at(K, 0, nK, pv, Ki, 0, x)
    # right-hand sides Omega_k^T w, plus the forcing for theta_g
    for k in range(3):
        for al in range(m):
            row = k * m + al
            for c in range(ncol):
                Rv[row, c] = 0.0
            for i in range(p):
                o = Om_nodes[k, i, al]
                for c in range(ncol):
                    Rv[row, c] += o * Wc[i, c]
            f = 0.0
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[k, j]
                for be in range(m):
                    f += w * Gr[row, j * m + be] * Y_nodes[j, be]
            Rv[row, 0] += f
    # Sv = c Y - s, s = K^-1 Rv
    for row in range(nK):
        for c in range(ncol):
            Sv[row, c] = 0.0
        for q in range(nK):
            kq = Ki[row, q]
            for c in range(ncol):
                Sv[row, c] -= kq * Rv[q, c]
    for j in range(3):
        for be in range(m):
            Sv[j * m + be, 0] += Y_nodes[j, be]
    # stage values B_i = w + sum_j h gamma_g a_ij Omega_j (c Y_j - s_j)
    for i3 in range(3):
        for i in range(p):
            for c in range(ncol):
                Bc[i3, i, c] = Wc[i, c]
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[i3, j]
                for be in range(m):
                    o = w * Om_nodes[j, i, be]
                    for c in range(ncol):
                        Bc[i3, i, c] += o * Sv[j * m + be, c]
    for i3 in range(3):
        for i in range(p):
            B[i3, i] = Bc[i3, i, 0]
            for c in range(1, ncol):
                B[i3, p + i * p + (c - 1)] = Bc[i3, i, c]
    # error estimate (Hairer & Wanner, RADAU5, with the refinement at y0 + err):
    # e = (U1/h I - J)^-1 (f(t0, w [+ e]) + sum_i DD_i (B_i - w) / h), J = -gamma_g Om0 Om0^T,
    # the inverse by Sherman-Morrison-Woodbury through the m x m matrix I + (gamma_g h / U1) Om0^T Om0
    al_ = U1 / h
    for k in range(m):
        for l in range(m):
            g = 0.0
            for i in range(p):
                g += Om0[i, k] * Om0[i, l]
            Wm[k, l] = g0 / al_ * g
        Wm[k, k] += 1.0
    if not _lu_factor_at(Wm, 0, m, pw):
        return False
    _lu_inverse_at(Wm, 0, m, pw, Wmi, 0, x)
    for i in range(p):
        for c in range(ncol):
            acc = 0.0
            for i3 in range(3):
                acc += DD[i3] * (Bc[i3, i, c] - Wc[i, c])
            base[i, c] = acc / h
            E[i, c] = 0.0
    for sweep in range(2):
        # Cw = g0 (c Y0 - Om0^T (w + e)), the field at the start
        for k in range(m):
            for c in range(ncol):
                Cw[k, c] = 0.0
            for i in range(p):
                o = Om0[i, k]
                for c in range(ncol):
                    Cw[k, c] -= o * (Wc[i, c] + E[i, c])
            Cw[k, 0] += Y0[k]
            for c in range(ncol):
                Cw[k, c] *= g0
        for i in range(p):
            for c in range(ncol):
                acc = base[i, c]
                for k in range(m):
                    acc += Om0[i, k] * Cw[k, c]
                T[i, c] = acc
        # e = (T - gamma_g Om0 Wm^-1 Om0^T T / al) / al
        for k in range(m):
            for c in range(ncol):
                acc = 0.0
                for i in range(p):
                    acc += Om0[i, k] * T[i, c]
                Rv[k, c] = acc / al_
        for k in range(m):
            for c in range(ncol):
                acc = 0.0
                for l in range(m):
                    acc += Wmi[k, l] * Rv[l, c]
                Cw[k, c] = acc
        for i in range(p):
            for c in range(ncol):
                acc = T[i, c]
                for k in range(m):
                    acc -= g0 * Om0[i, k] * Cw[k, c]
                E[i, c] = acc / al_
    for i in range(p):
        err[i] = E[i, 0]
        for c in range(1, ncol):
            err[p + i * p + (c - 1)] = E[i, c]
    return True


@_inline
def _stage_bd(tau, src, pts, pdc, cts, cdc, bd_held, bd_out):
    """``(Delta, calY)`` at ``tau``: interpolated from the current (src 2) or previous (src 1) first-stage
    collocation polynomial's nodes, or held (src 0)."""
    if src == 0:
        for i in range(bd_out.shape[0]):
            bd_out[i] = bd_held[i]
    elif src == 2:
        _lagrange(cts, cdc, tau, bd_out)
    else:
        _lagrange(pts, pdc, tau, bd_out)


@_hot
def _iteration_matrix(S, J, core, nc, n, nz, ne, nch, r, P, o_A, Jz, gd, ig, piv, wk):
    """Factors of ``I/(h gamma) - J`` for the smooth block; False if singular.

    G+D: neither the plant rows nor the estimate's rows depend on the filter
    states, so the matrix is block lower triangular ``[[W_cc, 0], [W_zc, I (x) W_F]]``:
    ``S[:nc, :nc]`` gets the LU of the core block ``(x, theta_hat)``,
    ``S[nc:nc + r, :r]`` that of the filter's ``W_F = I/(h gamma) - A_F`` and
    the next ``nc + r`` rows their inverses (a stage then costs two small
    matrix-vector products instead of two dependent triangular solves).
    Gradient: the estimate's rows depend on ``z`` (through ``(Y, Omega)``);
    ``S`` is the dense matrix (core and filter columns from ``J``, ``Jz``).
    ``wk`` (nc + r,) is scratch.
    """
    na = J.shape[0]
    if gd:
        for i in range(nc):
            for k in range(nc):
                S[i, k] = -J[core[i], k]
            S[i, i] += ig
        for i in range(r):
            for k in range(r):
                S[nc + i, k] = -P[o_A + i * r + k]
            S[nc + i, i] += ig
        if not (_lu_factor_at(S, 0, nc, piv) and _lu_factor_at(S, nc, r, piv)):
            return False
        _lu_inverse_at(S, 0, nc, piv, S, nc + r, wk)
        _lu_inverse_at(S, nc, r, piv, S, 2 * nc + r, wk)
        return True
    for i in range(na):
        for k in range(na):
            S[i, k] = 0.0
    for i in range(na):
        for k in range(nc):
            S[i, core[k]] = -J[i, k]
    for c in range(nch):
        base = n + c * r
        for i in range(r):
            for k in range(r):
                S[base + i, base + k] = -P[o_A + i * r + k]
    for i in range(ne):
        for j in range(nz):
            S[n + nz + i, n + j] = -Jz[i, j]
    for i in range(na):
        S[i, i] += ig
    return _lu_factor_at(S, 0, na, piv)


@_inline
def _stage_argument(a, ta, s, U, Ys):
    for i in range(a.shape[0]):
        acc = a[i]
        for j in range(s):
            acc += ta[s, j] * U[j, i]
        Ys[i] = acc


@_inline
def _stage_solve(Fs, d_s, h, J, nc, tc, s, U, S, piv, R, gd, core, n, nch, r, wk):
    """``U[s] = (I/(h gamma) - J)^-1 (F_s + d_s h f_t + sum_j C_sj/h U_j)``, ``f_t = J[:, nc]``.

    With the factors of :func:`_iteration_matrix` (for G+D block forward
    substitution with the blocks' inverses); ``R`` (na,) and ``wk`` (nc + r,)
    are scratch.
    """
    na = Fs.shape[0]
    hd = d_s * h
    for i in range(na):
        acc = Fs[i] + hd * J[i, nc]
        for j in range(s):
            acc += tc[s, j] / h * U[j, i]
        R[i] = acc
    if not gd:
        _lu_solve_at(S, 0, na, piv, R, 0)
        for i in range(na):
            U[s, i] = R[i]
        return
    # core block, then each filter channel: W_F u_z = R_z + J_zc u_c (inverses from _iteration_matrix)
    oc, of = nc + r, 2 * nc + r
    for k in range(nc):
        acc = 0.0
        for j in range(nc):
            acc += S[oc + k, j] * R[core[j]]
        wk[k] = acc
        U[s, core[k]] = acc
    for c in range(nch):
        base = n + c * r
        for i in range(r):
            acc = R[base + i]
            for k in range(nc):
                acc += J[base + i, k] * wk[k]
            wk[nc + i] = acc
        for i in range(r):
            acc = 0.0
            for k in range(r):
                acc += S[of + i, k] * wk[nc + k]
            U[s, base + i] = acc


@_inline
def _combine(a, U, tm, tme, a1, err):
    for i in range(a.shape[0]):
        acc = a[i]
        e = 0.0
        for s in range(U.shape[0]):
            acc += tm[s] * U[s, i]
            e += tme[s] * U[s, i]
        a1[i] = acc
        err[i] = e


@_inline
def _err_norm(err, y0, y1, atol, rtol, lo, hi):
    """RMS of ``err / (atol + rtol max(|y0|, |y1|))`` over components ``lo:hi``."""
    acc = 0.0
    for i in range(lo, hi):
        sc = atol + rtol * max(abs(y0[i]), abs(y1[i]))
        acc += (err[i] / sc) ** 2
    return np.sqrt(acc / max(hi - lo, 1))


@_hot
def _first_stage_step(b, bd, t, h, hist_t, hist_v, hist_d, n_hist, RC, RA, RDD, U1, gamma_g, mu, Om0, Y0, Om_nodes,
                      Y_nodes, p, my, hz, hcoef, hQ, sgbuf, Bst, rwork, err_b, cts, cvals, cdc, theta_g0, mwork, atol,
                      rtol, model, fs, P, W, nodebuf, fsout):
    """Radau IIA step of the first stage with ``(Y, Omega)`` interpolated (Hermite) from the signal history.

    ``hist_*[2]`` holds the end of the step. Fills the collocation polynomial
    ``(cts, cvals)`` and ``(Delta, calY)`` at its nodes (``cdc``, the start ``bd``
    given); returns the scaled error estimate (1e300 on failure). ``fs = 1, 3``:
    G+D's first stage, normalised for ``fs = 3`` (:func:`_radau_first_stage`,
    eq. (aydelt)); ``fs = 2``: the
    estimator's own step and mixing, ops 8 and 7 of the generated model
    (``nodebuf``, ``fsout`` their flat buffers).
    """
    nb = b.shape[0]
    k0 = 2 - n_hist
    _hermite_newton(hist_t, t, hist_v, hist_d, k0, n_hist + 1, hz, hcoef, hQ)
    mm = 2 * (n_hist + 1)
    for node in range(2):
        _newton_eval(hz, hcoef, mm, RC[node] * h, sgbuf)
        for i in range(my):
            Y_nodes[node, i] = sgbuf[i]
        for i in range(p):
            for k in range(my):
                Om_nodes[node, i, k] = sgbuf[my + i * my + k]
    for i in range(my):
        Y_nodes[2, i] = hist_v[2, i]
    for i in range(p):
        for k in range(my):
            Om_nodes[2, i, k] = hist_v[2, my + i * my + k]
    if fs != 2:
        if not _radau_first_stage(b, h, Om_nodes, Y_nodes, Om0, Y0, gamma_g, mu, RA, RDD, U1, Bst, err_b, rwork):
            return 1e300
    else:
        npm = p * my
        for node in range(3):
            for i in range(npm):
                nodebuf[node * npm + i] = Om_nodes[node, i // my, i % my]
            for i in range(my):
                nodebuf[3 * npm + node * my + i] = Y_nodes[node, i]
        for i in range(npm):
            nodebuf[3 * npm + 3 * my + i] = Om0[i // my, i % my]
        for i in range(my):
            nodebuf[4 * npm + 3 * my + i] = Y0[i]
        model(8, h, b, P, nodebuf, W, fsout)
        for node in range(3):
            for i in range(nb):
                Bst[node, i] = fsout[node * nb + i]
        for i in range(nb):
            err_b[i] = fsout[3 * nb + i]
    if not _all_finite(Bst[2]):
        return 1e300
    cts[0] = t
    for i in range(nb):
        cvals[0, i] = b[i]
    for i in range(bd.shape[0]):
        cdc[0, i] = bd[i]
    for node in range(3):
        cts[1 + node] = t + RC[node] * h
        for i in range(nb):
            cvals[1 + node, i] = Bst[node, i]
        if fs != 2:
            _delta_calY(Bst[node], p, theta_g0, cdc[1 + node], mwork)
        else:
            model(7, 0.0, Bst[node], P, W, W, cdc[1 + node])
    return _err_norm(err_b, b, Bst[2], atol, rtol, 0, nb)


# ----------------------------------------------------------------------------
# The compiled loop: small closures over the generated model code, generic
# numerics in the cached kernels above
# ----------------------------------------------------------------------------
@_hot
def _jacobian(model, gd, t, a, F0, P, bd, W, J, Jz, core, v_cur, dims, autonomous, src, pts, pdc,
              cts, cdc, bd_t, Ys, Ft):
    """Finite-difference columns of the core ``(x, estimate)`` and of time; ``d(estimate)/dz`` (gradient)."""
    n, nz, ne, nch, r, o_A = dims[0], dims[1], dims[2], dims[9], dims[10], dims[19]
    na = a.shape[0]
    nc = core.shape[0]
    nfev = 0
    for i in range(na):
        Ys[i] = a[i]
    for k in range(nc):
        jj = core[k]
        dl = 1.4901161193847656e-08 * max(abs(a[jj]), 1e-3)
        Ys[jj] = a[jj] + dl
        dl = Ys[jj] - a[jj]
        model(0, t, Ys, P, bd, W, Ft)
        nfev += 1
        Ys[jj] = a[jj]
        for i in range(na):
            J[i, k] = (Ft[i] - F0[i]) / dl
    dl = 1.4901161193847656e-08 * max(abs(t), 1e-3)
    if gd:
        _stage_bd(t + dl, src, pts, pdc, cts, cdc, bd, bd_t)
    else:
        for i in range(bd.shape[0]):
            bd_t[i] = bd[i]
    if autonomous:
        # the model does not depend on t: only the estimate's rows move, through (Delta, calY)(t)
        for i in range(na):
            Ft[i] = F0[i]
        if gd:
            model(3, 0.0, a, P, bd_t, W, Ft)
    else:
        model(0, t + dl, a, P, bd_t, W, Ft)
        nfev += 1
    for i in range(na):
        J[i, nc] = (Ft[i] - F0[i]) / dl
    if not gd:
        # the gradient estimate's rows depend on z through (Y, Omega): differences of the assembly
        for j in range(nz):
            jj = n + j
            dl = 1.4901161193847656e-08 * max(abs(a[jj]), 1e-3)
            Ys[jj] = a[jj] + dl
            dl = Ys[jj] - a[jj]
            for i in range(na):
                Ft[i] = F0[i]
            for c in range(nch):
                base = n + c * r
                vc = v_cur[dims[21 + c]]
                for i in range(r):
                    s_ = P[o_A + r * r + i] * vc
                    for k in range(r):
                        s_ += P[o_A + i * r + k] * Ys[base + k]
                    Ft[base + i] = s_
            model(2, 0.0, Ys, P, W, W, Ft)
            model(3, 0.0, Ys, P, bd, W, Ft)
            Ys[jj] = a[jj]
            for i in range(ne):
                Jz[i, j] = (Ft[n + nz + i] - F0[n + nz + i]) / dl
    return nfev

@_hot
def _ros_pass(model, gd, t, h, a, F0, P, W, ta, tc, tm, tme, tct, tgs, S, piv, J, U, Ys, Fs, a1, err, F1, src, pts,
              pdc, cts, cdc, bd, bd_s, core, n, nch, r, wk):
    """One Rosenbrock step of the smooth block, first stage from ``src``; ``F1`` = field at the end."""
    ns = tm.shape[0]
    nc = J.shape[1] - 1
    nfev = 0
    for s in range(ns):
        ts_ = t + tct[s] * h
        if s == 0:   # (Delta, calY)(t) is the polynomials' common node value bd, so F0 is the stage field
            for i in range(a.shape[0]):
                Fs[i] = F0[i]
        else:
            _stage_argument(a, ta, s, U, Ys)
            if gd:
                _stage_bd(ts_, src, pts, pdc, cts, cdc, bd, bd_s)
                model(0, ts_, Ys, P, bd_s, W, Fs)
            else:
                model(0, ts_, Ys, P, bd, W, Fs)
            nfev += 1
        _stage_solve(Fs, tgs[s], h, J, nc, tc, s, U, S, piv, err, gd, core, n, nch, r, wk)
    _combine(a, U, tm, tme, a1, err)
    if not _all_finite(a1):
        return nfev, False
    if gd:
        _stage_bd(t + h, src, pts, pdc, cts, cdc, bd, bd_s)
        model(0, t + h, a1, P, bd_s, W, F1)
    else:
        model(0, t + h, a1, P, bd, W, F1)
    nfev += 1
    return nfev, _all_finite(F1)

@_hot
def _write_outputs(model, gd, t, h, t_new, k_out, t_eval, a, a1, F0, F1, U, Hd, Kd, P, W,
                   dims, n_hist, hz, hcoef, sgbuf, cts, cdc, bd, u_end, thu_end, sig_end, Ys, Ft,
                   out_t, out_x, out_u, out_est, out_thu, out_delta, out_y, out_om):
    """Outputs in ``(t, t_new]``: continuous extension of a, Hermite signals, collocation polynomial of b."""
    n, nz, ne, p, m, my, q_used = dims[0], dims[1], dims[2], dims[4], dims[6], dims[7], dims[8]
    o_u, o_thu = dims[12], dims[13]
    na = a.shape[0]
    nsg = my + p * my
    N = t_eval.shape[0]
    nk = Hd.shape[0]
    prepared = False
    tol = 1e-12 * max(1.0, abs(t_new))
    while k_out < N and t_eval[k_out] <= t_new + tol:
        to = t_eval[k_out]
        if to >= t_new - 0.1 * tol:
            for i in range(na):
                Ys[i] = a1[i]
            for i in range(m):
                out_u[k_out, i] = u_end[i]
            for i in range(q_used):
                out_thu[k_out, i] = thu_end[i]
            for i in range(nsg):
                sgbuf[i] = sig_end[i]
            if gd:
                out_delta[k_out] = bd[0]
            else:
                model(6, t_new, Ys, P, W, W, Ft)
                out_delta[k_out] = Ft[0]
        else:
            if not prepared:
                _dense_prepare(Hd, U, na, Kd)
                prepared = True
            _dense(nk, Kd, a, a1, F0, F1, h, (to - t) / h, na, Ys)
            model(5, to, Ys, P, W, W, W)
            for i in range(m):
                out_u[k_out, i] = W[o_u + i]
            for i in range(q_used):
                out_thu[k_out, i] = W[o_thu + i]
            if gd:
                _newton_eval(hz, hcoef, 2 * (n_hist + 1), to - t, sgbuf)
                out_delta[k_out] = _lagrange_first(cts, cdc, to)
            else:
                model(1, to, Ys, P, W, W, Ft)
                model(2, 0.0, Ys, P, W, W, Ft)
                for i in range(nsg):
                    sgbuf[i] = W[dims[14] + i]
                model(6, to, Ys, P, W, W, Ft)
                out_delta[k_out] = Ft[0]
        out_t[k_out] = to
        for i in range(n):
            out_x[k_out, i] = Ys[i]
        for i in range(ne):
            out_est[k_out, i] = Ys[n + nz + i]
        for i in range(my):
            out_y[k_out, i] = sgbuf[i]
        for i in range(p * my):
            out_om[k_out, i] = sgbuf[my + i]
        k_out += 1
    return k_out

def _run(t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, RC, RA, RDD, out_t, out_x, out_u, out_est, out_thu,
         out_delta, out_y, out_om, counters, fstate, model):
    """Allocate the work arrays of one run and call :func:`_loop` (which allocates nothing)."""
    n, nz, ne, nb, p, q = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]
    m, my, q_used, nv, r = dims[6], dims[7], dims[8], dims[17], dims[10]
    o_est = dims[18]
    fs = dims[20]
    ns = tv.shape[1]
    na = n + nz + ne
    o_out = dims[21 + dims[9]]            # the first o_out estimator states feed only the estimate's rows
    nc = n + ne - o_out
    theta_g0 = P[o_est + 2 + q * p:o_est + 2 + q * p + p].copy() if fs == 1 or fs == 3 else np.zeros(p)
    nsg = my + p * my
    nodebuf = np.empty(4 * p * my + 4 * my)
    fsout = np.empty(4 * max(nb, 1))

    core = np.empty(nc, dtype=np.int64)
    for i in range(n):
        core[i] = i
    for i in range(ne - o_out):
        core[n + i] = n + nz + o_out + i
    a = y0.copy()
    b = b0.copy()
    F0 = np.empty(na)
    F1 = np.empty(na)
    Fs = np.empty(na)
    Ft = np.empty(na)
    Ys = np.empty(na)
    U = np.empty((ns, na))
    a1 = np.empty(na)
    err = np.empty(na)
    J = np.zeros((na, nc + 1))
    Jz = np.zeros((max(ne, 1), max(nz, 1)))
    S = np.empty((max(na, 2 * (nc + r)), max(na, nc)))
    piv = np.empty(max(na, nc + r), dtype=np.int64)
    wk = np.empty(nc + r)
    v_cur = np.empty(nv)
    bd = np.zeros(1 + p)
    bd_s = np.zeros(1 + p)
    bd_t = np.zeros(1 + p)
    mwork = np.empty((2 * p, p))
    Kd = np.empty((max(Hd.shape[0], 1), na))
    n_pred_max = int(opts[12])
    pts_all = np.zeros(n_pred_max + 3)    # times and (Delta, calY) of the last first-stage nodes: the predictor
    pdc_all = np.zeros((n_pred_max + 3, 1 + p))
    cts = np.zeros(4)
    cvals = np.zeros((4, max(nb, 1)))
    cdc = np.zeros((4, 1 + p))
    Om0 = np.zeros((p, my))
    Y0 = np.zeros(my)
    Om_nodes = np.zeros((3, p, my))
    Y_nodes = np.zeros((3, my))
    Bst = np.zeros((3, max(nb, 1)))
    rwork = _radau_work(p, my)
    err_b = np.zeros(max(nb, 1))
    hist_t = np.zeros(3)
    hist_v = np.zeros((3, nsg))
    hist_d = np.zeros((3, nsg))
    hz = np.empty(6)
    hcoef = np.empty((6, nsg))
    hQ = np.empty(6)
    sgbuf = np.empty(nsg)
    sig_end = np.empty(nsg)
    u_end = np.empty(m)
    thu_end = np.empty(q_used)
    v_end = np.empty(nv)
    return _loop(t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, RC, RA, RDD, out_t, out_x, out_u, out_est, out_thu,
                 out_delta, out_y, out_om, counters, fstate, model,
                 theta_g0, core, a, b, F0, F1, Fs, Ft, Ys, U, a1, err, J, Jz, S, piv, wk, v_cur, bd, bd_s, bd_t,
                 mwork, Kd, pts_all, pdc_all, cts, cvals, cdc, Om0, Y0, Om_nodes, Y_nodes, Bst, rwork, err_b, hist_t,
                 hist_v, hist_d, hz, hcoef, hQ, sgbuf, sig_end, u_end, thu_end, v_end, nodebuf, fsout)


@_hot
def _loop(t_eval, y0, b0, P, W, dims, opts, ta, tc, tv, Hd, RC, RA, RDD, out_t, out_x, out_u, out_est, out_thu,
          out_delta, out_y, out_om, counters, fstate, model,
          theta_g0, core, a, b, F0, F1, Fs, Ft, Ys, U, a1, err, J, Jz, S, piv, wk, v_cur, bd, bd_s, bd_t, mwork, Kd,
          pts_all, pdc_all, cts, cvals, cdc, Om0, Y0, Om_nodes, Y_nodes, Bst, rwork, err_b, hist_t, hist_v, hist_d,
          hz, hcoef, hQ, sgbuf, sig_end, u_end, thu_end, v_end, nodebuf, fsout):
    """The integration loop of :func:`_run` (see :func:`simulate_fast`); returns the status."""
    n, nz, ne, nb, p, q = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]
    m, my, q_used, nch = dims[6], dims[7], dims[8], dims[9]
    max_steps = dims[11]
    o_u, o_thu, o_Y, o_Om, o_v, nv = dims[12], dims[13], dims[14], dims[15], dims[16], dims[17]
    o_est, o_A = dims[18], dims[19]
    r = dims[10]
    fs = dims[20]               # first stage: 0 inside the block, 1 G+D's, 2 the estimator's (ops 7, 8), 3 nG+D's
    gd = fs != 0                # partitioned scheme
    tm, tme, tct, tgs = tv[0], tv[1], tv[2], tv[3]
    gam = opts[0]
    rtol, atol, h_first, h_max, h_min, dt_fixed = opts[1], opts[2], opts[3], opts[4], opts[5], opts[6]
    corr_tol = opts[8]
    U1 = opts[9]
    expo = opts[10]
    autonomous = opts[11] != 0.0
    ns = tm.shape[0]
    na = n + nz + ne
    nc = core.shape[0]
    N = t_eval.shape[0]
    gamma_g = P[o_est]
    mu = P[o_est + 2 + q * p + p] if fs == 3 else 0.0
    nsg = my + p * my
    n_pred_max = int(opts[12])
    n_pred = 0
    pts = pts_all[:4]
    pdc = pdc_all[:4]
    n_hist = 1
    have_poly = False
    nfev = 0
    njev = 0
    nlu = 0
    nsteps = 0
    nrej = 0
    ncorr = 0
    status = 0
    hmin_used = np.inf
    hmax_used = 0.0

    t = t_eval[0]
    if fs == 1 or fs == 3:
        _delta_calY(b, p, theta_g0, bd, mwork)
    elif fs == 2:
        model(7, 0.0, b, P, W, W, bd)
    model(0, t, a, P, bd, W, F0)
    nfev += 1
    for i in range(nv):
        v_cur[i] = W[o_v + i]
    for i in range(nsg):
        hist_v[1, i] = W[o_Y + i]
    model(4, 0.0, a, P, F0, W, hist_d[1])
    hist_t[1] = t
    for i in range(my):
        Y0[i] = W[o_Y + i]
    for i in range(p):
        for k in range(my):
            Om0[i, k] = W[o_Om + i * my + k]
    out_t[0] = t
    for i in range(n):
        out_x[0, i] = a[i]
    for i in range(m):
        out_u[0, i] = W[o_u + i]
    for i in range(q_used):
        out_thu[0, i] = W[o_thu + i]
    for i in range(ne):
        out_est[0, i] = a[n + nz + i]
    out_delta[0] = bd[0]
    for i in range(nsg):
        if i < my:
            out_y[0, i] = W[o_Y + i]
        else:
            out_om[0, i - my] = W[o_Y + i]
    k_out = 1
    counters[5] = 1

    h = dt_fixed if dt_fixed > 0.0 else h_first
    h_lu = -1.0
    jac_valid = False
    reject_streak = 0
    t_end = t_eval[N - 1]
    while k_out < N:
        h_try = min(h, h_max)
        landing = False
        if t + h_try >= t_end - 1e-12 * max(1.0, abs(t_end)):
            h_try = t_end - t
            landing = True
        elif t + 1.5 * h_try > t_end and dt_fixed <= 0.0:
            h_try = 0.5 * (t_end - t)   # avoid a sliver step at the end
        if h_try < h_min and not landing:
            status = -2
            break
        src = 1 if (gd and have_poly) else 0
        if not jac_valid:
            nfev += _jacobian(model, gd, t, a, F0, P, bd, W, J, Jz, core, v_cur, dims, autonomous,
                              src, pts, pdc, cts, cdc, bd_t, Ys, Ft)
            njev += 1
            jac_valid = True
            h_lu = -1.0
        if h_try != h_lu:
            if not _iteration_matrix(S, J, core, nc, n, nz, ne, nch, r, P, o_A, Jz, gd, 1.0 / (h_try * gam),
                                     piv, wk):
                status = -4
                break
            nlu += 1
            h_lu = h_try
        # ---- smooth block, then first stage; redo the smooth step if the prediction was poor --------
        errn = 0.0
        n_pass = 0
        while True:
            n_pass += 1
            k, ok = _ros_pass(model, gd, t, h_try, a, F0, P, W, ta, tc, tm, tme, tct, tgs, S, piv, J, U, Ys, Fs, a1,
                              err, F1, src, pts, pdc, cts, cdc, bd, bd_s, core, n, nch, r, wk)
            nfev += k
            if not ok:
                errn = 1e300
                break
            errn = _err_norm(err, a, a1, atol, rtol, 0, na)
            for i in range(m):
                u_end[i] = W[o_u + i]
            for i in range(q_used):
                thu_end[i] = W[o_thu + i]
            for i in range(nv):
                v_end[i] = W[o_v + i]
            for i in range(nsg):
                sig_end[i] = W[o_Y + i]
            if not gd:
                break
            for i in range(nsg):
                hist_v[2, i] = sig_end[i]
            model(4, 0.0, a1, P, F1, W, hist_d[2])
            hist_t[2] = t + h_try
            eb = _first_stage_step(b, bd, t, h_try, hist_t, hist_v, hist_d, n_hist, RC, RA, RDD, U1, gamma_g, mu,
                                   Om0, Y0, Om_nodes, Y_nodes, p, my, hz, hcoef, hQ, sgbuf, Bst, rwork, err_b, cts,
                                   cvals, cdc, theta_g0, mwork, atol, rtol, model, fs, P, W, nodebuf, fsout)
            errn = max(errn, eb)
            if eb >= 1e300:
                break
            # the estimate's rows at the end, with the new first stage
            for i in range(1 + p):
                bd_s[i] = cdc[3, i]
            for i in range(na):
                Ft[i] = F1[i]
            model(3, 0.0, a1, P, bd_s, W, Ft)
            if n_pass == 1:
                ec = 0.0
                for i in range(ne):
                    ii = n + nz + i
                    sc = atol + rtol * max(abs(a[ii]), abs(a1[ii]))
                    ec += (0.5 * h_try * (Ft[ii] - F1[ii]) / sc) ** 2
                ec = np.sqrt(ec / ne)
                if ec > corr_tol:
                    src = 2          # redo with this step's first-stage polynomial
                    ncorr += 1
                    continue
            for i in range(ne):
                F1[n + nz + i] = Ft[n + nz + i]
            break
        if dt_fixed > 0.0:
            if errn >= 1e300:
                status = -1
                break
            errn = 0.0
        if errn > 1.0:
            nrej += 1
            reject_streak += 1
            jac_valid = reject_streak < 2   # re-evaluate the Jacobian after two rejections in a row
            fac = 0.2 if errn >= 1e300 else max(0.2, 0.9 * errn ** (-expo))
            h = h_try * fac
            if h < h_min:
                status = -1 if errn >= 1e300 else -2   # -1: the step collapsed on a non-finite field
                break
            continue
        reject_streak = 0
        # ---- accept -----------------------------------------------------------------------------
        t_new = t + h_try if not landing else t_end
        if gd:
            for i in range(nb):
                b[i] = Bst[2, i]
            for i in range(1 + p):
                bd[i] = cdc[3, i]
            # predictor history: append this step's nodes, keep the last n_pred_max points
            k0 = 0 if n_pred == 0 else 1
            for k in range(k0, 4):
                pts_all[n_pred] = cts[k]
                for i in range(1 + p):
                    pdc_all[n_pred, i] = cdc[k, i]
                n_pred += 1
            if n_pred > n_pred_max:
                sh = n_pred - n_pred_max
                for k in range(n_pred_max):
                    pts_all[k] = pts_all[k + sh]
                    for i in range(1 + p):
                        pdc_all[k, i] = pdc_all[k + sh, i]
                n_pred = n_pred_max
            pts = pts_all[:n_pred]
            pdc = pdc_all[:n_pred]
            have_poly = True
        k_out = _write_outputs(model, gd, t, h_try, t_new, k_out, t_eval, a, a1, F0, F1, U,
                               Hd, Kd, P, W, dims, n_hist, hz,
                              hcoef, sgbuf, cts, cdc, bd, u_end, thu_end, sig_end,
                              Ys, Ft, out_t, out_x, out_u, out_est, out_thu, out_delta, out_y, out_om)
        counters[5] = k_out
        for i in range(na):
            a[i] = a1[i]
            F0[i] = F1[i]
        for i in range(nv):
            v_cur[i] = v_end[i]
        for i in range(my):
            Y0[i] = sig_end[i]
        for i in range(p):
            for k in range(my):
                Om0[i, k] = sig_end[my + i * my + k]
        if gd:
            for k in range(2):
                hist_t[k] = hist_t[k + 1]
                for i in range(nsg):
                    hist_v[k, i] = hist_v[k + 1, i]
                    hist_d[k, i] = hist_d[k + 1, i]
            n_hist = 2
        t = t_new
        nsteps += 1
        jac_valid = False
        hmin_used = min(hmin_used, h_try)
        hmax_used = max(hmax_used, h_try)
        if nsteps >= max_steps and k_out < N:
            status = -5
            break
        if dt_fixed > 0.0:
            h = dt_fixed
        else:
            fac = 5.0 if errn == 0.0 else min(5.0, max(0.2, 0.9 * errn ** (-expo)))
            if gd:
                fac = min(fac, 3.0)   # the first-stage prediction extrapolates over the next step
            h = h_try * fac
    counters[0] = nsteps
    counters[1] = nrej
    counters[2] = nfev
    counters[3] = njev
    counters[4] = nlu
    counters[6] = status
    counters[7] = ncorr
    fstate[0] = t
    fstate[1] = hmin_used
    fstate[2] = hmax_used
    if fstate.shape[0] >= 3 + na:   # the last accepted smooth state, for the caller's diagnosis of a failure
        for i in range(na):
            fstate[3 + i] = a[i]
    return status


def _driver_signature():
    """Explicit signature of :func:`_run`. The model is one first-class function argument
    ``model(op, t, y, P, bd, W, out)`` (see :func:`_generate`), so the driver is compiled
    once and kept in numba's on-disk cache for every model."""
    f8, i8, vd = types.float64, types.int64, types.void
    v1, v2 = types.float64[::1], types.float64[:, ::1]
    model_t = types.FunctionType(vd(i8, f8, v1, v1, v1, v1, v1))
    args = (v1, v1, v1, v1, v1, types.int64[::1], v1, v2, v2, v2, v2, v1, v2, v1,
            v1, v2, v2, v2, v2, v1, v2, v2, types.int64[::1], v1, model_t)
    return i8(*args), model_t


_RUN_DISPATCHER = []


def _driver():
    """The compiled driver (compiled, or loaded from numba's cache, on first use)."""
    if not _RUN_DISPATCHER:
        sig, _ = _driver_signature()
        with warnings.catch_warnings():
            # numba flags first-class function types as experimental; they are what lets the driver be cached
            warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
            _RUN_DISPATCHER.append(njit(sig, cache=True, error_model="numpy", fastmath=_FASTMATH)(_run))
    return _RUN_DISPATCHER[0]



_DRIVER_CACHE: dict = {}
_PREDICTOR_POINTS = 4  # points of the first-stage predictor (the last collocation polynomial; more extrapolate worse)


def simulate_fast(plant: Plant, regression: FilteredRegression, estimator: AbstractEstimator,
                  controller: CertaintyEquivalentController, *, theta, x0, t_final: float, sources=None,
                  t_eval=None, n_points: int = 2001, rtol: float | None = None, atol: float | None = None,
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
        ``GradientEstimator``); their functions must be numba-compilable.
        The estimator starts from its current state and is not modified.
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
    t_final = positive_scalar("t_final", t_final)
    if scheme not in ("auto", "partitioned", "block"):
        raise ValueError(f"scheme: expected 'auto', 'partitioned' or 'block', got {scheme!r}")
    field = None
    if isinstance(estimator, (GDEstimator, NormalizedGDEstimator)):
        fs = 1 if isinstance(estimator, GDEstimator) else 3
        if scheme == "block":
            raise ValueError("scheme: G+D runs only in the partitioned scheme (its first stage is too stiff for the "
                             "block); use scheme='auto'")
    elif isinstance(estimator, GradientEstimator):
        fs = 0
        if scheme == "partitioned":
            raise ValueError("scheme: the gradient estimator has no first stage to partition; use scheme='auto'")
    else:
        try:
            field = estimator.compiled_field()
        except (AttributeError, TypeError) as exc:
            raise FastCompileError(f"engine='fast': estimator of type {type(estimator).__name__} is not supported "
                                   f"({exc}); use engine='scipy'") from None
        fs = 2 if field.first_step is not None and scheme != "block" else 0
        if scheme == "partitioned" and fs == 0:
            raise ValueError(f"scheme: {type(estimator).__name__} offers no separate first-stage step; "
                             "use scheme='auto'")
    gd = fs != 0
    rtol_default = {0: 3e-8 if field is not None else 3e-7, 1: 3e-7, 2: 1.5e-7, 3: 3e-7}[fs]
    rtol = tolerance_arg("rtol", rtol_default if rtol is None else rtol)
    atol = tolerance_arg("atol", rtol_default * 1e-2 if atol is None else atol)
    first_step = positive_scalar("first_step", first_step)
    max_step = max_step_arg(max_step)
    min_step = nonnegative_scalar("min_step", min_step)
    corr_tol = positive_scalar("corr_tol", corr_tol)
    if dt is not None:
        dt = positive_scalar("dt", dt)
    max_steps = integer_arg("max_steps", max_steps, 1)
    if not isinstance(method, str) or method not in _METHODS:
        raise ValueError(f"method: expected one of {sorted(_METHODS)}, got {method!r}")
    tab = _METHODS[method]
    t_eval = np.ascontiguousarray(output_times(t_eval, n_points, t_final, from_zero=True))
    if not isinstance(controller, CertaintyEquivalentController):
        what = ("a DynamicController (a controller with its own state, remark P1)"
                if hasattr(controller, "n_c") else f"an input of type {type(controller).__name__} (open loop)")
        raise FastCompileError(f"engine='fast': {what} is not implemented in the compiled loop; use engine='scipy'")
    proj = None
    if getattr(estimator, "projection", None) is not None:
        try:
            proj = estimator.compiled_projection()
        except (AttributeError, TypeError) as exc:
            raise FastCompileError(f"engine='fast': the estimator's parameter projection is not implemented in the "
                                   f"compiled loop ({exc}); use engine='scipy', a Box or projection=None") from None
    loop = ClosedLoop(plant, regression, estimator, controller, theta=theta, sources=sources)
    s0 = loop.start(x0)
    n = plant.n
    x0 = s0[:n]
    e0 = estimator.state
    est0 = estimator.output(e0).copy()

    t_build = time.perf_counter()
    funcs, L, info = _build(plant, regression, estimator, controller, sources, est0, x0, loop.theta, gd, field,
                            fs, 0 if proj is None else proj.size)
    t_build = time.perf_counter() - t_build

    p, my, r = L.p, L.my, L.r
    Z0 = s0[n:n + regression.n_states].reshape(r, L.nch_full)
    z0 = np.ascontiguousarray(Z0[:, L.ch_src].T).ravel()          # channel-major
    if gd:
        b0 = e0[:L.nb].copy()
        y0 = np.concatenate([x0, z0, est0])
    else:
        b0 = np.zeros(1)
        y0 = np.concatenate([x0, z0, e0])
    F = regression.filter
    P = np.zeros(L.nP)
    P[L.o_theta:L.o_theta + L.q_pl] = loop.theta
    if L.nE:
        P[L.o_E:L.o_E + L.nE] = info["E0"] if not callable(sources) else 0.0
    P[L.o_A:L.o_A + r * r] = np.asarray(F.A, dtype=float).ravel()
    P[L.o_B:L.o_B + r] = F.B
    P[L.o_C:L.o_C + r] = F.C
    if fs == 1 or fs == 3:
        P[L.o_est:L.o_est + estimator._params.size] = estimator._params
    elif field is not None:
        P[L.o_est:L.o_est + field[2].size] = field[2]
    else:
        P[L.o_est:L.o_est + 2] = (0.0, estimator.gamma)
    if proj is not None:
        P[L.o_proj:L.o_proj + proj.size] = proj
    W = np.zeros(L.nW)
    dims = np.array([n, L.nz, L.ne, L.nb, p, L.q, L.m, my, L.q_used, L.nch, r, max_steps,
                     L.o_u, L.o_thu, L.o_Y, L.o_Om, L.o_v, L.nch_full, L.o_est, L.o_A, fs]
                    + L.ch_src.tolist() + [L.o_out], dtype=np.int64)
    opts = np.array([tab.gamma, rtol, atol, first_step, min(max_step, t_final), min_step,
                     0.0 if dt is None else dt, 0.0, corr_tol, _RADAU_U1, 1.0 / (tab.order_err + 1),
                     1.0 if info["autonomous"] else 0.0, float(_PREDICTOR_POINTS)])
    N = t_eval.size
    out = dict(t=np.zeros(N), x=np.zeros((N, n)), u=np.zeros((N, L.m)), est=np.zeros((N, est0.size if gd else L.ne)),
               thu=np.zeros((N, L.q_used)), delta=np.zeros(N), y=np.zeros((N, my)), om=np.zeros((N, p * my)))
    counters = np.zeros(8, dtype=np.int64)
    fstate = np.zeros(3 + y0.size)      # t, h_min and h_max used, the last accepted smooth state
    t_run = time.perf_counter()
    error = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)  # first-class functions, see _driver
            _driver()(t_eval, y0, b0, P, W, dims, opts, tab.a, tab.C, np.vstack([tab.m, tab.e, tab.c, tab.d]),
                      np.ascontiguousarray(tab.H), _RADAU_C, _RADAU_A, _RADAU_DD, out["t"], out["x"], out["u"],
                      out["est"], out["thu"], out["delta"], out["y"], out["om"], counters, fstate, funcs["model"])
        status = int(counters[6])
    except (ArithmeticError, ValueError) as exc:  # e.g. ZeroDivisionError raised in a user function
        error = exc
        status = _NONFINITE
    t_run = time.perf_counter() - t_run
    k = int(counters[5])
    nonfinite = None
    if error is not None:
        message = (f"stopped: {type(error).__name__} raised inside the compiled loop ({error}); "
                   f"outputs end at t = {out['t'][max(k - 1, 0)]:.6g}")
    elif status == _NONFINITE:
        nonfinite = _diagnose_nonfinite(loop, estimator, gd, fstate, n, z0.size, min_step)
        what = (f"{nonfinite['signal']} became non-finite (NaN or inf)" if nonfinite["signal"] != _UNKNOWN
                else f"non-finite {_UNKNOWN} (NaN or inf)")
        message = (f"stopped: {what} at t = {nonfinite['t']:.6g} (the step size collapsed there); "
                   f"outputs end at t = {out['t'][max(k - 1, 0)]:.6g}, the last output time before it")
    else:
        message = _MESSAGES[status].format(t=fstate[0], hmin=min_step, max_steps=max_steps)
    sl = {key: val[:k] for key, val in out.items()}
    rows = ("x", "u", "est", "thu", "y", "om")
    if not all(np.isfinite(sl[key]).all() for key in rows + ("delta",)):
        finite = np.isfinite(sl["delta"])
        for key in rows:
            finite &= np.all(np.isfinite(sl[key]), axis=1)
        k = int(np.argmin(finite))
        sl = {key: val[:k] for key, val in sl.items()}
        status = min(status, _NONFINITE)
        if error is None and nonfinite is None and status == _NONFINITE:
            message = _MESSAGES[_NONFINITE].format(t=sl["t"][-1] if k else 0.0)
            nonfinite = dict(signal="state or estimate", t=float(sl["t"][-1]) if k else 0.0,
                             t_last_step=float(sl["t"][-1]) if k else 0.0)
    xs = _x_star_on(controller, sl["t"], n)
    if field is not None and not gd:     # the estimator's whole state was integrated: report its estimate
        sl["est"] = sl["est"][:, L.o_out:]
    settings = dict(settings or {}, engine="fast",
                    method=f"{tab.name} (x, z, estimate) + Radau IIA (first stage)" if gd else tab.name,
                    scheme=("partitioned" if gd else "block") + f" ({type(estimator).__name__})",
                    rtol=rtol, atol=atol, dt=dt, first_step=first_step, max_step=max_step, min_step=min_step,
                    corr_tol=corr_tol,
                    h_min_used=float(fstate[1]) if np.isfinite(fstate[1]) else None, h_max_used=float(fstate[2]),
                    n_rejected=int(counters[1]), n_corrected=int(counters[7]),
                    build_seconds=t_build, run_seconds=t_run)
    return SimulationResult(
        t=sl["t"], x=sl["x"], u=sl["u"], theta_hat=sl["est"], theta_used=sl["thu"],
        delta=sl["delta"] if gd or field is not None else None, y=sl["y"], omega=sl["om"].reshape(-1, p, my), x_star=xs,
        theta_true=None if theta_true_estimate is None else np.asarray(theta_true_estimate, dtype=float),
        status=status, message=message, nfev=int(counters[2]), njev=int(counters[3]), nlu=int(counters[4]),
        nsteps=int(counters[0]), engine="fast", settings=settings, nonfinite=nonfinite)


_UNKNOWN = "state or estimate (or the regression signals Y, Omega)"


def _diagnose_nonfinite(loop: ClosedLoop, estimator, gd: bool, fstate, n: int, nz: int, min_step: float) -> dict:
    """Which signal made the compiled loop's step collapse just after its last accepted time ``fstate[0]``.

    The kernel only knows that the field of the trial steps was non-finite for every step size down to
    ``min_step``; the signals that can be computed from ``(x, estimate)`` alone (``u``, sources, ``y_p``,
    the plant field) are evaluated at the last accepted state and just after it (the last step sizes
    tried, ``x`` frozen and Euler-extrapolated); when none is non-finite there the state, the estimate
    or the regression signals are blamed together.
    """
    t = float(fstate[0])
    a = np.asarray(fstate[3:], dtype=float)
    x = a[:n]
    tail = a[n + nz:]
    found = None
    try:
        estimate = tail if gd else np.asarray(estimator.output(tail), dtype=float)
        found = loop.first_nonfinite(t, x, estimate)
        if found is None:
            _, u_p = loop._controls(t, x, estimate)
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
                    found = loop.first_nonfinite(t + h, xk, estimate)
                    if found is not None:
                        break
                if found is not None:
                    break
    except Exception:   # the diagnosis must not mask the failure (a user function refusing the probe)
        found = None
    if found is None:
        found = _UNKNOWN
    return dict(signal=found, t=t, t_last_step=t)


def _x_star_on(controller: CertaintyEquivalentController, t: np.ndarray, n: int):
    """Desired state at the output times (None without one); a constant set point is broadcast."""
    x0 = controller.x_star(0.0 if t.size == 0 else float(t[0]))
    if x0 is None:
        return None
    if not callable(controller._x_star):
        return np.broadcast_to(np.asarray(x0, dtype=float).reshape(n), (t.size, n)).copy()
    return np.array([controller.x_star(tk) for tk in t]).reshape(t.size, n)


def _regression_key(regression):
    if isinstance(regression, PBEP):
        pb = regression.power_balance
        return ("pbep", tuple((t.name, t.phi, t.G, t.size, t.sign, t.highpass, t.args) for t in pb.terms),
                tuple(pb._b_low), pb.b_S, pb.combined_form)
    if isinstance(regression, StandardLRE):
        return ("lre", regression.w_f, regression.b_f, regression.phi_g, regression.B_g, regression.n,
                regression.n_p, regression.n_w)
    return ("other", id(regression))


def _build(plant, regression, estimator, controller, sources, est0, x0, theta, gd, field=None, fs=None, n_proj=0):
    """Generated and compiled model code, cached on the identity of the user's functions and the structure."""
    G = estimator.G if gd or field is not None else None
    kernels = None if field is None else (field.field, field.mix, field.params.size, field.n1, field.first_step)
    src_key = sources if callable(sources) else ("const", None if sources is None else np.size(sources))
    key = (plant.f, plant.g, plant.h, plant.j, plant.n, plant.m, plant.n_p, plant.q, controller.beta,
           controller.recover, src_key, _regression_key(regression), regression.filter.order,
           regression.n_low, regression.n_high, regression.p, regression.m, G, gd, est0.size, estimator.p, kernels, fs,
           n_proj)
    hit = _DRIVER_CACHE.get(key)
    if hit is None:
        Om_map, Y_map = _assembly_maps(regression)
        G_disp = None
        if G is not None:
            G_disp = _as_dispatcher("G", G)
            _probe("G", G_disp, (est0.copy(),))
        hit = _generate(plant, regression, controller, sources, est0, x0, theta, gd, G_disp, Om_map, Y_map, field,
                        estimator._params.size if fs == 3 else None, n_proj)
        _DRIVER_CACHE[key] = hit
    funcs, L, info = hit
    info = dict(info)
    if plant.n_sources and not callable(sources):
        info["E0"] = np.asarray(sources, dtype=float).reshape(plant.n_sources)
    return funcs, L, info
