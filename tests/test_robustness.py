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
