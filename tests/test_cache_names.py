"""Compiled code loaded from numba's cache runs its own body (numba issue #10486; issue 11).

numba names machine code by module, qualified name and a per-process counter. Every generated model was
``powerbalance.compiled.codegen.model``, and two processes compiling in the same order gave it the same
number: a process that loaded two such models from the cache ran one body for both (measured: a DREM run
after a G+D model was loaded returned its initial estimate, status 0). Now each generated entry is named
by its file's digest (:func:`powerbalance._gencache.distinct_name`) and numba's counter starts at a random
offset per process (:func:`powerbalance._numba_compat.distinct_function_ids`).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from powerbalance.compiled import api, calls
from powerbalance.examples import circuit


def _entry_names():
    sig = calls.model_type().signature
    out = {}
    for funcs, _, info in api._DRIVER_CACHE.values():
        model = funcs["model"]
        out[model.py_func.__qualname__] = (model.overloads[tuple(sig.args)].fndesc.llvm_func_name,
                                           model.py_func.__code__.co_filename)
    return out


def test_each_generated_model_is_named_by_its_file():
    for est in ("gd", "drem"):
        r = circuit.simulate(est, engine="fast", stall=None, t_final=0.05, n_points=3)
        assert r.engine == "fast"
    names = _entry_names()
    assert len(names) >= 2
    symbols = [sym for sym, _ in names.values()]
    assert len(set(symbols)) == len(symbols)
    for qualname, (sym, path) in names.items():
        assert qualname.startswith("model_")
        digest = qualname[len("model_"):]
        assert len(digest) == 20 and digest in sym
        if path.endswith(".py"):
            assert os.path.basename(path).startswith(f"pbfast_{digest}")


_STEP = r"""
import itertools, sys
import numba.core.bytecode as BC
from powerbalance.examples import circuit

step = sys.argv[1]
if step != "load":
    original = BC.FunctionIdentity.from_function.__func__

    def from_function(cls, pyfunc):      # the generated entry gets the same number in both processes
        self = original(cls, pyfunc)
        if pyfunc.__name__.startswith("model") and pyfunc.__name__ != "model_eval":
            self.unique_id, self.unique_name = 4242, f"{self.func_qualname}$4242"
        return self

    BC.FunctionIdentity.from_function = classmethod(from_function)
    r = circuit.simulate(step, engine="fast", stall=None, t_final=5.0)
else:
    d1 = circuit.simulate("drem", engine="fast", stall=None, t_final=5.0)
    circuit.simulate("gd", engine="fast", stall=None, t_final=5.0)
    r = circuit.simulate("drem", engine="fast", stall=None, t_final=5.0)
    assert r.engine == "fast" and r.status == 0
    from powerbalance.compiled import api, calls
    sig = calls.model_type().signature
    res = [f["model"].overloads[tuple(sig.args)] for f, _, _ in api._DRIVER_CACHE.values()]
    find = [getattr(c.library, "_powerbalance_lookup", c.library.get_pointer_to_function) for c in res]
    print(len({c.fndesc.llvm_func_name for c in res}), len({f(c.fndesc.llvm_func_name) for f, c in zip(find, res)}))
    print(abs(r.theta_hat - d1.theta_hat).max())
"""


@pytest.mark.slow
def test_a_model_loaded_after_another_from_the_cache_runs_its_own_body(tmp_path):
    """DREM's and G+D's models compiled in two processes with the same counter, then loaded in a third: the
    DREM run after G+D's model was loaded gives the numbers of the first DREM run, and numba's lookup of each
    model's symbol finds its own code (before the names of their own both symbols were one, and the DREM run
    returned theta_hat(0) = (0.5, 0.5) where the lookup was not kept from the first run)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), POWERBALANCE_WARMUP="0")
    for step in ("drem", "gd", "load"):
        done = subprocess.run([sys.executable, "-c", _STEP, step], env=env, capture_output=True, text=True,
                              timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
    names, addresses, diff = done.stdout.split()[-3:]
    assert (names, addresses) == ("2", "2")    # two symbols, each resolving to its own code
    assert float(diff) == 0.0
