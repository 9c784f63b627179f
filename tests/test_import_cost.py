"""Import cost of the README's call (issue 11): what ``from powerbalance.examples import circuit`` must not import.

Each check runs in a fresh interpreter (``sys.modules`` of this one holds whatever other tests imported).
Measured reasons (BENCHMARKS.md, "Cold start and the default path"): ``scipy.linalg`` (imported by
numba's first compile or cache load, see :func:`powerbalance._numba_compat.import_numba_lean`, and by
``filters``/``filterbank``) cost ~0.19 s of a ~1 s cold run; ``scipy.integrate`` another ~0.3 s that only
the scipy engine needs; pandas, xarray, sympy, matplotlib, pyarrow, dask and tqdm are for other features.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

#: modules the README's import must leave alone (each is imported where it is used)
NOT_IMPORTED = ("pandas", "xarray", "sympy", "matplotlib", "pyarrow", "dask", "tqdm", "scipy.integrate",
                "scipy.linalg", "scipy.optimize", "scipy.sparse", "scipy.special", "scipy._lib._array_api",
                "powerbalance.examples.ph_lti", "powerbalance.filterbank", "powerbalance.symbolic",
                "powerbalance.sweeps", "powerbalance.plotting")


def _run(code: str) -> dict:
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_circuit_import_leaves_heavy_modules_alone():
    res = _run(f"""
        import json, sys
        from powerbalance.examples import circuit
        circuit.f(circuit.np.zeros(2), circuit.THETA)            # a cached numba function, loaded and called
        print(json.dumps(dict(present=[m for m in {NOT_IMPORTED!r} if m in sys.modules],
                              arraymath="numba.np.arraymath" in sys.modules)))
    """)
    assert res["present"] == [], f"imported by `from powerbalance.examples import circuit`: {res['present']}"
    # numba's target was used (the circuit's maps are checked at import): its BLAS check ran without scipy.linalg
    assert res["arraymath"]


def test_package_import_leaves_heavy_modules_alone():
    res = _run(f"""
        import json, sys
        import powerbalance as pb
        pb.Plant, pb.simulate, pb.GDEstimator, pb.LTIFilter, pb.SampledRegression, pb.PBEP
        print(json.dumps(dict(present=[m for m in {NOT_IMPORTED!r} if m in sys.modules])))
    """)
    assert res["present"] == [], f"imported by `import powerbalance`: {res['present']}"


def test_scipy_linalg_and_numba_blas_work_after_the_lean_import():
    """The BLAS module loaded for numba's check is the one a later ``import scipy.linalg`` gets; numba's BLAS works."""
    res = _run("""
        import json, sys
        import numpy as np
        import powerbalance
        from powerbalance.examples import circuit          # numba's target used, BLAS check done
        from numba import njit

        @njit
        def blas(a, b):
            return a @ b, np.linalg.solve(a, b)

        ab, sol = blas(2.0 * np.eye(3), np.ones(3))          # numba imports scipy.linalg for BLAS now
        import scipy.linalg
        from scipy.linalg import cython_blas
        same = scipy.linalg.cython_blas is cython_blas is sys.modules["scipy.linalg.cython_blas"]
        e = float(scipy.linalg.expm(np.eye(1))[0, 0])
        F = powerbalance.LTIFilter([10.0], [1.0, 10.0]).discretize(1e-3)    # filters' lazy scipy.linalg
        print(json.dumps(dict(ab=ab.tolist(), sol=sol.tolist(), same=bool(same), e=e, Ad=float(F[0][0, 0]))))
    """)
    assert res["ab"] == [2.0, 2.0, 2.0] and res["sol"] == [0.5, 0.5, 0.5]
    assert res["same"]
    assert abs(res["e"] - 2.718281828459045) < 1e-12
    assert abs(res["Ad"] - 0.9900498337491681) < 1e-12


def test_examples_mapping_is_lazy_and_complete():
    res = _run("""
        import json, sys
        from powerbalance.examples import EXAMPLES
        names = sorted(EXAMPLES)
        assert "ph" in EXAMPLES and "circuit" in EXAMPLES and "nope" not in EXAMPLES
        lazy = "powerbalance.examples.ph_lti" not in sys.modules and "powerbalance.examples.circuit" not in sys.modules
        from powerbalance.examples import ph_lti, circuit
        ok = EXAMPLES["ph"] is ph_lti and EXAMPLES["circuit"] is circuit and dict(EXAMPLES.items())["ph"] is ph_lti
        import powerbalance.examples as ex
        print(json.dumps(dict(names=names, lazy=lazy, ok=ok, attr=ex.ph_lti is ph_lti, n=len(EXAMPLES))))
    """)
    assert res == dict(names=["circuit", "ph"], lazy=True, ok=True, attr=True, n=2)


def test_exit_keeps_pythons_collections_unless_asked():
    """The exit freeze is opt-in (POWERBALANCE_FAST_EXIT=1): by default a user's buffered file held in a reference
    cycle is flushed at exit as without powerbalance; with the option the teardown's collections are skipped."""
    import tempfile

    code = textwrap.dedent("""
        import atexit, gc, sys
        atexit.register(lambda: sys.stdout.write(f"frozen={gc.get_freeze_count()}\\n"))
        import powerbalance
        class Holder:
            pass
        h = Holder()
        h.f = open(sys.argv[1], "w")
        h.me = h
        h.f.write("data that must reach the file\\n")
    """)
    for value, frozen in ((None, False), ("1", True)):
        env = {k: v for k, v in os.environ.items() if k != "POWERBALANCE_FAST_EXIT"}
        if value is not None:
            env["POWERBALANCE_FAST_EXIT"] = value
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "log.txt")
            out = subprocess.run([sys.executable, "-c", code, path], env=env, capture_output=True, text=True,
                                 timeout=600)
            assert out.returncode == 0, out.stderr[-3000:]
            count = int(out.stdout.strip().splitlines()[-1].split("=")[1])
            assert (count > 0) is frozen, (value, count)
            if not frozen:
                with open(path) as fh:
                    assert fh.read() == "data that must reach the file\n"
