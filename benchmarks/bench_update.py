"""``GDEstimator.update`` (p = 3, the circuit's ``G``) from a Python loop vs a plain numpy version of the same step.

The numpy version is what a user would write for the exact sampled-data G+D
step with ``(y, Omega)`` held over ``dt`` (module docstring of
:mod:`powerbalance.estimators.gd`):

* first stage: ``c = -expm1(-gamma_g dt |Omega|^2) / |Omega|^2``,
  ``theta_g -= c Omega (Omega^T theta_g - y)``, ``Phi -= c Omega (Omega^T Phi)``;
* mixing: ``Delta = det(I - Phi)``, ``calY = adj(I - Phi)(theta_g - Phi theta_g0)``
  (adjugate by cofactors);
* second stage, exponential Euler with ``Delta``, ``calY`` held:
  ``theta += [expm([[dt J, dt F], [0, 0]])]_{:q, q}``, ``F = gamma Delta PT (calY - Delta G)``,
  ``J = -gamma Delta^2 PT dG/dtheta`` (``scipy.linalg.expm``).

Both are fed the same sequence of ``(y, Omega)`` (the circuit's regression
signals along a closed-loop run) and must give the same estimates to 1e-12,
with the circuit's compiled ``G`` and with the same ``G`` as a plain Python
function (compiled by the estimator at its first ``update``; finite-difference
Jacobian). Reported: calls per second (median of repeats), ratio in the same
run; the issue 11 target is the plain-Python ``G`` against the lean loop
(:class:`LeanGD`: what a user would write, explicit Euler second stage).

Usage::

    python benchmarks/bench_update.py [--calls 2000] [--repeat 7]
"""

from __future__ import annotations

import os

# Single-threaded BLAS/LAPACK for both contenders: on a shared 2-core machine OpenBLAS's thread pool turns
# each tiny LAPACK call (det, solve inside expm) into milliseconds of wake-ups, which would flatter the
# compiled code. Set before numpy is imported; override from the environment if wanted.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time

import numpy as np
import scipy.linalg


def cofactor_adjugate(A):
    """Adjugate of a square matrix from its cofactors (numpy determinants of the minors)."""
    p = A.shape[0]
    C = np.empty_like(A)
    for i in range(p):
        for j in range(p):
            minor = np.delete(np.delete(A, i, axis=0), j, axis=1)
            C[i, j] = (-1.0) ** (i + j) * np.linalg.det(minor)
    return C.T


class NumpyGD:
    """The exact G+D step written with numpy and scipy, as a user would."""

    def __init__(self, G, G_jacobian, T, P, gamma_g, gamma, theta_g0, theta0):
        self.G, self.G_jacobian = G, G_jacobian
        self.PT = np.asarray(P, float) @ np.asarray(T, float)
        self.gamma_g, self.gamma = float(gamma_g), float(gamma)
        self.theta_g0 = np.array(theta_g0, float)
        self.theta_g = self.theta_g0.copy()
        self.Phi = np.eye(self.theta_g0.size)
        self.theta = np.array(theta0, float)

    def update(self, y, omega, dt):
        omega = np.asarray(omega, float).reshape(-1)
        n2 = omega @ omega
        if n2 > 0.0:
            c = -np.expm1(-self.gamma_g * dt * n2) / n2
            self.theta_g = self.theta_g - c * omega * (omega @ self.theta_g - y)
            self.Phi = self.Phi - c * np.outer(omega, omega @ self.Phi)
        A = np.eye(self.Phi.shape[0]) - self.Phi
        delta = np.linalg.det(A)
        calY = cofactor_adjugate(A) @ (self.theta_g - self.Phi @ self.theta_g0)
        G_hat = np.asarray(self.G(self.theta), float)
        F = self.gamma * delta * self.PT @ (calY - delta * G_hat)
        J = -self.gamma * delta ** 2 * self.PT @ np.asarray(self.G_jacobian(self.theta), float)
        q = self.theta.size
        M = np.zeros((q + 1, q + 1))
        M[:q, :q] = dt * J
        M[:q, q] = dt * F
        self.theta = self.theta + scipy.linalg.expm(M)[:q, q]
        return self.theta.copy()


class LeanGD:
    """The lean loop a user would write: exact first stage, explicit 3x3 adjugate, explicit-Euler second stage."""

    def __init__(self, G, G_jacobian, T, P, gamma_g, gamma, theta_g0, theta0):
        self.G = G
        self.PT = np.asarray(P, float) @ np.asarray(T, float)
        self.gamma_g, self.gamma = float(gamma_g), float(gamma)
        self.theta_g0 = np.array(theta_g0, float)
        self.theta_g = self.theta_g0.copy()
        self.Phi = np.eye(3)
        self.theta = np.array(theta0, float)

    def update(self, y, omega, dt):
        n2 = omega @ omega
        if n2 > 0.0:
            c = -np.expm1(-self.gamma_g * dt * n2) / n2
            self.theta_g = self.theta_g - c * omega * (omega @ self.theta_g - y)
            self.Phi = self.Phi - c * np.outer(omega, omega @ self.Phi)
        a, b, cc, d, e, f, g, h, i = (np.eye(3) - self.Phi).ravel()
        adj = np.array([[e * i - f * h, cc * h - b * i, b * f - cc * e], [f * g - d * i, a * i - cc * g, cc * d - a * f],
                        [d * h - e * g, b * g - a * h, a * e - b * d]])
        delta = a * (e * i - f * h) - b * (d * i - f * g) + cc * (d * h - e * g)
        calY = adj @ (self.theta_g - self.Phi @ self.theta_g0)
        self.theta = self.theta + dt * self.gamma * delta * (self.PT @ (calY - delta * self.G(self.theta)))
        return self.theta.copy()


