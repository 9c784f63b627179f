"""Filtering of logs (issue 9, item 3): ``from_data`` and ``filter_bank`` vs the old per-sample loop and ``lsim``.

Contenders, timed in the same run:

* **old loop** -- the ``from_data`` of before issue 9: a Python loop over
  ``SampledRegression.step`` with its per-distinct-``dt`` cache of
  ``scipy.linalg.expm``. A verbatim copy of that code (``OldSampled``,
  ``old_from_data``) lives in this script only.
* **new** -- ``FilteredRegression.from_data``: inputs per row, one
  compiled :func:`powerbalance.filterbank.filter_bank` over all channels,
  vectorised assembly.
* **lsim** -- ``scipy.signal.lsim`` (first-order hold, uniform stamps only),
  one call per channel, high-pass channels through the output ``C (A z + B v)``.

Cases: ``from_data`` of the paper's circuit PBEP (``examples.circuit``,
``lam = 10``) for 40 000 uniform rows and 10 000 jittered rows
(``dt (1 + 0.2 U(-1, 1))``, seeded); ``filter_bank`` alone for 60 000 rows x
8 channels (4 low, 4 high), first order and double pole ``100 / (p + 10)^2``,
uniform and jittered. Medians over repeats (wall clock). Cold start: the first
call in a fresh process, once with numba's on-disk cache warm and once with an
empty ``NUMBA_CACHE_DIR``.

Usage::

    python benchmarks/bench_filterbank.py [--repeat 5] [--no-cold]
"""

from __future__ import annotations

import os

# single-threaded BLAS for every contender (tiny LAPACK calls inside expm; shared 2-core machine)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import subprocess
import sys
import tempfile
import time

import numpy as np
import scipy.linalg
import scipy.signal


# ------------------------------------------------------------------------------------------------
# the old per-sample path, copied verbatim from regression.py before issue 9 (baseline only)


def _old_foh_matrices(A, B, h):
    r = A.shape[0]
    M = np.zeros((r + 2, r + 2))
    M[:r, :r] = A * h
    M[:r, r] = B * h
    M[r, r + 1] = 1.0
    E = scipy.linalg.expm(M)
    Ad = E[:r, :r]
    G1 = E[:r, r]
    G2 = E[:r, r + 1]
    return Ad, G1 - G2, G2


class OldSampled:
    def __init__(self, regression):
        self.regression = regression
        self._z = None
        self._v = None
        self._cache = {}

    def _inputs(self, x, u_p, y_p):
        reg = self.regression
        return np.concatenate(reg.inputs(np.asarray(x, float), np.asarray(u_p, float), np.asarray(y_p, float)))

    def _signals(self, v):
        reg = self.regression
        F = reg.filter
        dz = F.A @ self._z + np.outer(F.B, v)
        return reg.assemble(F.C @ self._z[:, : reg.n_low], F.C @ dz[:, reg.n_low:])

    def start(self, x0, u_p0, y_p0):
        reg = self.regression
        self._z = reg.initial_state(x0, u_p0, y_p0).reshape(reg.filter.order, -1)
        self._v = self._inputs(x0, u_p0, y_p0)
        return self._signals(self._v)

    def step(self, dt, x, u_p, y_p):
        if not dt > 0.0:
            raise ValueError(f"dt: expected a step length > 0, got {dt!r}")
        key = round(float(dt), 15)
        if key not in self._cache:
            self._cache[key] = _old_foh_matrices(self.regression.filter.A, self.regression.filter.B, float(dt))
        Ad, B0, B1 = self._cache[key]
        v = self._inputs(x, u_p, y_p)
        if not np.all(np.isfinite(v)):
            raise ValueError("x, u_p, y_p: expected finite samples, got NaN or inf in the filter inputs")
        self._z = Ad @ self._z + np.outer(B0, self._v) + np.outer(B1, v)
        self._v = v
        return self._signals(v)


def old_from_data(reg, t, x, u_p, y_p):
    N = t.shape[0]
    online = OldSampled(reg)
    Ys = np.empty((N, reg.m))
    Oms = np.empty((N, reg.p, reg.m))
    Ys[0], Oms[0] = online.start(x[0], u_p[0], y_p[0])
    for k in range(1, N):
        Ys[k], Oms[k] = online.step(t[k] - t[k - 1], x[k], u_p[k], y_p[k])
    return Ys, Oms


class _Channels:
    """Regression whose inputs are the given channels (to run the old loop on a bare filter bank)."""

    def __init__(self, filt, n_low, n_high):
        self.filter, self.n_low, self.n_high = filt, n_low, n_high

    def inputs(self, x, u_p, y_p):
        return x[: self.n_low], x[self.n_low:]

    def initial_state(self, x0, u_p0, y_p0):
        low, high = self.inputs(x0, u_p0, y_p0)
        return np.hstack([self.filter.initial_state(low, highpass=False),
                          self.filter.initial_state(high, highpass=True)]).ravel()

    def assemble(self, F_low, pF_high):
        return np.concatenate([F_low, pF_high]), None


