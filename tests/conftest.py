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
