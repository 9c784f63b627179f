"""The sweep engine (issue 12): layout, resume, corrupt fragments, executors bit for bit, kill -9, bad input, CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

xr = pytest.importorskip("xarray")

import powerbalance as pb  # noqa: E402
from powerbalance.cli import main  # noqa: E402
from powerbalance.io import CheckpointWarning  # noqa: E402
from powerbalance.sweeps import (STATUS_RAISED, SpecError, SweepError, SweepSpec, load_sweep, sweep,  # noqa: E402
                                sweep_figures)

# circuit, LSODA, 1 s: ~0.1 s a run, no compilation (the compiled engine is exercised in test_fast_engine_sweep)
CIRCUIT = {"example": "circuit", "estimator": "gd", "t_final": 1.0, "engine": "scipy", "n_points": 101,
           "axes": {"theta0": {"grid": [[0.0, 3.0, 3], [0.0, 3.0, 3]]}}}


def toy(a, b=0.0, seed=None):
    """A cheap run function: deterministic given its point and seed; raises for a < 0."""
    if a < 0:
        raise ValueError(f"a = {a} is negative")
    noise = np.random.default_rng(seed).standard_normal()
    err = abs(a - b) * (1 + 1e-3 * noise)
    return {"error": float(err), "draw": int(seed % 1000), "label": f"a={a:g}"}


def anything(**kw):
    return {"error": 0.0}


def _same(a, b):
    xr.testing.assert_identical(a.drop_vars("wall_s"), b.drop_vars("wall_s"))


def _fragments(out):
    return sorted((Path(out) / "fragments").glob("part-*.json"))


def _indices(out):
    idx = []
    for p in _fragments(out):
        body = p.read_text().partition("\n")[2]
        idx += [r[0] for r in json.loads(body)["part"]["runs"]]
    return idx


@pytest.fixture(scope="module")
def circuit_full(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return out, sweep(CIRCUIT, out=out, progress=False, commit_every=0.0)


# ---------------------------------------------------------------------------- layout and outcomes

def test_dataset_dims_coords_and_outcomes(circuit_full):
    out, ds = circuit_full
    assert dict(ds.sizes) == {"theta0_0": 3, "theta0_1": 3}
    np.testing.assert_array_equal(ds["theta0_0"].values, [0.0, 1.5, 3.0])
    for v in ("converged", "error", "t_tol", "min_delta", "stalled", "max_abs_u", "status", "message", "wall_s",
              "done"):
        assert v in ds.data_vars, v
    assert ds["converged"].dtype == bool and ds["error"].dtype == float and ds["status"].dtype == np.int64
    assert ds.attrs["n_runs"] == ds.attrs["n_done"] == 9
    assert bool(ds["done"].all()) and (ds["status"] >= 0).all()
    # the run at theta0 = (1.5, 0.0) is the example's own simulate at that start
    from powerbalance.examples import circuit

    r = circuit.simulate("gd", t_final=1.0, theta0=[1.5, 0.0], n_points=101, rtol=1e-7, atol=1e-10,
                                     x_bound=1e4)
    assert ds["error"].sel(theta0_0=1.5, theta0_1=0.0) == np.max(np.abs(r.theta_hat[-1] - r.theta_true))
    assert np.isfinite(ds["min_delta"]).all()
    _same(load_sweep(out), ds)
    assert (out / "results.parquet").exists() and json.loads((out / "spec.json").read_text())["n_runs"] == 9


def test_spec_layout_zip_random_values_and_toml(tmp_path):
    spec = SweepSpec(run=toy, axes={"a": {"uniform": [0.0, 1.0], "n": 4, "seed": 3}, "b": [0.0, 1.0, 2.0]},
                     seed=5)
    ds = sweep(spec, progress=False)
    assert dict(ds.sizes) == {"a": 4, "b": 3}
    np.testing.assert_array_equal(ds["a"].values, np.random.default_rng(3).uniform(0.0, 1.0, (4, 1))[:, 0])
    assert ds["draw"].dtype == np.int64 and ds["label"].dtype == object and ds["converged"].dtype == bool
    assert ds["converged"].sum() == int((ds["error"] < 0.01).sum())
    again = sweep(spec, progress=False)
    _same(ds, again)                                   # seeds from the spec's seed and the point index
    z = SweepSpec(run=toy, axes={"a": [1.0, 2.0, 3.0], "b": {"grid": [0.0, 1.0, 3]}}, zip=[["a", "b"]])
    dz = sweep(z, progress=False)
    assert dict(dz.sizes) == {"a_b": 3} and list(dz["a"].values) == [1.0, 2.0, 3.0]
    assert list(dz["b"].dims) == ["a_b"]
    v = SweepSpec(example="circuit", axes={"x0": [[0.0, 0.0], [5.0, 1.0]], "estimator": ["gd", "lsd"]})
    assert [d for d, _ in v.layout.dims] == ["x0", "estimator"] and v.n_runs == 4
    np.testing.assert_array_equal(v.point(2)["x0"], [5.0, 1.0])
    assert v.point(3)["estimator"] == "lsd"
    cfg = tmp_path / "c.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 1.0\nengine = "scipy"\nn_points = 101\n'
                   '[axes]\ntheta0 = { grid = [[0.0, 3.0, 3], [0.0, 3.0, 3]] }\n')
    assert SweepSpec.from_toml(cfg).key == SweepSpec.from_dict(CIRCUIT).key


def test_estimator_and_noise_axes(tmp_path):
    spec = {"example": "circuit", "t_final": 1.0, "engine": "scipy", "n_points": 51,
            "axes": {"estimator": ["gd", "lsd"], "snr_db": [40.0], "noise_seed": [1]}}
    ds = sweep(spec, out=tmp_path / "n", progress=False)
    assert dict(ds.sizes) == {"estimator": 2, "snr_db": 1, "noise_seed": 1}
    assert (ds["status"] >= 0).all(), ds["message"].values
    rms = json.loads((tmp_path / "n" / "spec.json").read_text())["resolved"]["rms"]
    assert len(rms) == 2 and rms[0] > 1
    clean = sweep({**spec, "axes": {"estimator": ["gd", "lsd"]}}, progress=False)
    assert not np.array_equal(clean["error"].values, ds["error"].isel(snr_db=0, noise_seed=0).values)


# ---------------------------------------------------------------------------- resume, corruption, kill -9

def test_resume_after_deleting_fragments_equals_full_run(tmp_path, circuit_full):
    _, full = circuit_full
    out = tmp_path / "r"
    sweep(CIRCUIT, out=out, progress=False, commit_every=0.0)
    frags = _fragments(out)
    assert len(frags) == 9
    for p in frags[::2]:
        p.unlink()
    (out / "results.parquet").unlink()
    with pytest.warns(UserWarning, match="incomplete: 4 of 9"):
        partial = load_sweep(out)
    assert int(partial["done"].sum()) == 4
    ds = sweep(CIRCUIT, out=out, progress=False)
    _same(ds, full)
    assert sorted(_indices(out)) == list(range(9))     # nothing computed twice


def test_corrupt_fragment_is_recomputed_with_a_warning(tmp_path, circuit_full):
    _, full = circuit_full
    out = tmp_path / "c"
    sweep(CIRCUIT, out=out, progress=False, commit_every=0.0)
    victim = _fragments(out)[3]
    victim.write_text(victim.read_text()[:-20])         # truncated, as by a full disk or a copy
    with pytest.warns(CheckpointWarning, match="truncated"):
        ds = sweep(CIRCUIT, out=out, progress=False)
    _same(ds, full)
    assert victim.with_name(victim.name + ".corrupt").exists()
    assert sorted(_indices(out)) == list(range(9))


def _cli_sweep_until(cfg, out, fragments, timeout, *extra):
    """``powerbalance sweep cfg`` in a subprocess, returned once ``out`` holds ``fragments`` fragments (or it
    ended, or ``timeout`` seconds passed)."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen([sys.executable, "-m", "powerbalance", "sweep", str(cfg), "--out", str(out), "--json",
                             "--no-figures", *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if out.exists() and len(_fragments(out)) >= fragments:
            break
        time.sleep(0.02)
    return proc


