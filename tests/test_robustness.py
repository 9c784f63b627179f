"""The robustness study's building blocks, its --quick CLI run, and the stall record of ``reproduce``."""

import contextlib
import io
import json

import numpy as np
import pytest

from powerbalance.cli import main
from powerbalance.robustness import grid_starts, time_to_tolerance


def test_grids_have_the_documented_sizes():
    th = grid_starts("circuit", "theta", 11)
    assert len(th) == 121 and {tuple(s["theta0"]) for s in th} >= {(0.0, 0.0), (3.0, 3.0), (0.3, 2.7)}
    assert len(grid_starts("circuit", "x0", 11)) == 121
    ph = grid_starts("ph", "x0", 11)
    assert len(ph) == 120 and all(np.abs(s["x0"]).max() > 0 for s in ph)
    ph_th = grid_starts("ph", "theta", 11)
    assert len(ph_th) == 121 and all(abs(np.linalg.norm(s["x0"]) - 1) < 1e-12 for s in ph_th)


@pytest.mark.parametrize("err, t1", [([1, 1, 0.001, 0.001], 2.0), ([0.001] * 4, 0.0), ([1, 0.001, 1, 0.001], 3.0),
                                     ([0.001, 0.001, 0.001, 1], np.inf)])
def test_time_to_tolerance(err, t1):
    assert time_to_tolerance(np.arange(4.0), np.array(err), 0.01) == t1


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.mark.slow   # ~23 s; the default run keeps the studies' other tests
def test_robustness_quick_cli_on_ph(tmp_path):
    code, stdout, stderr = _run(["robustness", "ph", "--quick", "--out", str(tmp_path), "--json"])
    assert code == 0, stderr
    study = json.loads((tmp_path / "robustness.json").read_text())
    assert json.loads(stdout)["example"] == "ph"
    for stem in ("convergence_theta", "convergence_x0", "noise"):
        assert (tmp_path / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    th = study["grids"]["theta"]["summary"]
    assert th["lsd"]["fraction"] == 1.0 and study["grids"]["x0"]["summary"]["lsd"]["fraction"] == 1.0
    assert th["gd"]["converged"] < th["gd"]["n"]                 # the paper's G+D misses some starts
    assert th["gradient"]["converged"] == 0                      # and the standard scheme all of them
    assert th["gradient"]["stall_flag_on_failures"] == th["gradient"]["failures"]
    assert th["lsd"]["median_t1_on_gd_converged"] < th["gd"]["median_t1"] / 2
    rows = study["noise"]["rows"]
    assert {r["estimator"] for r in rows} == {"gd", "lsd", "drem", "ngd", "gradient"}
    assert all(r["failed"] == 0 for r in rows if r["estimator"] != "gradient")


def test_reproduce_summary_records_the_stall_detector(tmp_path):
    code, _, stderr = _run(["reproduce", "circuit", "--out", str(tmp_path), "--json"])
    assert code == 0, stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["gd"]["stall"]["stalled"] is False
    assert s["gradient"]["stall"]["stalled"] is True           # the paper's failing scheme, flagged
    assert s["gradient"]["stall"]["criterion"]["duration"] == 5.0
    assert "StalledEstimatorWarning" not in stderr                # recorded in the summary, not printed


# ---------------------------------------------------------------------------- the study on pb.sweep

def _tiny():
    from powerbalance.robustness import StudyConfig

    return StudyConfig(n=2, t_final=2.0, estimators=("gd", "lsd"), engines=("scipy",), crosscheck_gd_scipy=False,
                       snr_db=(40.0,), seeds=(1, 2), noise_t_final=2.0, n_points=101,
                       extra={"filters": ("F1 = 10/(p+10)",)})


def test_convergence_study_runs_on_sweep_and_resumes_from_its_store(tmp_path):
    pytest.importorskip("xarray")
    from powerbalance.examples import circuit
    from powerbalance.robustness import convergence_study, run_start

    cfg = _tiny()
    first = convergence_study("circuit", "theta", cfg, out=tmp_path / "s")
    stores = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert [s.split("-")[0] for s in stores] == ["gd", "lsd"]                  # one sweep per estimator
    for s in stores:
        assert (tmp_path / "s" / s / "results.parquet").exists()
    victim = sorted((tmp_path / "s" / stores[1] / "fragments").glob("part-*.json"))
    assert victim
    victim[0].unlink()                                                        # lost runs are recomputed ...
    again = convergence_study("circuit", "theta", cfg, out=tmp_path / "s")
    for name in ("gd", "lsd"):
        for a, b in zip(first["runs"][name], again["runs"][name]):
            assert {k: v for k, v in a.items() if k != "wall"} == {k: v for k, v in b.items() if k != "wall"}
    assert again["summary"]["lsd"]["converged"] == first["summary"]["lsd"]["converged"]
    # ... and a run is the example's own simulate at that start (the time to 1 % and the 1-norm final error)
    r = circuit.simulate("lsd", t_final=2.0, n_points=101, theta0=[3.0, 0.0], rtol=1e-7, atol=1e-10, x_bound=1e4)
    rec = next(x for x in first["runs"]["lsd"] if x["start"]["at"] == (3.0, 0.0))
    assert rec["err_final"] == np.abs(r.theta_hat[-1] - r.theta_true).sum() and rec["nfev"] == r.nfev
    assert {k: v for k, v in run_start(circuit, "lsd", {"theta0": np.array([3.0, 0.0]), "at": (3.0, 0.0)}, cfg)
            .items() if k != "wall"} == {k: v for k, v in rec.items() if k != "wall"}


def test_noise_study_rows_from_sweeps(tmp_path):
    pytest.importorskip("xarray")
    from powerbalance.robustness import noise_study

    cfg = _tiny()
    nz = noise_study("ph", cfg, out=tmp_path / "n")
    assert [(r["filter"], r["snr_db"], r["estimator"]) for r in nz["rows"]] == [
        ("F1 = 10/(p+10)", 40.0, "gd"), ("F1 = 10/(p+10)", 40.0, "lsd")]
    for r in nz["rows"]:
        assert r["n"] == 2 and r["failed"] == 0 and r["seeds"] == [1, 2]
        assert r["errors"][0] != r["errors"][1]                              # two noise realisations
        assert np.allclose(r["bias"], np.mean(r["errors"], axis=0))
    again = noise_study("ph", cfg, out=tmp_path / "n")                       # read back from the sweeps
    assert [r["errors"] for r in again["rows"]] == [r["errors"] for r in nz["rows"]]
