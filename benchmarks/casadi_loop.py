"""The circuit's adaptive closed loop as ONE CasADi SX function, integrated by CVODES (issues 11, 12).

The system is the one ``circuit.simulate(kind)`` integrates, state for state:

* the state layout and the initial state are the library's own: ``ClosedLoop(...).initial_state(x0)``
  of the regression, estimator and controller that ``circuit.EXAMPLE.build(kind)`` returns
  (``[x (2), z (filter bank, 5), estimator state]``);
* the filters are realised with the library's regression object: its ``LTIFilter`` matrices
  ``(A, B, C)``, its channel split ``n_low / n_high`` and its assembly indices
  (``Omega[_low_index] = F[low][:-1]``, ``Omega[_high_index] = pF[high][:-1]``,
  ``Y = F[low][-1] - pF[high][-1]``), as :meth:`powerbalance.regression.FilteredRegression.evaluate` does;
* the estimator's gains are read from the estimator object (``gamma_g``, ``gamma``, ``P T``, ``theta_g0``,
  ``f0``, ``beta``, ``a``, ``mu``, ``scale``);
* only the circuit's model maps (``f``, ``g``, ``h``, ``b_s``, ``phi_S``, ``phi_d``, ``G``, ``beta``) are
  written again here in SX (numba functions cannot take symbols); :func:`check_against_library` evaluates
  the SX field against ``ClosedLoop.rhs`` at states along a library run (relative agreement ~1e-15).

Mixing is by 3x3 cofactors (what a CasADi user writes: SX has no symmetric eigen-decomposition);
the library's LS+D and DREM mix through an eigen-decomposition of ``M`` (``spectral_mixing``), which
is the same function in exact arithmetic (it also clips negative eigenvalues at 0).

Use::

    from casadi_loop import CasadiLoop
    cl = CasadiLoop("gd", rtol=1e-8, atol=1e-10)
    t, S = cl.run()                          # S (n_grid, n_states); cl.x(S), cl.theta_hat(S)
    batch = cl.batch_function(1000)          # integrator.map over initial states
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile

import casadi as ca
import numpy as np

from powerbalance.estimators import DREMEstimator, GDEstimator, LSDEstimator
from powerbalance.examples import circuit
from powerbalance.loop import ClosedLoop

__all__ = ["CasadiLoop", "check_against_library", "library_loop"]

T_FINAL = 20.0


# ------------------------------------------------------------------------------------------------ the model maps (SX)
def _circuit_maps():
    """The circuit's maps of ``powerbalance.examples.circuit`` written for SX arguments."""
    TH1, TH2 = float(circuit.THETA[0]), float(circuit.THETA[1])
    E, ALPHA, KP, KAPPA = circuit.E_SOURCE, circuit.ALPHA, circuit.KP, circuit.KAPPA

    def dynamics(x, u_p):                 # f(x, theta) + g(x, theta) u_p with the true theta
        f = [0.0, -TH2 * x[1] / TH1 ** ALPHA]
        g = [[-x[1] / TH1, 1.0 / TH1], [x[0] / TH1 ** ALPHA, 0.0]]
        return [f[i] + g[i][0] * u_p[0] + g[i][1] * u_p[1] for i in range(2)]

    def output(x, u_p):                   # h(x, theta) (no j)
        return [0.0, x[0]]

    def lowpass(x, u_p, y_p):             # [phi_d (sign +1), b_s - b_d]  (PowerBalance.lowpass_inputs)
        return [x[1] ** 2, u_p[1] * y_p[1]]

    def highpass(x):                      # [phi_S (sign +1), b_S = 0]    (PowerBalance.highpass_inputs)
        return [0.5 * x[0] ** 2, 0.5 * x[1] ** 2, 0.0]

    def G(th):
        return [th[0], th[0] ** ALPHA, th[1]]

    def beta(x, th):
        return [-KP * (th[1] * KAPPA ** 2 / E * x[1] - KAPPA * x[0]) + E / KAPPA]

    return dict(dynamics=dynamics, output=output, lowpass=lowpass, highpass=highpass, G=G, beta=beta,
                sources=[float(np.atleast_1d(circuit.EXAMPLE.sources)[0])])


def _det_adj3(A):
    """``det(A)`` and ``adj(A)`` of a 3x3 SX matrix by cofactors."""
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    adj = ca.vertcat(ca.horzcat(e * i - f * h, c * h - b * i, b * f - c * e),
                     ca.horzcat(f * g - d * i, a * i - c * g, c * d - a * f),
                     ca.horzcat(d * h - e * g, b * g - a * h, a * e - b * d))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return det, adj


def _rowmajor(v, p):
    """A flat SX vector (row-major p x p, the library's layout) as a p x p SX matrix."""
    return ca.reshape(v, p, p).T


