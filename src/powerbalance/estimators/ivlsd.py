"""IV-LS+D: LS+D with instruments from an auxiliary model of the loop (a noise-aware online estimator).

Why
---
Under measurement noise ``x_m = x + v`` the regressor ``Omega`` holds filtered
products of noisy states, so ``int Omega Omega^T`` and ``int Omega Y`` of the
least-squares first stage of :class:`~powerbalance.estimators.LSDEstimator`
collect products of the noise that do not average out (errors in variables):
its estimate of ``G(theta)`` is biased whatever its gain or forgetting
(BENCHMARKS.md, "Robustness (issue 4)"; ``benchmarks/bench_online_noise.py``).

First stage: instrumental variables
-----------------------------------
The least-squares moments are replaced by cross moments with an *instrument*
``Z``, correlated with the noise-free ``Omega`` but not with the noise::

    M' = -beta M + Z Omega^T,        M(0) = 0
    N' = -beta N + Z Y,              N(0) = 0
    psi' = -beta psi,                psi(0) = 1 / f0
    R' = -beta R + Z Z^T,            R(0) = 0           (only with ``T_span``, see below)

``Z = Omega(x_a)`` is the same regressor (same power balance, same filters)
along an *auxiliary model* of the loop run inside the estimator::

    x_a' = f(x_a, theta_m) + g(x_a, theta_m) u_pa,   u_pa = col(u_a(x_a, theta_m, t), E(t))
    theta_f' = (theta_hat - theta_f) / tau_m,         theta_m = clip(theta_f, model_lower, model_upper)

``u_a`` is the loop's controller applied to ``x_a`` (a *closed-loop* auxiliary
model: the circuit's ``x1`` has no dissipation, so a copy driven open loop would
drift) or, in an open-loop experiment (:class:`~powerbalance.inputs.OpenLoop`),
the same prescribed input. The estimator sees only ``(Y, Omega)``, as every
estimator here, so it needs neither the measured state nor the applied input.

``theta_f`` is ``theta_hat`` low-passed with time constant ``tau_m``. It matters:
the second stage moves ``theta_hat`` within tens of ms in response to the
*current* equation error, the auxiliary loop follows ``theta_m`` as fast (its
set point moves with it) and the high-pass channels of ``Z`` then carry the
current noise; ``Z`` correlated with the noise brings the bias back (measured
on the circuit at 20 dB, filter ``F1``, no warm-up, two and three seeds: theta1
+28 % and +345 % off with ``tau_m = 0``, within 3.2 % with ``tau_m = 1 s``). Take
``tau_m`` several times the filter's time constant and the noise's correlation time; ``0`` uses ``theta_hat`` itself.

Mixing (the IV form of LS+D's): ``M`` is not symmetric; with ``M = U diag(s) V^T``::

    Delta = prod_i r_i,  r_i = s_i / sqrt(s_i^2 + psi^2)     ( = |det M| / sqrt(det(M^T M + psi^2 I)) )
    calY  = V diag(c_i) U^T N,   c_i = Delta / s_i = prod_{j != i} r_j / sqrt(s_i^2 + psi^2)

so that ``N = M G`` (exact regression) gives ``calY = Delta G`` to rounding,
``0 <= Delta < 1``, and each excited direction saturates as for LS+D (to which
this reduces, with ``s / sqrt(s^2 + psi^2)`` in place of ``lambda / (lambda + psi)``,
when ``Z = Omega``). Noise-free, ``N = M G`` holds whatever ``Z`` is: the
auxiliary model only has to make ``M`` non-singular, it need not match the
plant (it does not while ``theta_hat`` is wrong).

Second stage: eq. (thet) with an information-chosen ``T``
---------------------------------------------------------
The second stage is eq. (thet), ``theta_hat' = gamma Delta P T (calY - Delta G(theta_hat))``.
With ``T_span`` the matrix ``T`` may vary in time within a family the user
declares monotone, ``T(t) = T + diag(c(t)) T_span`` with ``c_i`` in ``[c_min_i, c_max_i]``
(circuit: ``T G = (theta1 + c theta1^2, theta2)``, strongly monotone with
``rho = 1`` on ``theta_hat1 + theta1 >= 0`` for every ``c >= 0``; §5.1:
``theta + c theta^2``). Because the bound ``V' <= -rho gamma Delta^2 |theta_tilde|^2``
of ``V = |theta_tilde|^2 / 2`` (A4 in its P-form) holds for every member, noise-free
convergence does not depend on how ``c(t)`` is chosen. It is chosen to
minimise the variance of ``t_i^T G_hat`` (see :meth:`IVLSDEstimator.T_of`).
Why: the PBEP over-parameterises (circuit: ``G = (theta1, theta1^2, theta2)``),
and along a regulated run the two storage channels become collinear, so one
combination of ``(G1, G2)`` is barely excited (eigenvalue ~0.3 against ~1e4).
Under noise ``G_hat`` is then poor along that combination, and the paper's
``T = [[1, 0, 0], [0, 0, 1]]`` reads ``theta1`` from ``G1`` alone: with ideal
instruments and the fixed ``T`` the circuit's theta1 is ~200 % off at 20 dB,
and ~7 % with the best fixed ``c`` (which depends on the unknown plant).
Choosing ``c`` from the data is what makes ``theta1`` usable.

The family is monotone only where the user's bound holds: for the circuit
``(theta_hat1 - theta1)(1 + c (theta_hat1 + theta1))`` changes sign for
``theta_hat1 < -1/c - theta1``, and a run that strays there diverges; project
onto ``theta_hat >= 0`` (a :class:`~powerbalance.estimators.Box`).

State: ``[M (p*p), N (p), psi, t, x_a (n), z_a (regression filter states), R (p*p, with T_span),
theta_f (q, with tau_m > 0), theta_hat (q)]``.

Parameters
----------
G, T, P, gamma, theta0, G_jacobian, projection, f0, beta, theta_g0
    As for :class:`~powerbalance.estimators.LSDEstimator`.
plant : Plant
    The model of the plant (its ``f``, ``g``, ``h`` at ``theta_m``).
regression : FilteredRegression
    The regression of the loop (same filter): ``Z`` is its ``Omega`` along ``x_a``.
controller : CertaintyEquivalentController or OpenLoop (an AbstractInput)
    What drives the auxiliary model: ``u_a = controller(t, x_a, theta_m)``.
x0 : array_like (n,)
    Initial state of the auxiliary model (the nominal initial state of the plant).
sources : array_like or callable ``t -> (n_p - m,)``, optional
    Known external sources ``E``, as for :func:`powerbalance.simulate`.
T_span : array_like (q, p), optional
    Directions along which the rows of ``T`` may move (None: ``T`` fixed, the paper's eq. (thet)).
c_min, c_max : array_like (q,), optional
    Bounds of ``c`` (default 0 and 1e3); the user asserts that ``T + diag(c) T_span`` makes ``T G``
    strongly P-monotone, with one ``rho``, for every ``c`` in ``[c_min, c_max]`` on the set
    ``theta_hat`` lives in (circuit: ``theta_hat1 >= 0``, kept by a projection).
tau_m : float >= 0, default 1
    Time constant of ``theta_f`` (s).
psi0, tau_psi : float > 0, optional
    Warm-up of the mixing: ``psi(t) = e^{-beta t} (1/f0 + (psi0 - 1/f0) e^{-t/tau_psi})``
    (default ``psi0 = 1/f0``: no warm-up; ``tau_psi = 1`` s). ``psi`` is the prior weight
    of ``Delta`` (each factor is ``s_i / sqrt(s_i^2 + psi^2)``): a large ``psi0`` keeps
    ``Delta ~ 0`` while ``M`` holds mostly noise (the first ~0.5 s of a noisy run from
    ``x(0) = 0``), instead of letting the second stage chase it (measured on the circuit
    at 40 dB without it: ``theta_hat2(0.3 s) ~ 70``, and from one seed of five the loop
    locked at ``x ~ 0`` with ``theta_hat2 = 113``). The mixing identity
    ``calY = Delta G`` holds for any ``psi(t)``; noise-free convergence is delayed
    by about ``tau_psi ln(psi0 f0)`` at most.
model_lower, model_upper : array_like (q,), optional
    Bounds of ``theta_m`` (default ``-inf``, ``inf``): keep the model defined
    (the circuit's ``f`` divides by ``theta1^alpha``).

Notes
-----
The continuous face (:meth:`rhs`, used by :func:`powerbalance.simulate`) is the
reference. The sampled face (:meth:`update`) holds ``Z``, ``Omega``, ``Y`` and
``T`` over a step (as LS+D does ``Omega``, ``Y``) and advances the auxiliary
model over the step with scipy's ``solve_ivp`` (Radau) at the held ``theta_m``:
valid at any step, but a Python-speed step; there is no compiled step
(:meth:`compiled_step` raises, and ``engine="fast"`` does not run it).

Cost: the state is about twice LS+D's (circuit with ``F1``: 34 entries against 15)
and the right-hand side runs the auxiliary model in Python; with measurement
noise a 20 s circuit run takes ~20-60 s with LSODA at ``rtol = 1e-5`` (LS+D ~15-25 s)
on a shared 2-core machine.

References
----------
Söderström T, Stoica P. *Instrumental variable methods for system identification*, Springer 1983
(IV with instruments from an auxiliary model; the bootstrap/iterative IV).
Young P C. *Recursive Estimation and Time-Series Analysis*, Springer 2011, ch. 7-8 (recursive IV, RIVC).
Wang L, Ortega R, Bobtsov A, Romero J, Yi B. arXiv:2108.08436 (G+D; the mixing and second stage).

Examples
--------
>>> import numpy as np, powerbalance as pb
>>> from powerbalance.examples import ph_lti as ex
>>> reg = ex.pbep(10.0)
>>> ctrl = pb.CertaintyEquivalentController(ex.beta, m=1)
>>> est = IVLSDEstimator(G=ex.G, T=[[1.0, 0.0]], P=[[1.0]], gamma=10.0, theta0=[4.0], f0=1e6,
...                      plant=ex.plant, regression=reg, controller=ctrl, x0=[0.0, 1.0],
...                      T_span=[[0.0, 1.0]], c_max=[10.0], model_lower=[0.1])
>>> r = pb.simulate(ex.plant, reg, est, ctrl, theta=ex.THETA, x0=[0.0, 1.0], t_final=5.0, stall=None)
>>> round(float(r.theta_hat[-1, 0]), 6)
2.0
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numba import njit

from .._validation import as_sources, as_vector, nonnegative_scalar, positive_scalar, reject_unknown
from . import _kernels as K
from . import _kernels_ext as KX
from .mixing import MixingEstimator
from .projection import project_checked, tangent_checked

__all__ = ["IVLSDEstimator", "iv_mixing"]


@njit(cache=True)
def iv_mixing(M, N, psi, calY):
    """Mixing of a (non-symmetric) cross-moment pair ``(M, N)``; returns ``Delta`` (see the module docstring)."""
    p = M.shape[0]
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(N))):
        for k in range(p):
            calY[k] = np.nan
        return np.nan
    U, s, Vt = np.linalg.svd(M)
    r = np.empty(p)
    d = np.empty(p)
    for i in range(p):
        d[i] = np.sqrt(s[i] * s[i] + psi * psi)
        r[i] = s[i] / d[i] if d[i] > 0.0 else 0.0
    delta = 1.0
    for i in range(p):
        delta *= r[i]
    for k in range(p):
        calY[k] = 0.0
    for i in range(p):
        if not d[i] > 0.0:
            continue
        c = 1.0 / d[i]
        for j in range(p):
            if j != i:
                c *= r[j]
        uN = 0.0
        for k in range(p):
            uN += U[k, i] * N[k]
        for k in range(p):
            calY[k] += c * uN * Vt[i, k]
    return delta


@njit(cache=True)
def iv_mix(work, params, p, q, calY):
    M = work[:p * p].reshape(p, p)
    N = work[p * p:p * p + p]
    return iv_mixing(np.ascontiguousarray(M), N.copy(), work[p * p + p], calY)


@njit(cache=True)
def span_T(M, R, psi, T0, T_span, c_min, c_max, rows, T_out):
    """``T(t) = T0 + diag(c) T_span`` (see :meth:`IVLSDEstimator.T_of`), written into ``T_out``."""
    q, p = T0.shape
    for i in range(q):
        for j in range(p):
            T_out[i, j] = T0[i, j]
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(R))):
        return
    U, s, Vt = np.linalg.svd(M)
    f = np.zeros(p)
    for k in range(p):
        den = s[k] * s[k] + psi * psi
        if den > 0.0:
            f[k] = s[k] / den
    a0 = np.empty(p)
    a1 = np.empty(p)
    w0 = np.empty(p)
    w1 = np.empty(p)
    for i in range(q):
        if not rows[i]:
            continue
        for k in range(p):
            v0 = 0.0
            v1 = 0.0
            for j in range(p):
                v0 += Vt[k, j] * T0[i, j]
                v1 += Vt[k, j] * T_span[i, j]
            w0[k] = f[k] * v0
            w1[k] = f[k] * v1
        for j in range(p):
            v0 = 0.0
            v1 = 0.0
            for k in range(p):
                v0 += U[j, k] * w0[k]
                v1 += U[j, k] * w1[k]
            a0[j] = v0
            a1[j] = v1
        num = 0.0
        d = 0.0
        for j in range(p):
            Ra1 = 0.0
            for k in range(p):
                Ra1 += R[j, k] * a1[k]
            num += a0[j] * Ra1
            d += a1[j] * Ra1
        c = -num / d if d > 0.0 else 0.0
        if not c > c_min[i]:     # also NaN
            c = c_min[i]
        if c > c_max[i]:
            c = c_max[i]
        for j in range(p):
            T_out[i, j] = T0[i, j] + c * T_span[i, j]


def _require(name: str, obj, what: str, attrs) -> None:
    missing = [a for a in attrs if not hasattr(obj, a)]
    if missing:
        raise TypeError(f"{name}: expected {what}, got {type(obj).__name__} (no {', '.join(missing)})")


class IVLSDEstimator(MixingEstimator):
    __doc__ = __doc__

    _mix_kernel = staticmethod(iv_mix)

    def __init__(self, *, G: Callable, T, P, gamma, theta0, plant, regression, controller, x0, sources=None,
                 f0=1e4, beta=0.0, theta_g0=None, model_lower=None, model_upper=None, T_span=None,
                 c_min=None, c_max=None, tau_m=1.0, psi0=None, tau_psi=1.0, G_jacobian: Callable | None = None,
                 projection=None, **kwargs):
        reject_unknown("IVLSDEstimator", kwargs)
        # Protocols, not classes: the estimators sit below the model and regression layers (tests/test_layering.py).
        _require("plant", plant, "a Plant", ("dynamics", "output", "n", "q", "n_sources"))
        _require("regression", regression, "a FilteredRegression", ("evaluate", "initial_state", "n_states", "p"))
        _require("controller", controller, "a CertaintyEquivalentController or an OpenLoop", ("m",))
        if not callable(controller):
            raise TypeError(f"controller: expected a CertaintyEquivalentController or an OpenLoop (callable "
                            f"(x, theta, t) -> u), got {type(controller).__name__}")
        p = None if theta_g0 is None else as_vector("theta_g0", theta_g0).size
        self._init_second_stage(G=G, T=T, P=P, gamma=gamma, theta0=theta0, p=p,
                                p_name="G" if theta_g0 is None else "theta_g0", G_jacobian=G_jacobian)
        p, q = self.p, self.q
        if regression.p != p:
            raise ValueError(f"regression: expected p = {p} regressors (from G), got p = {regression.p}")
        if plant.q != q:
            raise ValueError(f"plant: expected q = {q} parameters (from theta0), got q = {plant.q}")
        self.f0 = positive_scalar("f0", f0)
        self.beta = nonnegative_scalar("beta", beta)
        self.psi0 = 1.0 / self.f0 if psi0 is None else positive_scalar("psi0", psi0)
        self.tau_psi = positive_scalar("tau_psi", tau_psi)
        self.theta_g0 = np.zeros(p) if theta_g0 is None else as_vector("theta_g0", theta_g0, p)
        self.plant, self.regression, self.controller = plant, regression, controller
        self.x0 = as_vector("x0", x0, plant.n)
        self._sources = as_sources(sources, plant.n_sources)
        self.model_lower = np.full(q, -np.inf) if model_lower is None else as_vector("model_lower", model_lower, q)
        self.model_upper = np.full(q, np.inf) if model_upper is None else as_vector("model_upper", model_upper, q)
        if np.any(self.model_lower > self.model_upper):
            raise ValueError("model_lower, model_upper: expected model_lower <= model_upper")
        if T_span is None:
            self.T_span, self.c_min, self.c_max, self._rows = None, None, None, []
        else:
            self.T_span = np.asarray(T_span, dtype=float).reshape(q, p)
            self.c_max = np.full(q, 1e3) if c_max is None else as_vector("c_max", c_max, q)
            self.c_min = np.zeros(q) if c_min is None else as_vector("c_min", c_min, q)
            if np.any(self.c_min > self.c_max) or not np.all(np.isfinite(self.c_min)):
                raise ValueError(f"c_min, c_max: expected finite c_min <= c_max, got {self.c_min} and {self.c_max}")
            self.T_span = np.ascontiguousarray(self.T_span)
            self._rows = [i for i in range(q) if np.any(self.T_span[i] != 0.0)]
            self._row_mask = np.array([i in self._rows for i in range(q)])
        self._T0 = np.ascontiguousarray(self.T, dtype=float)
        o = p * p + p + 1                  # M, N, psi
        self._o_t = o                      # clock
        self._o_x = o + 1                  # x_a
        self._o_z = self._o_x + plant.n    # z_a
        self._o_R = self._o_z + regression.n_states   # R = int Z Z^T (only with T_span)
        self.tau_m = nonnegative_scalar("tau_m", tau_m)
        self._o_f = self._o_R + (p * p if self.T_span is not None else 0)   # theta_f (only with tau_m > 0)
        self._n1 = self._o_f + (q if self.tau_m > 0.0 else 0)
        self._params = np.concatenate([[self.beta, self.gamma], self._PT.ravel(), self.theta_g0, [self.f0]])
        self._finish_init(projection)
        self.backend = "python"

    # -- auxiliary model ------------------------------------------------
    def model_theta(self, theta_hat) -> np.ndarray:
        """``theta_m = clip(theta_hat, model_lower, model_upper)``: the parameters of the auxiliary model."""
        return np.minimum(np.maximum(np.asarray(theta_hat, dtype=float), self.model_lower), self.model_upper)

    def _aux_ports(self, t, xa, th_m):
        u = np.atleast_1d(np.asarray(self.controller(t, xa, th_m), dtype=float))
        u_p = np.concatenate([u, np.atleast_1d(np.asarray(self._sources(t), dtype=float))])
        return u_p, self.plant.output(t, xa, u_p, th_m)

    def _aux_field(self, t, xa, za, th_m):
        """``(dx_a, dz_a, Z)`` of the auxiliary model and its regressor."""
        u_p, y_p = self._aux_ports(t, xa, th_m)
        dxa = self.plant.dynamics(t, xa, u_p, th_m)
        dza, _, Z = self.regression.evaluate(za, xa, u_p, y_p)
        return dxa, dza, Z

    def _first_initial(self) -> np.ndarray:
        p = self.p
        th_m = self.model_theta(self.theta0)
        u_p, y_p = self._aux_ports(0.0, self.x0, th_m)
        z0 = self.regression.initial_state(self.x0, u_p, y_p)
        R0 = np.zeros(p * p if self.T_span is not None else 0)
        thf0 = self.theta0 if self.tau_m > 0.0 else np.zeros(0)
        return np.concatenate([np.zeros(p * p + p), [self.psi_at(0.0), 0.0], self.x0, z0, R0, thf0])

    def psi_at(self, t) -> float:
        """``psi(t) = e^{-beta t} (1 / f0 + (psi0 - 1 / f0) e^{-t / tau_psi})``: the prior weight of the mixing."""
        return float(np.exp(-self.beta * t) * (1.0 / self.f0 + (self.psi0 - 1.0 / self.f0) * np.exp(-t / self.tau_psi)))

    def _dpsi_at(self, t) -> float:
        e = np.exp(-t / self.tau_psi)
        extra = (self.psi0 - 1.0 / self.f0) * e
        return float(np.exp(-self.beta * t) * (-self.beta * (1.0 / self.f0 + extra) - extra / self.tau_psi))

    def _theta_model_of(self, state) -> np.ndarray:
        """``theta_m`` at a flat state: the clipped ``theta_f`` (``tau_m > 0``) or ``theta_hat``."""
        th = state[self._o_f:self._n1] if self.tau_m > 0.0 else state[self._n1:]
        return self.model_theta(th)

    # -- the choice of T ------------------------------------------------
    def T_of(self, state) -> np.ndarray:
        """``T(t) = T + diag(c) T_span`` at a flat state (``T`` itself without ``T_span``).

        Row ``i`` is ``t_i(c) = T_i + c_i T_span_i`` with ``c_i`` in ``[c_min_i, c_max_i]``
        minimising ``t_i^T C t_i``, the variance of ``t_i^T G_hat`` for the IV
        estimate ``G_hat = M^{-1} N`` with a white equation error,
        ``Cov(G_hat) ~ C = M^+ R M^{+T}`` (``R = int Z Z^T``, ``M^+ = (M^T M + psi^2 I)^{-1} M^T``)::

            c_i = -(T_i^T C T_span_i) / (T_span_i^T C T_span_i),   clipped to [c_min_i, c_max_i].

        A continuous function of the state; ``c = 0`` (``T``) while nothing is excited.
        """
        if self.T_span is None:
            return self._T0
        p, n1 = self.p, self._n1
        T = np.empty_like(self._T0)
        span_T(np.ascontiguousarray(state[:p * p].reshape(p, p)),
               np.ascontiguousarray(state[self._o_R:self._o_f].reshape(p, p)), float(state[p * p + p]),
               self._T0, self.T_span, self.c_min, self.c_max, self._row_mask, T)
        return T

    # -- continuous-time face --------------------------------------------
    def rhs(self, state, y, omega) -> np.ndarray:
        """Vector field: cross moments, auxiliary model, eq. (thet) (projected when a set is given)."""
        state = np.ascontiguousarray(state, dtype=float)
        p, n1 = self.p, self._n1
        th = state[n1:]
        th_m = self._theta_model_of(state)
        t = state[self._o_t]
        xa = state[self._o_x:self._o_z]
        za = state[self._o_z:self._o_R]
        dxa, dza, Z = self._aux_field(t, xa, za, th_m)
        omega = np.asarray(omega, dtype=float).reshape(p, -1)
        y = np.asarray(y, dtype=float).reshape(-1)
        b = self.beta
        d = np.empty(state.size)
        d[:p * p] = (Z @ omega.T).ravel() - b * state[:p * p]
        d[p * p:p * p + p] = Z @ y - b * state[p * p:p * p + p]
        d[p * p + p] = self._dpsi_at(t)
        d[self._o_t] = 1.0
        d[self._o_x:self._o_z] = dxa
        d[self._o_z:self._o_R] = dza
        if self.T_span is not None:
            d[self._o_R:self._o_f] = (Z @ Z.T).ravel() - b * state[self._o_R:self._o_f]
        if self.tau_m > 0.0:
            d[self._o_f:n1] = (th - state[self._o_f:n1]) / self.tau_m
        delta, calY = self._mix(state)
        G_hat = np.asarray(self.G(th), dtype=float)
        PT = self._PT if self.T_span is None else self.P @ self.T_of(state)
        d_th = K.second_stage_field(delta, calY, G_hat, PT, self.gamma)
        if self.projection is not None:
            d_th = tangent_checked(self.projection, th, d_th, self._W)
        d[n1:] = d_th
        return d

    # -- sampled-data face -------------------------------------------------
    def compiled_step(self):
        raise TypeError("compiled_step: IVLSDEstimator runs its auxiliary model from Python (backend 'python'); "
                        "use update() or the continuous face (simulate)")

    def _step(self, y, omega, dt) -> int:
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(omega))):
            return K.BAD_INPUT
        work = self._state.copy()
        p, q, n1 = self.p, self.q, self._n1
        th = work[n1:].copy()
        th_m = self._theta_model_of(work)
        t = work[self._o_t]
        nx = self.plant.n
        s0 = work[self._o_x:self._o_R].copy()
        _, _, Z = self._aux_field(t, s0[:nx], s0[nx:], th_m)

        def field(tt, s):
            dxa, dza, _ = self._aux_field(tt, s[:nx], s[nx:], th_m)
            return np.concatenate([dxa, dza])

        from scipy.integrate import solve_ivp   # here: 0.3 s of imports no other estimator needs

        sol = solve_ivp(field, (t, t + dt), s0, method="Radau", rtol=1e-8, atol=1e-10)
        if not sol.success:
            return K.BAD_RESULT
        work[self._o_x:self._o_R] = sol.y[:, -1]
        work[self._o_t] = t + dt
        b = self.beta
        e = np.exp(-b * dt)
        w = dt if b == 0.0 else -np.expm1(-b * dt) / b
        work[:p * p] = e * work[:p * p] + w * (Z @ omega.T).ravel()
        work[p * p:p * p + p] = e * work[p * p:p * p + p] + w * (Z @ y)
        work[p * p + p] = self.psi_at(t + dt)
        if self.T_span is not None:
            work[self._o_R:self._o_f] = e * work[self._o_R:self._o_f] + w * (Z @ Z.T).ravel()
        if self.tau_m > 0.0:
            work[self._o_f:n1] += -np.expm1(-dt / self.tau_m) * (th - work[self._o_f:n1])
        calY = np.empty(p)
        delta = iv_mix(work, self._params, p, q, calY)
        self._aux[0] = delta
        self._aux[1:] = calY
        if not (np.isfinite(delta) and np.all(np.isfinite(calY)) and np.all(np.isfinite(work))):
            return K.BAD_RESULT
        G_hat = np.asarray(self.G(th), dtype=float)
        J_G = self.jacobian_G(th)
        params = self._params
        if self.T_span is not None:
            params = params.copy()
            params[2:2 + q * p] = (self.P @ self.T_of(work)).ravel()
        status = _second_stage_py(work, params, n1, G_hat, J_G, dt, p, q, self._aux)
        if status == K.OK and self.projection is not None:
            work[n1:] = project_checked(self.projection, work[n1:], self._W)
        if status == K.OK:
            self._state = work
        return status

    # -- reported quantities ---------------------------------------------
    @property
    def information(self) -> np.ndarray:
        """``M = int_0^t e^{-beta (t - s)} Z Omega^T ds`` (the instrumented cross moment)."""
        p = self.p
        return self._state[:p * p].reshape(p, p).copy()

    @property
    def psi(self) -> float:
        return float(self._state[self.p * self.p + self.p])

    @property
    def theta_g(self) -> np.ndarray:
        """IV estimate of ``G(theta)``: ``(M + psi I)^{-1} (N + psi theta_g0)``."""
        p = self.p
        N = self._state[p * p:p * p + p]
        with np.errstate(all="ignore"):
            return np.linalg.solve(self.information + self.psi * np.eye(p), N + self.psi * self.theta_g0)

    @property
    def aux_state(self) -> np.ndarray:
        """State ``x_a`` of the auxiliary model."""
        return self._state[self._o_x:self._o_z].copy()


def _second_stage_py(work, params, n1, G_hat, J_G, dt, p, q, aux):
    """The exponential-Euler second stage of the mixing estimators on the last ``q`` entries of ``work``."""
    # KX.second_stage reads theta_hat as the last q entries of work[n1 - p - p*p:]; give it a view of that shape.
    view = np.concatenate([np.zeros(p + p * p), work[n1:]])
    status = KX.second_stage(view, params, p + p * p, np.ascontiguousarray(G_hat), np.ascontiguousarray(J_G),
                             dt, p, q, aux)
    work[n1:] = view[p + p * p:]
    return status
