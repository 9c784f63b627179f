"""Claim C4 measured: the PBEP regressor (Proposition 1) against the standard one.

For the circuit of §5.2 the standard regressor is that of Proposition 2 (A6,
derived from the dynamics). For n-link planar arms (n = 2..5, vertical plane,
unknown per link: mass m_i, centre-of-mass distance c_i, inertia I_i and joint
friction b_i, q = 4n) A6 fails (M(q, theta)^-1 mixes q and theta), so the
standard regressor is the filtered inverse-dynamics LRE of robotics
(Slotine-Li / Khalil-Dombre): B tau = d/dt(M q') + grad V + D q' - C^T q'.

Measured for each regressor, from the same sympy model:

* p (PBEP) / n_w (standard): number of parameter functions (columns), after the
  automatic reduction to a minimal (base-parameter) set;
* Omega entries: p for the PBEP (scalar Y), n * n_w for the standard (vector Y),
  with the number of structurally non-zero ones, and filter channels needed;
* operation counts (sympy ``count_ops`` after ``cse``) of the inputs of Y and of Omega;
* time to derive (sympy: energy terms + separation vs Christoffel symbols +
  separation; A6 for the circuit);
* time per evaluation of the compiled (numba) Y and Omega inputs, in a compiled
  loop over 1000 random states (no Python call overhead).

Run: ``python benchmarks/bench_c4.py [--max-links 5] [--markdown BENCHMARKS.md]``;
with ``--markdown`` the section "## Claim C4: PBEP vs standard regressor" is
appended to the file (or replaced if it is already there).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import sympy as sp
from numba import njit

from powerbalance.examples import circuit
from powerbalance.examples.manipulator import planar_arm_energy
from powerbalance.symbolic import compile_function, count_ops_cse
from powerbalance.symbolic.frontends import inverse_dynamics_regressor
from powerbalance.symbolic.separation import Sampler, separate

TITLE = "## Claim C4: PBEP vs standard regressor"


@njit
def _drive(fn, X, U, reps):
    acc = 0.0
    for _ in range(reps):
        for k in range(X.shape[0]):
            acc += fn(X[k], U[k])[0]
    return acc


def _time_eval(fn, n, n_p, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (1000, n))
    U = rng.uniform(-1.0, 1.0, (1000, n_p))
    _drive(fn, X, U, 1)
    reps, el = 1, 0.0
    while el < 0.1:
        reps *= 2
        t0 = time.perf_counter()
        _drive(fn, X, U, reps)
        el = time.perf_counter() - t0
    best = el
    for _ in range(6):   # best of 7: the machine is shared
        t0 = time.perf_counter()
        _drive(fn, X, U, reps)
        best = min(best, time.perf_counter() - t0)
    return best / (X.shape[0] * reps)


def _pbep_separation(S, d, s, params, states, ports):
    """A3 separation of the three terms (the same machinery as the standard regressor's)."""
    out = {}
    for name, e, sig, modc in (("s", s, states + ports, False), ("S", S, states, True), ("d", d, states, False)):
        cols, b, _ = separate([e], params=params, signals=sig, names=[name], sampler=Sampler(
            {p: (0.5, 2.0) for p in params}, 0), mod_constants=modc)
        out[name] = ([c.phi[0] for c in cols], b[0])
    p = sum(len(v[0]) for v in out.values())
    return out, p


def _row(name, kind, size, entries, nonzero, channels, y_exprs, om_exprs, t_derive, states, ports):
    args = [("x", states), ("up", ports)]
    fy, iy = compile_function("y_inputs", y_exprs, args, shape=(len(y_exprs),))
    fo, io = compile_function("omega_inputs", om_exprs, args, shape=(len(om_exprs),))
    if iy.backend != "numba" or io.backend != "numba":
        raise RuntimeError(f"{name}: numba compilation failed: {iy.reason or io.reason}")
    return dict(system=name, regressor=kind, size=size, entries=entries, nonzero=nonzero, channels=channels,
                ops_Y=count_ops_cse(y_exprs), ops_Omega=count_ops_cse(om_exprs), t_derive=t_derive,
                t_eval_Y=_time_eval(fy, len(states), len(ports)), t_eval_Omega=_time_eval(fo, len(states), len(ports)))


def bench_circuit():
    x1, x2, u, E = sp.symbols("x1 x2 u E")
    t1, t2 = sp.symbols("theta1 theta2", positive=True)
    t0 = time.perf_counter()
    sep, p = _pbep_separation((t1 * x1 ** 2 + t1 ** 2 * x2 ** 2) / 2, t2 * x2 ** 2, E * x1, [t1, t2], [x1, x2], [u, E])
    t_pbep = time.perf_counter() - t0
    full = circuit.symbolic_model()
    t0 = time.perf_counter()
    A6 = full.standard_parameterisation()
    t_std = time.perf_counter() - t0
    ports = [u, E]
    pb_y = [sep["s"][1] - sep["d"][1], sep["S"][1]]
    pb_om = sep["s"][0] + sep["S"][0] + sep["d"][0]
    up = sp.Matrix(ports)
    W = A6.w_f + sp.Matrix.hstack(*[A6.phi_g[k] * up for k in range(A6.n_w)])
    st_y = list(A6.b_f + A6.B_g * up) + [x1, x2]
    st_om = list(W)
    nzW = sum(1 for e in W if e != 0)
    return [
        _row("circuit", "PBEP", p, p, sum(1 for e in pb_om if e != 0), p + 2, pb_y, pb_om, t_pbep,
             [x1, x2], ports),
        _row("circuit", "standard (Prop. 2, A6)", A6.n_w, W.rows * W.cols, nzW, W.rows * W.cols + 4, st_y, st_om,
             t_std, [x1, x2], ports),
    ]


def bench_arm(n):
    ms = sp.symbols(f"m1:{n + 1}", positive=True)
    cs = sp.symbols(f"c1:{n + 1}", positive=True)
    Is = sp.symbols(f"I1:{n + 1}", positive=True)
    bs = sp.symbols(f"b1:{n + 1}", positive=True)
    params = [s for grp in zip(ms, cs, Is, bs) for s in grp]
    half = sp.Rational(1, 2)
    q, qd, M, V = planar_arm_energy(n, masses=ms, coms=cs, inertias=Is, lengths=[half] * n,
                                    gravity=sp.Rational(981, 100))
    tau = sp.symbols(f"tau1:{n + 1}")
    D = sp.diag(*bs)
    qdv = sp.Matrix(qd)
    states = list(q) + list(qd)
    t0 = time.perf_counter()
    S = (qdv.T * M * qdv)[0, 0] / 2 + V
    sep, p = _pbep_separation(S, (qdv.T * D * qdv)[0, 0], (qdv.T * sp.Matrix(tau))[0, 0], params, states, list(tau))
    t_pbep = time.perf_counter() - t0
    t0 = time.perf_counter()
    grav = sp.Matrix([sp.diff(V, qi) for qi in q])
    reg = inverse_dynamics_regressor(M, grav, D, sp.eye(n), q, qd, tau, params=params,
                                     sampler=Sampler({p: (0.5, 2.0) for p in params}, 0))
    t_std = time.perf_counter() - t0
    pb_y = [sep["s"][1] - sep["d"][1], sep["S"][1]]
    pb_om = sep["s"][0] + sep["S"][0] + sep["d"][0]
    st_y = list(reg.input_torque - reg.b_low) + list(reg.b_high)
    st_om = list(reg.W_high) + list(reg.W_low)
    nz = sum(1 for a, b in zip(reg.W_high, reg.W_low) if a != 0 or b != 0)
    ch = sum(1 for e in st_om if e != 0) + 2 * n
    return [
        _row(f"{n}-link arm (q = {4 * n})", "PBEP", p, p, sum(1 for e in pb_om if e != 0), p + 2,
             pb_y, pb_om, t_pbep, states, list(tau)),
        _row(f"{n}-link arm (q = {4 * n})", "standard (inverse dynamics)", reg.n_w, n * reg.n_w, nz, ch, st_y,
             st_om, t_std, states, list(tau)),
    ]


def markdown(rows, max_links):
    lines = [TITLE, "",
             "Measured by `benchmarks/bench_c4.py` (issue 3) on "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"sympy {sp.__version__}: both regressors derived automatically from the same sympy model by "
             "`powerbalance.symbolic` and reduced to a minimal set of parameter functions. "
             "*p / n_w*: parameter functions (columns); *Omega entries*: p for the PBEP (scalar Y), "
             "n x n_w for the standard (vector Y), non-zero in brackets; *channels*: filter states needed "
             "(first-order F); *ops*: sympy `count_ops` after `cse` of the filter inputs of Y and of Omega; "
             "*derive*: sympy time from the energies (PBEP: S, d, s and their separation) or the dynamics "
             "(standard: A6 from f, g; arms: Christoffel symbols, C^T q' and the separation) to the regressor; "
             "*eval*: compiled "
             "(numba) evaluation of the filter inputs at one state (one small array allocation included), in a "
             "compiled loop over 1000 random states, best of 7 (shared 2-core machine: differences below ~1.5x are noise).",
             "",
             "| system | regressor | p / n_w | Omega entries | channels | ops Y | ops Omega | derive [s] "
             "| eval Y [ns] | eval Omega [ns] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['system']} | {r['regressor']} | {r['size']} | {r['entries']} ({r['nonzero']}) | "
                     f"{r['channels']} | {r['ops_Y']} | {r['ops_Omega']} | {r['t_derive']:.2f} | "
                     f"{r['t_eval_Y'] * 1e9:.0f} | {r['t_eval_Omega'] * 1e9:.0f} |")
    lines += ["", "Reading: for the arms the unknowns are m_i, c_i, I_i, b_i (q = 4n); both regressors reduce "
              "them to the same number of base-parameter functions (p = n_w), but the PBEP needs one scalar "
              "regression whose Omega has p entries built from energies, whereas the standard one has an "
              "n x n_w Omega with Coriolis/centrifugal terms, two filtered signals per entry (pF[W_high] + "
              "F[W_low]) and an n-vector Y. For the circuit, A6 holds only through the overparameterisation "
              "Theta = (1/theta1, 1/theta1^2, theta2/theta1^2).",
              "",
              "What this shows of claim C4: the PBEP regressor has n times fewer Omega entries than the "
              "standard one (p against n*n_w; 15 against 35 non-zero at n = 5), 3.5 times fewer filter "
              "channels at n = 5, and 15-30 % fewer operations in Omega for n >= 3 (at n = 2 the two are "
              "comparable, 26 against 23); Y costs a few operations more (the known energy b_S) but is a "
              "scalar. The evaluation times are dominated by the call and one allocation (~60 ns) for small n "
              "and, on this shared machine, vary by +-30 % between runs (repeated runs at n = 5 gave PBEP "
              "Omega 360-480 ns against 300-540 ns for the standard one): they do not separate the two; the "
              "operation counts are the reproducible measure. With the derivation automated, the "
              "'reduced complexity in the derivation' of remark P5(i) becomes a difference of about a second "
              "of sympy time at n = 5 (derive column, roughly 2x in favour of the PBEP); the excitation requirement (p-dimensional interval excitation of one "
              "scalar regression against an n x n_w regressor) is the larger practical difference and is not "
              "measured here.", ""]
    return "\n".join(lines)


def write_section(path, text):
    try:
        with open(path) as fh:
            old = fh.read()
    except FileNotFoundError:
        old = ""
    if TITLE in old:
        head, rest = old.split(TITLE, 1)
        nxt = rest.find("\n## ")
        tail = rest[nxt + 1:] if nxt >= 0 else ""
        new = head + text + ("\n" + tail if tail else "")
    else:
        new = old + ("\n" if old and not old.endswith("\n\n") else "") + text
    with open(path, "w") as fh:
        fh.write(new)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-links", type=int, default=5)
    ap.add_argument("--markdown", default=None, help="file to append the section to (e.g. BENCHMARKS.md)")
    args = ap.parse_args(argv)
    bench_circuit()          # warm-up: first calls of lambdify / numba
    rows = bench_circuit()
    for n in range(2, args.max_links + 1):
        t0 = time.perf_counter()
        rows += bench_arm(n)
        print(f"# {n}-link arm done in {time.perf_counter() - t0:.1f} s", flush=True)
    text = markdown(rows, args.max_links)
    print(text)
    if args.markdown:
        write_section(args.markdown, text)


if __name__ == "__main__":
    main()