def _flat_rowmajor(Mx):
    return ca.reshape(Mx.T, -1, 1)


# ------------------------------------------------------------------------------------------------ library objects
def library_loop(kind: str, **build):
    """``(loop, reg, est, ctrl, settings)`` of ``circuit.EXAMPLE.build(kind, **build)`` wired as the scipy engine does."""
    ex = circuit.EXAMPLE
    reg, est, ctrl, truth, settings = ex.build(kind, **build)
    loop = ClosedLoop(ex.plant, reg, est, ctrl, theta=ex.theta, sources=ex.sources)
    return loop, reg, est, ctrl, settings


def _estimator_field(est, e, Y, Om, G):
    """SX field of the estimator state ``e`` (library layout) for scalar ``Y`` and ``Omega`` (p,)."""
    p, q = est.p, est.q
    PT = ca.DM(est._PT)
    n1 = est._n1
    th = e[n1:]
    I = ca.DM.eye(p)
    OOt = ca.mtimes(Om, Om.T)
    if type(est) is GDEstimator:
        tg = e[:p]
        Phi = _rowmajor(e[p:p + p * p], p)
        gg = est.gamma_g
        d_tg = gg * Om * (Y - ca.dot(Om, tg))
        d_Phi = -gg * ca.mtimes(Om, ca.mtimes(Om.T, Phi))
        delta, adj = _det_adj3(I - Phi)
        calY = ca.mtimes(adj, tg - ca.mtimes(Phi, ca.DM(est.theta_g0)))
        d_first = ca.vertcat(d_tg, _flat_rowmajor(d_Phi))
    elif type(est) is LSDEstimator:
        M = _rowmajor(e[:p * p], p)
        N = e[p * p:p * p + p]
        psi = e[p * p + p]
        b = est.beta
        d_M = -b * M + OOt
        d_N = -b * N + Om * Y
        d_psi = -b * psi
        detM, adjM = _det_adj3(M)
        den, _ = _det_adj3(M + psi * I)
        delta = detM / den
        calY = ca.mtimes(adjM, N) / den
        d_first = ca.vertcat(_flat_rowmajor(d_M), d_N, d_psi)
    elif type(est) is DREMEstimator:
        Oe = _rowmajor(e[:p * p], p)
        Ye = e[p * p:p * p + p]
        w = 1.0 / (1.0 + est.mu * ca.dot(Om, Om))
        d_Oe = -est.a * Oe + w * OOt
        d_Ye = -est.a * Ye + w * Om * Y
        s = est.scale
        delta, adj = _det_adj3(s * Oe)
        calY = ca.mtimes(adj, s * Ye)
        d_first = ca.vertcat(_flat_rowmajor(d_Oe), d_Ye)
    else:  # pragma: no cover
        raise TypeError(f"no SX field for {type(est).__name__}")
    if est.projection is not None:
        raise ValueError("projection: not written in SX")
    if p != 3:
        raise ValueError("cofactor mixing written for p = 3")
    G_hat = ca.vertcat(*G(th))
    d_th = est.gamma * delta * ca.mtimes(PT, calY - delta * G_hat)
    return ca.vertcat(d_first, d_th), delta


def build_rhs(kind: str, **build):
    """``(s, ode, delta, s0, layout)``: SX state, SX field, SX ``Delta`` and the library's initial state."""
    loop, reg, est, ctrl, settings = library_loop(kind, **build)
    if ctrl.recover is not None:
        raise ValueError("a controller with recover is not written in SX")
    maps = _circuit_maps()
    n, nz, ne = loop.n, loop.nz, loop.ne
    ns = n + nz + ne
    s = ca.SX.sym("s", ns)
    x = s[:n]
    z = s[n:n + nz]
    e = s[n + nz:]
    th = e[est._n1:]
    u = maps["beta"](x, th)
    u_p = u + maps["sources"]
    y_p = maps["output"](x, u_p)
    dx = ca.vertcat(*maps["dynamics"](x, u_p))
    # filter bank exactly as FilteredRegression.evaluate: Z (r, n_low + n_high), dZ = A Z + B v^T
    flt = reg.filter
    r, nl, nh = flt.order, reg.n_low, reg.n_high
    A, B, C = ca.DM(flt.A), ca.DM(flt.B.reshape(r, 1)), ca.DM(flt.C.reshape(1, r))
    Z = ca.reshape(z, nl + nh, r).T                       # row-major (r, nl+nh)
    v = ca.vertcat(*maps["lowpass"](x, u_p, y_p), *maps["highpass"](x))
    dZ = ca.mtimes(A, Z) + ca.mtimes(B, v.T)
    F_low = ca.mtimes(C, Z[:, :nl]).T                     # (nl,)
    pF_high = ca.mtimes(C, dZ[:, nl:]).T                  # (nh,)
    Om_list = [None] * reg.p
    for k, i in enumerate(reg._low_index):
        Om_list[int(i)] = F_low[k]
    for k, i in enumerate(reg._high_index):
        Om_list[int(i)] = pF_high[k]
    Om = ca.vertcat(*Om_list)
    Y = F_low[nl - 1] - pF_high[nh - 1]
    de, delta = _estimator_field(est, e, Y, Om, maps["G"])
    ode = ca.vertcat(dx, ca.reshape(dZ.T, -1, 1), de)
    s0 = loop.initial_state(circuit.EXAMPLE.x0)
    layout = dict(n=n, nz=nz, ne=ne, n1=est._n1, q=est.q)
    return s, ode, delta, s0, layout, loop, settings