def signals(n_calls, dt):
    """(Y, Omega) of the circuit along the first n_calls * dt seconds of a closed-loop run."""
    from powerbalance.examples import circuit

    t_final = n_calls * dt
    r = circuit.simulate("gd", t_final=t_final, n_points=n_calls + 1, stall=None, engine="scipy")
    return r.y[:-1, 0].copy(), r.omega[:-1, :, 0].copy()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000, help="updates per timed run")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--dt", type=float, default=1e-3)
    args = ap.parse_args(argv)

    from powerbalance.estimators import GDEstimator
    from powerbalance.examples import circuit

    cfg = circuit.EXAMPLE.gd
    kw = dict(G=circuit.G, G_jacobian=circuit.G_jacobian, T=cfg["T"], P=cfg["P"], gamma_g=cfg["gamma_g"],
              gamma=cfg["gamma"], theta_g0=cfg["theta_g0"], theta0=cfg["theta0"])
    Ys, Oms = signals(args.calls, args.dt)
    dt = args.dt

    def run_lib():
        est = GDEstimator(**kw)
        out = np.empty((args.calls, 2))
        t0 = time.perf_counter()
        for k in range(args.calls):
            out[k] = est.update(Ys[k], Oms[k], dt)
        return time.perf_counter() - t0, out

    def run_np():
        est = NumpyGD(**kw)
        out = np.empty((args.calls, 2))
        t0 = time.perf_counter()
        for k in range(args.calls):
            out[k] = est.update(Ys[k], Oms[k], dt)
        return time.perf_counter() - t0, out

    def G_plain(th):
        return np.array([th[0], th[0] ** 2, th[1]])

    lean_kw = dict(kw, G=G_plain, G_jacobian=None)

    def run(est):
        return np.array([est.update(Ys[k], Oms[k], dt) for k in range(args.calls)])

    _, ref = run_lib()                     # compile
    _, base = run_np()
    plain = run(GDEstimator(**lean_kw))    # compiles G_plain
    base_plain = run(NumpyGD(**dict(kw, G=G_plain)))
    for what, a, b in (("compiled G", ref, base), ("plain-Python G", plain, base_plain)):
        diff = np.abs(a - b).max()
        print(f"same numbers ({what}): max |library - numpy| over {args.calls} updates = {diff:.2e} "
              "(must be <= 1e-12)")
        if not diff <= 1e-12:
            raise SystemExit("the numpy baseline does not reproduce the library")

    t_lib, t_np = [], []
    for _ in range(args.repeat):
        t_lib.append(run_lib()[0])
        t_np.append(run_np()[0])

    def timed(make, ys=Ys, oms=Oms):
        est = make()
        t0 = time.perf_counter()
        for k in range(args.calls):
            est.update(ys[k], oms[k], dt)
        return time.perf_counter() - t0

    # README's loop: the rows of a result, y (1,) and omega (p, 1), as SampledRegression.step also gives them
    Ys_rows, Oms_rows = Ys.reshape(-1, 1).copy(), Oms[:, :, None].copy()

    t_lean, t_plain, t_rows = [], [], []
    for _ in range(args.repeat):
        t_lean.append(timed(lambda: LeanGD(**lean_kw)))
        t_plain.append(timed(lambda: GDEstimator(**lean_kw)))
        t_rows.append(timed(lambda: GDEstimator(**lean_kw), Ys_rows, Oms_rows))
    ml, mn = float(np.median(t_lib)), float(np.median(t_np))
    mlean, mplain, mrows = float(np.median(t_lean)), float(np.median(t_plain)), float(np.median(t_rows))
    print(f"lean numpy loop (explicit adjugate, explicit Euler): {args.calls / mlean:10.0f} calls/s "
          f"({mlean / args.calls * 1e6:6.2f} us/call)")
    print(f"GDEstimator.update, plain-Python G:                 {args.calls / mplain:10.0f} calls/s "
          f"({mplain / args.calls * 1e6:6.2f} us/call)")
    print(f"the same with README's rows, y (1,), omega (p, 1): {args.calls / mrows:10.0f} calls/s "
          f"({mrows / args.calls * 1e6:6.2f} us/call)")
    print(f"ratios against the lean loop: compiled G {mlean / ml:.1f}x, plain-Python G {mlean / mplain:.1f}x "
          f"(README's rows {mlean / mrows:.1f}x; issue 11 target >= 10x with a plain-Python G)")
    print(f"GDEstimator.update (numba kernel):  {args.calls / ml:10.0f} calls/s  ({ml / args.calls * 1e6:6.2f} us/call)")
    print(f"numpy + scipy.linalg.expm baseline: {args.calls / mn:10.0f} calls/s  ({mn / args.calls * 1e6:6.2f} us/call)")
    print(f"ratio: {mn / ml:.1f}x (target >= 10x); medians of {args.repeat} runs of {args.calls} calls, same process")
    return 0


if __name__ == "__main__":
    sys.exit(main())
