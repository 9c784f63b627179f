"""Compiled closed-loop simulation that exploits the loop's structure (``engine="fast"``).

The adaptive loop of Proposition 3 splits into two blocks:

* the *smooth block* ``a = (x, xc, z, theta_hat)``: plant, the state ``xc`` of a
  dynamic controller (remark P1; none for a static one), regression filters and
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
finite differences (a dynamic controller's ``xc`` counts with ``x``), the filter block is exact and, for G+D, the linear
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
of every call wherever numba's pruning gives up. The work arrays are
allocated in Python (:func:`.layout.work_arrays`), so nothing compiled allocates. Every user function is
compiled (counted) by the probes before the model is, so none is ever
compiled for the first time from uncounted code (it would inherit the
setting, and fail, if it allocates).

Layout (one concept a module): :mod:`.status` (statuses, messages, the compile error),
:mod:`.jit` (the numba settings every kernel shares; numba-private internals live in
:mod:`powerbalance._numba_compat` alone), :mod:`.tableaus` (Rosenbrock and Radau constants),
:mod:`.layout` (the named tuples the driver receives: sizes and offsets, options, tableau, outputs, work
arrays), :mod:`.codegen` (generated source and the user functions it calls), :mod:`.controller` (the
controller's part of the generated model: ``u`` and a dynamic controller's rows), :mod:`.model` (the
generated model of a loop and its layout), :mod:`.kernels` (LU, dense output,
interpolation), :mod:`.first_stage` (the partitioned first stage), :mod:`.rosenbrock` (one
step of the smooth block), :mod:`.driver` (the integration loop: step control, trial step, acceptance, dense output), :mod:`.api`
(:func:`simulate_fast`). :mod:`powerbalance.fast` is the user-facing name.
"""

from __future__ import annotations

from .api import simulate_fast
from .status import FastCompileError
from .tableaus import RODAS4, RODAS5P, ROS34PW2

__all__ = ["FastCompileError", "simulate_fast", "ROS34PW2", "RODAS4", "RODAS5P"]