def check_against_library(kind: str, states=None, n_probe: int = 40) -> dict:
    """Norm-wise relative difference between the SX field and ``ClosedLoop.rhs``, per block of the state.

    At ``n_probe`` states along a 2 s run of the SX field and at those states with ``x`` and the filter
    states perturbed by 1 % (off the trajectory: the regression identity no longer holds there).
    Returns ``{block: max_k |F_sx - F_lib|_inf / |F_lib|_inf}`` for the blocks x, z, first stage,
    theta_hat, the relative difference of ``Delta``, and ``theta_hat_vs_terms``: the theta_hat field's
    difference divided by ``gamma Delta^2 |P T G(theta_hat)|``. The theta_hat field is ``gamma Delta P T (calY - Delta G(theta_hat))``, a difference of
    nearly equal terms once ``theta_hat`` is close to ``theta``: there both carry rounding of
    ``calY`` (cofactors here, eigen-decomposition in the library for LS+D and DREM).
    """
    s, ode, delta, s0, layout, loop, _ = build_rhs(kind)
    F = ca.Function("F", [s], [ode])
    if states is None:
        states = _states_along(F, s0, 2.0, n_probe, layout["n"] + layout["nz"])
    n, nz, n1 = layout["n"], layout["nz"], layout["n1"]
    blocks = dict(x=slice(0, n), z=slice(n, n + nz), first_stage=slice(n + nz, n + nz + n1),
                  theta_hat=slice(n + nz + n1, None))
    D = ca.Function("D", [s], [delta])
    est = loop.estimator
    worst = {b: 0.0 for b in blocks}
    worst.update(delta=0.0, theta_hat_vs_terms=0.0)
    for sk in states:
        a = np.asarray(F(sk)).ravel()
        b = loop.rhs(0.0, np.asarray(sk, dtype=float))
        for name, sl in blocks.items():
            den = np.max(np.abs(b[sl]))
            if den > 0:
                worst[name] = max(worst[name], float(np.max(np.abs(a[sl] - b[sl])) / den))
        e = np.asarray(sk[n + nz:], dtype=float)
        d_lib = est.delta_of(e)
        worst["delta"] = max(worst["delta"], abs(float(D(sk)) - d_lib) / max(abs(d_lib), 1e-300))
        # the theta_hat field against the size of the terms that cancel in it: gamma Delta^2 |P T G(theta_hat)|
        th = e[n1:]
        scale = est.gamma * d_lib ** 2 * np.max(np.abs(est._PT @ np.asarray(est.G(th), dtype=float)))
        if scale > 0:
            sl = blocks["theta_hat"]
            worst["theta_hat_vs_terms"] = max(worst["theta_hat_vs_terms"],
                                              float(np.max(np.abs(a[sl] - b[sl])) / scale))
    return worst


def _states_along(F, s0, t_final, n_probe, n_perturbed):
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda t, y: np.asarray(F(y)).ravel(), (0.0, t_final), s0, method="LSODA", rtol=1e-8,
                    atol=1e-10, t_eval=np.linspace(0.0, t_final, n_probe))
    rng = np.random.default_rng(0)
    S = sol.y.T
    out = list(S)
    for sk in S[1::4]:
        sp = sk.copy()
        sp[:n_perturbed] *= 1 + 1e-2 * rng.standard_normal(n_perturbed)
        out.append(sp)
    return out