def old_filter_bank(filt, t, v, n_low):
    """The old loop on a bare bank: low-pass channels first (as in FilteredRegression)."""
    online = OldSampled(_Channels(filt, n_low, v.shape[1] - n_low))
    out = np.empty_like(v)
    zero = np.zeros(1)
    out[0] = online.start(v[0], zero, zero)[0]
    for k in range(1, t.size):
        out[k] = online.step(t[k] - t[k - 1], v[k], zero, zero)[0]
    return out


def lsim_bank(filt, t, v, highpass):
    """scipy.signal.lsim (FOH) per channel; high-pass output C (A z + B v), DC-steady start."""
    A, B, C = filt.A, filt.B.reshape(-1, 1), filt.C
    out = np.empty_like(v)
    for j in range(v.shape[1]):
        if highpass[j]:
            sys_ = (A, B, (C @ A).reshape(1, -1), np.array([[C @ filt.B]]))
            X0 = filt._hp_start * v[0, j]
        else:
            sys_ = (A, B, C.reshape(1, -1), np.zeros((1, 1)))
            X0 = np.zeros(filt.order)
        _, y, _ = scipy.signal.lsim(sys_, v[:, j], t, X0=X0, interp=True)
        out[:, j] = y
    return out


# ------------------------------------------------------------------------------------------------


def median_time(fn, repeat):
    ts = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def circuit_data(N, jitter, seed=0, h=1e-3):
    """Noise-free open-loop circuit trajectory sampled at N uniform or jittered stamps."""
    from scipy.integrate import solve_ivp

    from powerbalance.examples import circuit

    rng = np.random.default_rng(seed)
    dt = h * (1.0 + (0.2 * rng.uniform(-1.0, 1.0, N - 1) if jitter else 0.0))
    t = np.concatenate([[0.0], np.cumsum(dt)]) if jitter else np.linspace(0.0, (N - 1) * h, N)
    u = lambda s: 1.0 + 0.5 * np.sin(2.0 * s)
    rhs = lambda s, x: circuit.plant.dynamics(s, x, np.array([u(s), circuit.E_SOURCE]), circuit.THETA)
    sol = solve_ivp(rhs, (0.0, t[-1]), [0.0, 0.0], method="DOP853", rtol=1e-10, atol=1e-10, dense_output=True)
    x = sol.sol(t).T
    u_p = np.column_stack([u(t), np.full(N, circuit.E_SOURCE)])
    y_p = np.column_stack([np.zeros(N), x[:, 0]])
    return t, x, u_p, y_p


def bench_from_data(repeat):
    from powerbalance.examples import circuit
    from powerbalance.filterbank import filter_bank

    reg = circuit.pbep(10.0)
    rows = []
    for label, N, jitter in (("40 000 uniform rows", 40_000, False), ("10 000 jittered rows", 10_000, True)):
        t, x, u_p, y_p = circuit_data(N, jitter)
        reg.from_data(t[:50], x[:50], u_p[:50], y_p[:50])          # compile / load outside the timing
        t_new, (Y, Om) = median_time(lambda: reg.from_data(t, x, u_p, y_p), repeat)
        t_old, (Yo, Omo) = median_time(lambda: old_from_data(reg, t, x, u_p, y_p), max(1, min(repeat, 3)))
        err = max(np.abs(Y - Yo).max() / np.abs(Yo).max(), np.abs(Om - Omo).max() / np.abs(Omo).max())
        # breakdown of the new path
        nl, nh = reg.n_low, reg.n_high
        V = np.empty((N, nl + nh))
        t_in, _ = median_time(lambda: [V.__setitem__((k, slice(None)), np.concatenate(reg.inputs(x[k], u_p[k], y_p[k])))
                                       for k in range(N)], repeat)
        hp = np.r_[np.zeros(nl, bool), np.ones(nh, bool)]
        t_fb, out = median_time(lambda: filter_bank(reg.filter, t, V, hp), repeat)
        t_as, _ = median_time(lambda: reg.assemble_many(out[:, :nl], out[:, nl:]), repeat)
        rows.append(dict(case=f"from_data, circuit PBEP, {label}", old=t_old, new=t_new, speedup=t_old / t_new,
                         max_rel_diff=err, inputs=t_in, filter_bank=t_fb, assemble=t_as))
    return rows


