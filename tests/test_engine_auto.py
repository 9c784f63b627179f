"""engine="auto", the default of ``simulate``: which engine runs, why, and the driver's background compilation."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.compiled import warm
from powerbalance.examples import circuit


def _fresh(code: str, env_extra: dict, timeout=300) -> dict:
    """Run ``code`` in a fresh interpreter (the default engine, no conftest); it prints one JSON line."""
    env = {k: v for k, v in os.environ.items() if k not in ("POWERBALANCE_ENGINE", "POWERBALANCE_WARMUP")}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


_README_CALL = """
import json
from powerbalance.examples import circuit
r = circuit.simulate("gd", t_final=2.0)
print(json.dumps({"engine": r.settings["engine"], "reason": r.settings["engine_reason"],
                  "requested": r.settings["engine_requested"], "theta": r.theta_hat[-1].tolist()}))
"""


def test_auto_runs_compiled_once_the_driver_is_ready_and_matches_the_explicit_engines():
    fast = circuit.simulate("gd", t_final=2.0, engine="fast")    # compiles (or loads) the driver: ready from now
    assert warm.driver_ready(1)
    auto = circuit.simulate("gd", t_final=2.0, engine="auto")
    assert auto.settings["engine"] == "fast" and auto.settings["engine_requested"] == "auto"
    assert auto.settings["engine_reason"] == "the compiled driver is ready"
    np.testing.assert_array_equal(auto.theta_hat, fast.theta_hat)
    scipy = circuit.simulate("gd", t_final=2.0, engine="scipy")
    np.testing.assert_allclose(auto.theta_hat[-1], scipy.theta_hat[-1], rtol=0, atol=2e-5)


def test_a_fresh_process_on_a_machine_with_the_driver_compiled_takes_the_compiled_engine():
    circuit.simulate("gd", t_final=0.1, engine="fast")           # the marker of this installation is written
    got = _fresh(_README_CALL, {})
    assert got["engine"] == "fast", got
    assert got["requested"] == "auto"


def test_an_empty_cache_runs_scipy_and_says_why(tmp_path):
    got = _fresh(_README_CALL, {"NUMBA_CACHE_DIR": str(tmp_path), "POWERBALANCE_WARMUP": "0"})
    assert got["engine"] == "scipy"
    assert "not compiled on this machine yet" in got["reason"] and "disabled" in got["reason"]
    ref = circuit.simulate("gd", t_final=2.0, engine="scipy").theta_hat[-1]
    np.testing.assert_allclose(got["theta"], ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("options, engine, why", [
    (dict(method="Radau"), "scipy", "'method' is the scipy engine's"),
    (dict(x_bound=1e4), "scipy", "'x_bound' is the scipy engine's"),
    (dict(dt=1e-3), "fast", "'dt' is the compiled engine's"),
])
def test_an_option_of_one_engine_selects_it(options, engine, why):
    r = circuit.simulate("gd", t_final=0.5, engine="auto", **options)
    assert r.settings["engine"] == engine and why in r.settings["engine_reason"]


def test_a_loop_the_compiled_engine_refuses_runs_on_scipy():
    circuit.simulate("gd", t_final=0.1, engine="fast")
    r = circuit.simulate("ivlsd", t_final=0.5, engine="auto")
    assert r.settings["engine"] == "scipy"
    assert r.settings["engine_reason"].startswith("the compiled engine cannot run this loop")


def test_the_environment_names_the_default_engine(monkeypatch):
    monkeypatch.setenv("POWERBALANCE_ENGINE", "fast")
    assert circuit.simulate("gd", t_final=0.2).settings["engine"] == "fast"
    monkeypatch.setenv("POWERBALANCE_ENGINE", "numba")
    with pytest.raises(ValueError, match="engine: expected 'auto', 'scipy' or 'fast', got 'numba' "
                                         r"\(from the environment variable POWERBALANCE_ENGINE\)"):
        circuit.simulate("gd", t_final=0.2)


def test_background_warmup_starts_once_and_honours_the_switch(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    started = []

    class FakePopen:
        def __init__(self, argv, **kw):
            started.append(argv)
            self.pid = 4242

    monkeypatch.setattr(warm.subprocess, "Popen", FakePopen)
    monkeypatch.setenv("POWERBALANCE_WARMUP", "0")
    assert warm.start_background_warmup().startswith("disabled")
    monkeypatch.setenv("POWERBALANCE_WARMUP", "1")
    assert warm.start_background_warmup() == "started (pid 4242)"
    assert started[0][1:3] == ["-m", "powerbalance.warmup"]
    assert warm.start_background_warmup() == "running (another process)"     # the lock is fresh
    assert len(started) == 1
    lock = warm.lock_path()
    os.utime(lock, (0, 0))                                                   # a stale lock: its process died
    assert warm.start_background_warmup() == "started (pid 4242)"
    assert len(started) == 2


def test_warmup_command_makes_the_driver_ready():
    from powerbalance.cli import main

    assert main(["warmup", "--quiet"]) == 0
    assert warm.driver_ready()
    assert pb.warmup() > 0


def test_a_failed_background_compilation_is_not_restarted_at_every_call(monkeypatch, tmp_path):
    import importlib

    wu = importlib.import_module("powerbalance.warmup")          # the module (pb.warmup is its function)

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("POWERBALANCE_WARMUP", "1")

    def broken(verbose=False):
        raise RuntimeError("numba said no")

    monkeypatch.setattr(wu, "warmup", broken)
    lock = warm.lock_path()
    os.makedirs(os.path.dirname(lock))
    open(lock, "w").close()
    assert wu.main(["--quiet", "--lock", lock]) == 1             # what the background child runs
    assert not os.path.exists(lock)
    with open(warm.failure_path()) as fh:
        assert "numba said no" in fh.read()
    assert warm.start_background_warmup().startswith("not started: an earlier background compilation failed")
    monkeypatch.setattr(wu, "warmup", lambda verbose=False: 0.0)
    wu.main(["--quiet"])                                          # the foreground command clears and retries
    assert not os.path.exists(warm.failure_path())


def test_readiness_is_kept_per_group_of_kernels(monkeypatch, tmp_path):
    """A run marks its scheme's kernels (and the block's, which every scheme calls) ready, in this process and on
    disk; a new process reads the markers; ``driver_ready()`` asks for every scheme."""
    from types import SimpleNamespace

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(warm, "_LOADED", set())
    driver = SimpleNamespace(stats=SimpleNamespace(cache_path=str(tmp_path)))
    assert not any(warm.driver_ready(fs) for fs in (0, 1, 2, 3))
    warm.mark_driver_ready(driver, 2)                             # an LS+D run
    assert warm.driver_ready(2) and warm.driver_ready(0)
    assert not warm.driver_ready(1) and not warm.driver_ready(3) and not warm.driver_ready()
    monkeypatch.setattr(warm, "_LOADED", set())                   # a new process
    assert warm.driver_ready(2) and not warm.driver_ready(1)
    warm.mark_driver_ready(driver, 3)                             # normalised G+D: G+D's kernels
    assert warm.driver_ready(1) and warm.driver_ready()
    assert sorted(p.name.split("-")[-1] for p in tmp_path.rglob("driver-*.ok")) == ["block.ok", "gd.ok", "own.ok"]


def test_auto_says_which_scheme_s_kernels_are_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("POWERBALANCE_WARMUP", "0")
    monkeypatch.setattr(warm, "_LOADED", {"gd", "block"})           # G+D ran here, LS+D did not
    r = circuit.simulate("default", t_final=0.2, engine="auto")
    assert r.settings["engine"] == "scipy"
    assert "kernels for this estimator's scheme (own) are not compiled" in r.settings["engine_reason"]