# ------------------------------------------------------------------------------------------------ C code, cached
def compiled_ode(name: str, s, ode, cache_dir: str | None = None, cc: str = "gcc"):
    """The field and its AD Jacobian as C code (CasADi codegen), compiled once with ``cc`` and cached by hash.

    Returns a ``casadi.external`` Function ``name`` (``jac_<name>`` is found by CasADi in the same
    library and used by CVODES for its Newton matrix).
    """
    cache_dir = cache_dir or os.environ.get("PB_CASADI_CACHE", os.path.join(tempfile.gettempdir(),
                                                                              "pb_casadi_cache"))
    os.makedirs(cache_dir, exist_ok=True)
    f = ca.Function(name, [s], [ode], ["x"], ["ode"])
    cg = ca.CodeGenerator(name + ".c", {"with_header": False})
    cg.add(f)
    cg.add(f.jacobian())
    src = cg.dump()
    key = hashlib.sha1(src.encode()).hexdigest()[:16]
    so = os.path.join(cache_dir, f"{name}_{key}.so")
    if not os.path.exists(so):
        c_path = os.path.join(cache_dir, f"{name}_{key}.c")
        with open(c_path, "w") as fh:
            fh.write(src)
        tmp = so + f".tmp{os.getpid()}"
        subprocess.run([cc, "-O2", "-fPIC", "-shared", c_path, "-o", tmp], check=True)
        os.replace(tmp, so)
    return ca.external(name, so)


# ------------------------------------------------------------------------------------------------ the integrator
class CasadiLoop:
    """The closed loop of ``circuit.simulate(kind)`` as one SX field, integrated by CVODES (BDF, AD Jacobian).

    Parameters
    ----------
    kind : {"gd", "lsd", "drem"}
    rtol, atol : CVODES ``reltol``, ``abstol``
    t_final, n_points : output grid ``linspace(0, t_final, n_points)`` (t = 0 included)
    codegen : bool
        Use the C code of the field (and its Jacobian) compiled once with gcc and cached.
    options : extra CVODES options
    """

    def __init__(self, kind: str = "gd", *, rtol: float = 1e-8, atol: float = 1e-10, t_final: float = T_FINAL,
                 n_points: int = 2001, codegen: bool = False, max_num_steps: int = 200000, options=None, **build):
        self.kind = kind
        s, ode, delta, s0, layout, loop, settings = build_rhs(kind, **build)
        self.s, self.ode, self.delta_sx, self.s0, self.layout = s, ode, delta, s0, layout
        self.library_settings = settings
        self.grid = np.linspace(0.0, t_final, n_points)
        self.rtol, self.atol, self.codegen = rtol, atol, codegen
        opts = dict(reltol=rtol, abstol=atol, max_num_steps=max_num_steps, disable_internal_warnings=True)
        opts.update(options or {})
        self.options = opts
        if codegen:
            dae = compiled_ode(f"pb_{kind}", s, ode)
            # a Function DAE needs the integrator's scheme (t, x, z, p, u) -> (ode, alg, quad, zero)
            t_ = ca.SX.sym("t")
            xx = ca.SX.sym("x", s.size1())
            emp = ca.SX(0, 1)
            dae_fun = ca.Function("dae", [t_, xx, emp, emp, emp], [dae(xx), emp, emp, emp],
                                  ["t", "x", "z", "p", "u"], ["ode", "alg", "quad", "zero"])
            self.F = ca.integrator("F", "cvodes", dae_fun, 0.0, list(self.grid), opts)
        else:
            self.F = ca.integrator("F", "cvodes", {"x": s, "ode": ode}, 0.0, list(self.grid), opts)
        self._delta_fun = ca.Function("delta", [s], [delta])

    def initial_state(self, theta0=None) -> np.ndarray:
        """The library's initial state, with ``theta_hat(0)`` replaced (the filter start does not depend on it
        for the circuit; checked against ``ClosedLoop.initial_state`` in the test)."""
        s0 = self.s0.copy()
        if theta0 is not None:
            s0[-self.layout["q"]:] = theta0
        return s0

    def run(self, theta0=None):
        """Integrate; ``(t, S)`` with ``S`` of shape ``(n_points, n_states)``."""
        out = self.F(x0=self.initial_state(theta0))
        return self.grid, np.asarray(out["xf"]).T

    def stats(self) -> dict:
        st = self.F.stats()
        keep = ("nsteps", "nfevals", "nlinsetups", "netfails", "nniters", "nncfails", "njevals")
        return {k: int(v) for k, v in st.items() if k in keep and np.isscalar(v)}

    def x(self, S):
        return S[:, :self.layout["n"]]

    def theta_hat(self, S):
        return S[:, -self.layout["q"]:]

    def delta(self, S):
        return np.asarray(self._delta_fun.map(S.shape[0])(S.T)).ravel()

    def batch_function(self, n_runs: int, parallelization: str = "serial", n_threads: int = 1):
        """``integrator.map(n_runs)``: initial states (n_states, n_runs) -> states on the grid."""
        if parallelization == "thread":
            return self.F.map(n_runs, "thread", n_threads)
        return self.F.map(n_runs, parallelization)