def bench_filter_bank(repeat):
    from powerbalance.filterbank import filter_bank
    from powerbalance.filters import LTIFilter, first_order

    N, c = 60_000, 8
    rng = np.random.default_rng(1)
    v = np.cumsum(rng.standard_normal((N, c)), axis=0) * 1e-2 + np.sin(np.linspace(0, 50, N))[:, None]
    hp = np.array([False] * 4 + [True] * 4)
    rows = []
    for fname, filt in (("lam/(p+lam), lam=10", first_order(10.0)),
                        ("100/(p+10)^2", LTIFilter([100.0], [1.0, 20.0, 100.0]))):
        for jitter in (False, True):
            h = 1e-3
            t = (np.concatenate([[0.0], np.cumsum(h * (1 + 0.2 * rng.uniform(-1, 1, N - 1)))]) if jitter
                 else np.linspace(0.0, (N - 1) * h, N))
            filter_bank(filt, t[:20], v[:20], hp)
            t_new, out = median_time(lambda: filter_bank(filt, t, v, hp), repeat)
            t_old, ref = median_time(lambda: old_filter_bank(filt, t, v, 4), 1)
            row = dict(case=f"filter_bank, {N} x {c}, {fname}, {'jittered' if jitter else 'uniform'}",
                       old=t_old, new=t_new, speedup=t_old / t_new,
                       max_rel_diff=float((np.abs(out - ref).max(axis=0) / np.abs(ref).max(axis=0)).max()))
            if not jitter:
                t_ls, ls = median_time(lambda: lsim_bank(filt, t, v, hp), max(1, min(repeat, 3)))
                row.update(lsim=t_ls, lsim_over_new=t_ls / t_new,
                           lsim_max_rel_diff=float((np.abs(ls - ref).max(axis=0) / np.abs(ref).max(axis=0)).max()))
            rows.append(row)
    return rows


_COLD = r"""
import os, time, json
for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(v, "1")
t0 = time.perf_counter()
import numpy as np
from powerbalance.filterbank import filter_bank
from powerbalance.filters import LTIFilter
t1 = time.perf_counter()
N, c = 60000, 8
rng = np.random.default_rng(1)
v = rng.standard_normal((N, c)); hp = np.array([False] * 4 + [True] * 4)
F = LTIFilter([100.0], [1.0, 20.0, 100.0])
t = np.linspace(0.0, 60.0, N)
t2 = time.perf_counter(); filter_bank(F, t, v, hp); t3 = time.perf_counter()
tj = np.concatenate([[0.0], np.cumsum(1e-3 * (1 + 0.2 * rng.uniform(-1, 1, N - 1)))])
t4 = time.perf_counter(); filter_bank(F, tj, v, hp); t5 = time.perf_counter()
filter_bank(F, tj, v, hp); t6 = time.perf_counter()
from powerbalance.examples import circuit
t7 = time.perf_counter()
reg = circuit.pbep(10.0)
x = np.abs(rng.standard_normal((10000, 2))); u = np.column_stack([np.ones(10000), np.full(10000, 15.0)])
y = np.column_stack([np.zeros(10000), x[:, 0]])
t8 = time.perf_counter(); reg.from_data(tj[:10000], x, u, y); t9 = time.perf_counter()
print(json.dumps(dict(import_filterbank=t1 - t0, first_uniform=t3 - t2, first_jittered=t5 - t4, second_jittered=t6 - t5,
                      import_circuit=t7 - t6, first_from_data_10k_jittered=t9 - t8)))
"""


def bench_cold():
    out = {}
    env = dict(os.environ)
    subprocess.run([sys.executable, "-c", _COLD], env=env, check=True, capture_output=True)   # make the cache warm
    res = subprocess.run([sys.executable, "-c", _COLD], env=env, check=True, capture_output=True, text=True)
    out["numba cache warm"] = json.loads(res.stdout)
    with tempfile.TemporaryDirectory() as d:
        env["NUMBA_CACHE_DIR"] = d
        res = subprocess.run([sys.executable, "-c", _COLD], env=env, check=True, capture_output=True, text=True)
        out["empty NUMBA_CACHE_DIR"] = json.loads(res.stdout)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-cold", action="store_true")
    args = ap.parse_args(argv)
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"cpus {os.cpu_count()}, median of {args.repeat}")
    for row in bench_from_data(args.repeat) + bench_filter_bank(args.repeat):
        line = (f"{row['case']}: old loop {row['old']:.3f} s, new {row['new'] * 1e3:.1f} ms "
                f"({row['speedup']:.0f}x), max rel diff {row['max_rel_diff']:.1e}")
        if "inputs" in row:
            line += (f"; new = inputs {row['inputs'] * 1e3:.1f} ms + filter_bank {row['filter_bank'] * 1e3:.1f} ms"
                     f" + assemble {row['assemble'] * 1e3:.2f} ms")
        if "lsim" in row:
            line += (f"; lsim per channel {row['lsim'] * 1e3:.1f} ms ({row['lsim_over_new']:.1f}x new), "
                     f"lsim max rel diff {row['lsim_max_rel_diff']:.1e}")
        print(line)
    if not args.no_cold:
        for label, r in bench_cold().items():
            print(f"cold, {label}: " + ", ".join(f"{k} {v:.3f} s" for k, v in r.items()))


if __name__ == "__main__":
    main()
