"""The driver's first compile on two cores (powerbalance.compiled.prebuild)."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from powerbalance.compiled import prebuild

ROOT = Path(prebuild.__file__).parent


def _decorated():
    """``{name: decorator}`` of the engine's functions (``_hot``, ``_inline``, ``njit``, or None)."""
    out = {}
    for path in ROOT.glob("*.py"):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.FunctionDef):
                dec = node.decorator_list[0] if node.decorator_list else None
                while isinstance(dec, ast.Call):
                    dec = dec.func
                out[node.name] = getattr(dec, "id", None)
                out[node.name, "calls"] = {c.func.id for c in ast.walk(node)
                                           if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
    return out


def test_the_loop_calls_every_kernel_by_address_and_nothing_directly():
    """The loop and the pieces inlined into it call no separately compiled function directly (numba would link
    its code into the loop's module, which then waits for it and re-optimises it): every kernel goes through its
    caller in :mod:`powerbalance.compiled.calls`, and the callers used are exactly the table's kernels."""
    from powerbalance.compiled import calls

    dec = _decorated()
    callers = {name.lstrip("_"): name for name in calls.KERNELS}
    seen, todo, direct, by_address = set(), ["_loop"], set(), set()
    while todo:
        name = todo.pop()
        for callee in dec.get((name, "calls"), ()):
            if callee in callers:
                by_address.add(callers[callee])
            if callee in seen or callee not in dec:
                continue
            seen.add(callee)
            if dec[callee] == "_inline":
                todo.append(callee)
            elif dec[callee] in ("_hot", "njit", "_kernel"):
                direct.add(callee)
    assert direct == set(), f"called directly from the loop: {sorted(direct)}"
    assert by_address == set(calls.KERNELS), by_address ^ set(calls.KERNELS)
    assert all(callable(getattr(calls, c)) for c in callers)


@pytest.mark.parametrize("fs", [0, 1, 2, 3])
def test_each_scheme_splits_its_kernels_between_the_processes(fs):
    """The second process compiles kernels of the run's scheme (and perhaps the loop), this one the rest; every
    kernel is some scheme's, and only G+D's schemes call its Radau step and mixing."""
    from powerbalance.compiled import calls

    kernels = calls.kernels_of(fs)
    jobs = prebuild.child_jobs(fs)
    assert set(jobs) <= set(kernels) | {prebuild.LOOP} and len(set(jobs)) == len(jobs)
    assert set(kernels) - set(jobs), "this process compiles something besides the model"
    assert ("_radau_first_stage" in kernels) == (fs in (1, 3)) == ("_delta_calY" in kernels)
    assert ("_own_first_stage" in kernels) == (fs == 2)
    assert set().union(*(calls.kernels_of(k) for k in (0, 1, 2, 3))) == set(calls.KERNELS)


def test_kernel_addresses_match_the_table():
    """Every kernel compiles to the return type the loop's callers read, and has an address once a run of its
    scheme needed it."""
    from powerbalance.compiled import calls

    ka = calls.addresses(1)
    assert ka.dtype.kind == "i" and ka.shape == (len(calls.KERNELS),)
    assert all(ka[calls.KERNELS.index(name)] != 0 for name in calls.kernels_of(1))
    assert calls.addresses(2) is ka and (ka != 0).all()          # filled in place: the loop's array
    for name, (disp, argtypes, restype) in calls.kernel_calls().items():
        assert disp.overloads[tuple(argtypes)].signature.return_type == restype, name


def test_nothing_starts_when_switched_off_or_the_driver_is_loaded(monkeypatch):
    started = []
    monkeypatch.setattr(prebuild.subprocess, "Popen", lambda *a, **k: started.append(a))
    monkeypatch.setenv(prebuild.ENV_SWITCH, "0")
    assert prebuild.start(1) is False
    monkeypatch.setenv(prebuild.ENV_SWITCH, "1")
    monkeypatch.setattr(prebuild, "_LOOP_DISPATCHER", [object()])
    assert prebuild.start(1) is False
    assert not started
    prebuild.finish()                         # no second process: nothing to wait for


def test_a_second_process_that_does_not_finish_is_not_waited_for_forever(monkeypatch):
    class Stuck:
        def wait(self, timeout):
            raise subprocess.TimeoutExpired("prebuild", timeout)

    monkeypatch.setattr(prebuild, "_compile", lambda names: None)
    monkeypatch.setattr(prebuild, "compile_loop", lambda *layout: None)
    monkeypatch.setattr(prebuild, "_CHILD", [(Stuck(), 2)])
    prebuild.finish()
    assert prebuild._CHILD == []


def test_a_typing_error_of_the_precompilation_is_left_to_the_run(monkeypatch):
    """A numba typing error in the pre-compilation does not stop ``finish``: the run then compiles what is
    missing, and a wrong table entry fails there, naming the kernel (``test_a_call_with_other_types...``)."""
    from numba.core.errors import TypingError

    class Done:
        def wait(self, timeout):
            return 0

    def wrong(names):
        raise TypingError("the table's types do not fit the kernel")

    monkeypatch.setattr(prebuild, "_compile", wrong)
    monkeypatch.setattr(prebuild, "compile_loop", lambda *layout: None)
    monkeypatch.setattr(prebuild, "_CHILD", [(Done(), 1)])
    prebuild.finish()
    assert prebuild._CHILD == []


_PROBE = """
import json, time
from numba.core import event
rec = event.RecordingListener()
event.register("numba:compile", rec)
t0 = time.perf_counter()
from powerbalance.examples import circuit
r = circuit.simulate(ESTIMATOR, engine="fast", t_final=0.05, stall=None)
from powerbalance.compiled import prebuild
compiled = sorted({e.data["dispatcher"].py_func.__name__ for _, e in rec.buffer
                   if e.is_start and "dispatcher" in e.data})
from powerbalance.compiled import calls
sigs = {name: [str(s) for s in d.signatures] for name, (d, _, _) in calls.kernel_calls().items()}
table = {name: str(tuple(a)) for name, (_, a, _) in calls.kernel_calls().items()}
print(json.dumps(dict(status=r.status, seconds=time.perf_counter() - t0, compiled=compiled, sigs=sigs,
                      table=table)))
"""


@pytest.mark.slow
@pytest.mark.parametrize("estimator, fs", [("gd", 1), ("default", 2)])
def test_an_empty_cache_compiles_the_childs_kernels_in_the_child(tmp_path, estimator, fs):
    """With an empty numba cache this process loads the second process's jobs instead of compiling them, nothing
    outside the run's scheme is compiled in either process, and every kernel compiled here was compiled with the
    table's argument types (~30 s each)."""
    from powerbalance.compiled import calls

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), POWERBALANCE_PARALLEL_COMPILE="1")
    code = f"ESTIMATOR = {estimator!r}\n" + _PROBE
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["status"] == 0
    jobs = prebuild.child_jobs(fs)
    assert not set(jobs) & set(got["compiled"]), got["compiled"]
    assert ("_loop" in got["compiled"]) == (prebuild.LOOP not in jobs)
    cached = {p.name.split(".")[1].split("-")[0] for p in tmp_path.rglob("*.nbi")}
    others = set(calls.KERNELS) - set(calls.kernels_of(fs))
    assert not {f"{name}_at" for name in others} & cached and not others & cached, sorted(cached)
    for name, sigs in got["sigs"].items():
        assert sigs in ([], [got["table"][name]]), (name, sigs, got["table"][name])