def test_kill_9_then_resume_equals_uninterrupted(tmp_path):
    cfg = tmp_path / "k.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 1.0\nengine = "scipy"\nn_points = 51\n'
                   '[axes]\ntheta0 = { grid = [[0.0, 3.0, 6], [0.0, 3.0, 5]] }\n')
    out = tmp_path / "k"
    proc = _cli_sweep_until(cfg, out, 3, 60)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    n_before = len(set(_indices(out)))
    assert 0 < n_before < 30 and not (out / "results.parquet").exists()
    resumed = sweep(cfg, out=out, progress=False)
    assert sorted(_indices(out)) == list(range(30))    # the kept runs were not redone
    reference = sweep(cfg, progress=False)
    _same(resumed, reference)


def test_ctrl_c_on_processes_stops_promptly_and_resumes(tmp_path):
    """Ctrl-C on ``--executor processes``: the parent does not wait for the chunks in flight, says how to
    resume, exits 130; the resumed study equals an uninterrupted one."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 3.0\nengine = "scipy"\nn_points = 51\n'
                   '[axes]\ntheta0 = { grid = [[0.0, 3.0, 6], [0.0, 3.0, 4]] }\n')
    out = tmp_path / "c"
    proc = _cli_sweep_until(cfg, out, 2, 120, "--executor", "processes", "--workers", "2")
    if proc.poll() is not None:
        pytest.skip("the sweep finished before it could be interrupted")
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    stopped = time.monotonic() - t0
    err = proc.stderr.read().decode()
    assert proc.returncode == 130, err
    assert "interrupted; the finished runs are kept" in err and "Traceback" not in err
    assert stopped < 5.0, stopped
    assert 0 < len(set(_indices(out))) < 24
    _same(sweep(cfg, out=out, progress=False), sweep(cfg, progress=False))


# ---------------------------------------------------------------------------- executors

def test_local_and_processes_are_bit_identical(circuit_full, tmp_path):
    _, full = circuit_full
    ds = sweep(CIRCUIT, executor="processes", workers=2, chunk=2, out=tmp_path / "p", progress=False)
    _same(ds, full)
    spec = SweepSpec(run=toy, axes={"a": {"grid": [-1.0, 2.0, 7]}, "b": {"normal": [0.0, 1.0], "n": 3}})
    _same(sweep(spec, executor="processes", workers=2, progress=False), sweep(spec, progress=False))


def test_dask_local_cluster_gives_the_same(circuit_full):
    pytest.importorskip("distributed")
    _, full = circuit_full
    t0 = time.perf_counter()
    ds = sweep(CIRCUIT, executor="dask", workers=2, chunk=2, progress=False)
    _same(ds, full)
    assert time.perf_counter() - t0 < 60


def test_fast_engine_sweep_matches_processes():
    spec = {**CIRCUIT, "engine": "auto", "axes": {"theta0": {"grid": [[0.0, 3.0, 2], [0.5, 1.0, 2]]}}}
    ds = sweep(spec, progress=False)
    if not (ds["engine"] == "fast").all():
        pytest.skip(f"compiled engine not available here (engine 'auto' ran {set(ds['engine'].values.ravel())})")
    _same(sweep(spec, executor="processes", workers=2, progress=False), ds)


# ---------------------------------------------------------------------------- bad input

def test_unknown_axis_and_mismatched_zip_are_named():
    with pytest.raises(SpecError, match="unknown axis 'thta0' for example 'circuit'"):
        SweepSpec(example="circuit", axes={"thta0": [1.0, 2.0]})
    with pytest.raises(SpecError, match="unknown axis 'c'"):
        SweepSpec(run=toy, axes={"a": [1.0], "c": [1.0]})
    with pytest.raises(SpecError, match=r"zip 'x0_theta0': zipped axes must have the same length, got x0: 2, "
                                        r"theta0: 3"):
        SweepSpec(example="circuit", axes={"x0": [[0, 0], [1, 1]], "theta0": [[1, 1], [2, 2], [3, 3]]},
                  zip=[["x0", "theta0"]])
    with pytest.raises(SpecError, match="zip 'g': 'nope' is not an axis"):
        SweepSpec(run=toy, axes={"a": [1.0], "b": [1.0]}, zip={"g": ["a", "nope"]})
    with pytest.raises(SpecError, match=r"axes.theta0.grid\[1\] n"):
        SweepSpec(example="circuit", axes={"theta0": {"grid": [[0, 1, 3], [0, 1, 0]]}})
    with pytest.raises(SpecError, match="unknown key 'axis'"):
        SweepSpec.from_dict({"example": "circuit", "axis": {}})
    with pytest.raises(SpecError, match="argument 'a' has no value"):
        SweepSpec(run=toy, axes={"b": [1.0]})
    with pytest.raises(SpecError, match="two coordinates are named 'x_0'"):
        SweepSpec(run=anything, axes={"x": [[0.0, 0.0], [1.0, 1.0]], "x_0": [1.0]})
    with pytest.raises(SpecError, match=r"axes.gamma.values: 2.0 appears twice"):
        SweepSpec(run=anything, axes={"gamma": [1.0, 2.0, 2.0]})


@pytest.mark.parametrize("spec, match", [
    (dict(axes={"noise_seed": [1, 2, 3]}), r"noise_seed: seeds of measurement noise, but the spec has no noise level"),
    (dict(axes={"gamma": [10.0, 50.0]}, noise_seed=3), r"noise_seed: .* no noise level"),
    (dict(axes={"noise_rate": [10.0, 50.0]}), r"noise_rate: a rate of measurement noise"),
    (dict(axes={"noise_seed": [-1, 2]}, snr_db=40.0), r"axes.noise_seed: expected integers >= 0, got -1"),
    (dict(axes={"noise_seed": [1.5, 2]}, snr_db=40.0), r"axes.noise_seed: expected integers >= 0, got 1.5"),
    (dict(axes={"noise_seed": ["a"]}, snr_db=40.0), r"axes.noise_seed: expected integers >= 0, got 'a'"),
    (dict(axes={"noise_seed": {"uniform": [0, 9], "n": 3}}, snr_db=40.0), r"axes.noise_seed: expected a list"),
    (dict(axes={"estimator": ["gd", "lsdd"]}), r"axes.estimator: expected values among .* got 'lsdd'"),
    (dict(axes={}), r"axes: empty; a sweep needs at least one axis"),
])
def test_noise_seeds_without_noise_and_bad_axis_values_are_refused(spec, match):
    """A study that would silently run the same noise-free point, or fail in every run, is refused when read."""
    with pytest.raises(SpecError, match=match):
        SweepSpec(example="circuit", **spec)


def test_snr_db_inf_is_the_noise_free_level():
    spec = SweepSpec(example="circuit", axes={"snr_db": [math.inf, 40.0], "noise_seed": [1, 2]})
    assert spec.n_runs == 4
    assert SweepSpec(example="circuit", axes={"gamma": [10.0]}, snr_db=math.inf).snr_db == math.inf


def test_a_raising_run_is_recorded_and_the_sweep_goes_on(tmp_path):
    ds = sweep({"run": toy, "axes": {"a": [-2.0, -1.0, 0.5, 1.0]}}, out=tmp_path / "f", progress=False)
    assert list(ds["status"].values) == [STATUS_RAISED, STATUS_RAISED, 0, 0]
    assert ds["message"].values[0] == "ValueError: a = -2.0 is negative"
    assert ds.attrs["n_failed"] == 2 and ds.attrs["n_done"] == 4
    assert not ds["converged"].values[:2].any() and np.isfinite(ds["error"].values[2:]).all()
    _same(load_sweep(tmp_path / "f"), ds)


def test_unwritable_or_foreign_output_directory_is_refused(tmp_path):
    spec = {"run": toy, "axes": {"a": [1.0]}}
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SweepError, match="exists and is not a directory"):
        sweep(spec, out=f, progress=False)
    with pytest.raises(SweepError, match="cannot create directory"):
        sweep(spec, out=f / "sub", progress=False)
    if os.geteuid() != 0:                               # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(SweepError, match="cannot write in"):
            sweep(spec, out=ro, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("x")
    with pytest.raises(SweepError, match=r"not a sweep directory \(no spec.json\) and is not empty"):
        sweep(spec, out=foreign, progress=False)
    other = tmp_path / "other"
    sweep(spec, out=other, progress=False)
    with pytest.raises(SweepError, match=r"another specification \(differs in axes\)"):
        sweep({"run": toy, "axes": {"a": [2.0]}}, out=other, progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert sweep(spec, out=empty, progress=False).attrs["n_done"] == 1
    assert sweep(spec, out=empty, resume=False, progress=False).attrs["n_done"] == 1


def test_a_scheduler_that_does_not_answer_is_a_clear_error():
    pytest.importorskip("distributed")
    t0 = time.perf_counter()
    with pytest.raises(SweepError, match=r"scheduler 'tcp://127.0.0.1:1': no Dask scheduler answers"):
        sweep({"run": toy, "axes": {"a": [1.0]}}, executor="dask", scheduler="tcp://127.0.0.1:1", progress=False)
    assert time.perf_counter() - t0 < 20
    with pytest.raises(SweepError, match="executor='dask' only"):
        sweep({"run": toy, "axes": {"a": [1.0]}}, scheduler="tcp://127.0.0.1:1", progress=False)
    with pytest.raises(SweepError, match="executor: expected one of"):
        sweep({"run": toy, "axes": {"a": [1.0]}}, executor="threads", progress=False)


# ---------------------------------------------------------------------------- CLI and figures

def test_cli_sweep_json_and_figures(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 1.0\nengine = "scipy"\nn_points = 51\n'
                   '[axes]\ntheta0 = { grid = [[0.0, 3.0, 2], [0.0, 3.0, 2]] }\n')
    out = tmp_path / "o"
    assert main(["sweep", str(cfg), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {"n_runs", "n_done", "n_failed", "n_converged"} <= set(summary)
    assert summary["n_runs"] == summary["n_done"] == 4 and summary["n_failed"] == 0
    for stem in ("convergence_region", "error_hist", "t_tol_hist"):
        for ext in ("png", "svg"):
            assert (out / "figures" / f"{stem}.{ext}").stat().st_size > 1000
    ds = load_sweep(out)
    assert ds["converged"].dtype == bool and set(ds.sizes) == {"theta0_0", "theta0_1"}
    assert main(["sweep", str(cfg), "--out", str(out), "--json", "--no-figures"]) == 0   # resumed: nothing to do
    assert json.loads(capsys.readouterr().out)["n_done"] == 4


def test_cli_sweep_errors_exit_2_naming_the_culprit(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('example = "circuit"\n[axes]\nthta0 = { grid = [0.0, 1.0, 2] }\n')
    assert main(["sweep", str(bad)]) == 2
    assert "unknown axis 'thta0'" in capsys.readouterr().err
    bad.write_text('example = "circuit"\nzip = [["x0", "theta0"]]\n[axes]\nx0 = [[0, 0], [1, 1]]\ntheta0 = [[1, 1]]\n')
    assert main(["sweep", str(bad)]) == 2
    assert "same length, got x0: 2, theta0: 1" in capsys.readouterr().err
    bad.write_text('example = "circuit"\n[axes\n')
    assert main(["sweep", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert "no such file" in capsys.readouterr().err
    ok = tmp_path / "ok.toml"
    ok.write_text('example = "circuit"\nt_final = 1.0\n[axes]\ntheta0 = [[1.0, 1.0]]\n')
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    assert main(["sweep", str(ok), "--out", str(tmp_path / "busy")]) == 2
    assert "argument --out" in capsys.readouterr().err
    assert main(["sweep", str(ok), "--executor", "local", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "argument --scheduler" in capsys.readouterr().err


def test_figures_without_matplotlib_at_import(circuit_full, tmp_path):
    _, ds = circuit_full
    figs = sweep_figures(ds)
    assert set(figs) == {"convergence_region", "error_hist", "t_tol_hist"}
    one = sweep({"run": toy, "axes": {"a": [0.5, 1.0, 2.0]}}, progress=False)
    written = sweep_figures(one, tmp_path)
    assert all(p.exists() for ps in written.values() for p in ps)
    code = "import powerbalance as pb, sys; pb.sweep; pb.load_sweep; print('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


@pytest.mark.slow
def test_issue_config_reproduces_the_robustness_gd_row(tmp_path):
    """The issue's 11 x 11 theta_hat(0) grid: G+D converges from 48/121 starts, median time to 1 % 2.525 s
    (benchmarks/results/robustness/circuit/robustness.json, grid "theta", row "gd")."""
    cfg = tmp_path / "issue.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 20.0\n[axes]\n'
                   'theta0 = { grid = [[0.0, 3.0, 11], [0.0, 3.0, 11]] }\n')
    ds = sweep(cfg, executor="processes", workers=2, progress=False)
    assert ds.attrs["n_converged"] == 48 and ds.attrs["n_failed"] == 0
    t = ds["t_tol"].values
    assert np.median(t[np.isfinite(t)]) == pytest.approx(2.525, abs=0.03)
    assert bool(ds["converged"].sel(theta0_1=slice(0.0, 0.9)).all())      # theta_hat2(0) <= 1 converges


def test_lazy_exports_of_the_package():
    assert pb.load_sweep is load_sweep and pb.SweepSpec is SweepSpec and pb.sweep_figures is sweep_figures
    ds = pb.sweep({"run": toy, "axes": {"a": [1.0, 2.0]}}, progress=False)   # the function, or the callable package
    assert ds.attrs["n_done"] == 2


def test_cli_sweep_where_every_run_fails_exits_1(tmp_path, capsys):
    """Every run failing (here a theta0 of the wrong length) is not a success: exit 1 with the first message."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('example = "circuit"\nestimator = "gd"\nt_final = 0.5\nengine = "scipy"\nn_points = 11\n'
                   '[axes]\ntheta0 = [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--json", "--no-figures"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["n_failed"] == 2
    assert "every run failed; the first: " in captured.err and "theta0" in captured.err
