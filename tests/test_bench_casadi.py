"""The CasADi closed loop of benchmarks/casadi_loop.py is the system circuit.simulate integrates (issues 11, 12).

Skipped when casadi (the ``[bench]`` extra) is not installed.
"""

import os
import sys

import numpy as np
import pytest

ca = pytest.importorskip("casadi", reason="casadi is not installed (pip install powerbalance[bench])")

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
sys.path.insert(0, BENCH)
CL = pytest.importorskip("casadi_loop", reason="benchmarks/casadi_loop.py not found")

from powerbalance.examples import circuit  # noqa: E402


def test_gd_theta_hat_at_5s_matches_library():
    ref = circuit.simulate("gd", t_final=5.0, n_points=501, stall=None)      # LSODA rtol 1e-9, atol 1e-11
    cl = CL.CasadiLoop("gd", rtol=1e-10, atol=1e-12, t_final=5.0, n_points=501)
    t, S = cl.run()
    th = cl.theta_hat(S)
    assert np.allclose(t, ref.t)
    rel = np.max(np.abs(th[-1] - ref.theta_hat[-1]) / np.abs(ref.theta_hat[-1]))
    assert rel < 1e-4, rel
    assert np.max(np.abs(cl.x(S) - ref.x)) < 1e-3
    assert np.max(np.abs(th - ref.theta_hat)) < 1e-4


@pytest.mark.parametrize("kind", ["gd", "lsd", "drem"])
def test_initial_state_and_field_are_the_library_s(kind):
    loop, reg, est, ctrl, _ = CL.library_loop(kind)
    cl = CL.CasadiLoop(kind, n_points=3, t_final=0.1)
    np.testing.assert_array_equal(cl.initial_state(), loop.initial_state(circuit.EXAMPLE.x0))
    # theta_hat(0) replaced in the state: the same as the library's start from that theta0 (the filters start
    # at phi_S(x0), independent of theta_hat(0), for the circuit)
    loop2, *_ = CL.library_loop(kind, theta0=np.array([2.0, 0.3]))
    np.testing.assert_array_equal(cl.initial_state([2.0, 0.3]), loop2.initial_state(circuit.EXAMPLE.x0))
    chk = CL.check_against_library(kind, n_probe=12)
    assert chk["x"] < 1e-13 and chk["z"] < 1e-13 and chk["first_stage"] < 1e-8
    assert chk["delta"] < 1e-9 and chk["theta_hat_vs_terms"] < 1e-9
