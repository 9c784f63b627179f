import os

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)

# The suite's tests were written for, and assert on, one named engine: they run with the scipy engine unless
# they name one (tests/test_engine_auto.py exercises the default "auto" choice itself), and they never start a
# background compilation of the compiled driver (they compile it in-process where they need it).
os.environ.setdefault("POWERBALANCE_ENGINE", "scipy")
os.environ.setdefault("POWERBALANCE_WARMUP", "0")


@pytest.fixture
def small_layout():
    """``(dims, opts, tab)``: a small G+D layout of the compiled engine (n = 2, p = 3, a 6-stage tableau)."""
    from powerbalance.compiled import layout

    dims = layout.Dims(n=2, nz=6, ne=2, nb=12, p=3, q=2, m=1, my=1, q_used=2, nch=3, r=2, max_steps=10, o_u=0,
                       o_thu=1, o_Y=3, o_Om=4, o_v=7, nv=3, o_est=10, o_A=4, fs=1, o_out=0)
    opts = layout.Opts(gam=0.2, rtol=1e-7, atol=1e-9, h_first=1e-5, h_max=1.0, h_min=1e-12, dt_fixed=0.0,
                       corr_tol=0.3, U1=3.6, expo=0.2, autonomous=True, n_pred_max=4)
    s = 6
    tab = layout.Tableau(a=np.zeros((s, s)), C=np.zeros((s, s)), m=np.zeros(s), e=np.zeros(s), c=np.zeros(s),
                         d=np.zeros(s), H=np.zeros((3, s)), radau_c=np.zeros(3), radau_a=np.zeros((3, 3)),
                         radau_dd=np.zeros(3))
    return dims, opts, tab
