"""``powerbalance identify`` and ``make-log``: table, JSON, files written atomically, nothing written on failure."""

from __future__ import annotations

import contextlib
import io
import json
import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from powerbalance.cli import main  # noqa: E402
from powerbalance.examples import rigs  # noqa: E402


def _run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "pend.csv"
    rigs.make_log("pendulum", snr_db=40, seed=0, t_final=10.0, rate=200.0).to_csv(path, index=False)
    return path


def test_identify_table_json_and_files(log, tmp_path):
    code, out, err = _run("identify", "--model", "pendulum", "--data", str(log))
    assert code == 0, err
    assert "estimate" in out and "lower95" in out and " m " in out.replace("\n", " ")
    code, out, err = _run("identify", "--model", "pendulum", "--data", str(log), "--json", "--out", str(tmp_path / "o"))
    assert code == 0, err
    d = json.loads(out)
    assert set(d["theta"]) == {"m", "l", "b"} and set(d["ci95"]) == {"m", "l", "b"}
    assert abs(d["theta"]["m"] / 0.8 - 1) < 0.01
    assert d["method"]["name"] == "oe"
    files = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert files == ["identification.json", "identification.png", "identification.svg"]
    assert json.loads((tmp_path / "o" / "identification.json").read_text())["theta"] == d["theta"]


def test_columns_option_renames(log, tmp_path):
    df = rigs.make_log("pendulum", t_final=10.0, rate=200.0).rename(columns={"phi": "angle"})
    path = tmp_path / "renamed.parquet"
    df.to_parquet(path, index=False)
    code, out, err = _run("identify", "--model", "pendulum", "--data", str(path), "--columns", "angle=phi",
                          "--method", "ls", "--json")
    assert code == 0, err
    assert abs(json.loads(out)["theta"]["l"] / 0.6 - 1) < 1e-6


MALICIOUS = """
states = ["q", "v"]
inputs = ["u"]
params = ["m"]
storage = "__import__('os').system('touch {marker}')"
supply = "u*v"
"""


@pytest.mark.parametrize("case, match", [
    ("malicious", "storage"),
    ("missing_column", "missing column"),
    ("bad_columns", "--columns"),
    ("no_file", "no such file"),
])
def test_bad_input_exits_2_and_writes_nothing(log, tmp_path, case, match):
    out_dir = tmp_path / "out"
    model, data, extra = "pendulum", str(log), []
    marker = tmp_path / "PWNED"
    if case == "malicious":
        model = tmp_path / "evil.toml"
        model.write_text(MALICIOUS.format(marker=marker))
        model = str(model)
    elif case == "missing_column":
        bad = tmp_path / "bad.csv"
        rigs.make_log("pendulum", t_final=2.0, rate=100.0).drop(columns=["w"]).to_csv(bad, index=False)
        data = str(bad)
    elif case == "bad_columns":
        extra = ["--columns", "phi"]
    elif case == "no_file":
        data = str(tmp_path / "nope.csv")
    code, out, err = _run("identify", "--model", model, "--data", data, "--out", str(out_dir), *extra)
    assert code == 2
    assert match in err
    assert not out_dir.exists()
    assert not marker.exists()


def test_make_log(tmp_path):
    code, out, err = _run("make-log", "friction", "--snr", "30", "--out", str(tmp_path / "f.csv"), "--t-final", "5",
                          "--rate", "200")
    assert code == 0, err
    import pandas as pd

    df = pd.read_csv(tmp_path / "f.csv")
    assert list(df.columns) == ["t", "q", "w", "u"] and len(df) == 1001
    code, out, err = _run("make-log", "friction", "--out", str(tmp_path / "f.txt"))
    assert code == 2 and ".csv or .parquet" in err


def test_model_and_log_errors_from_the_library_exit_2(tmp_path):
    bad_model = tmp_path / "wrong.toml"
    bad_model.write_text('states = ["q", "v"]\ninputs = ["u"]\nparams = ["m", "c"]\n'
                         'storage = "m*v**2/2"\ndissipation = "c*v**2"\nsupply = "u*v"\n'
                         'dynamics = ["v", "(u - 2*c*v)/m"]\n')
    log = tmp_path / "log.csv"
    rigs.make_log("duffing", t_final=2.0, rate=100.0).to_csv(log, index=False)
    code, out, err = _run("identify", "--model", str(bad_model), "--data", str(log))
    assert code == 2 and "power balance" in err
    empty = tmp_path / "empty.csv"
    empty.write_text("t,q,v,u\n")
    code, out, err = _run("identify", "--model", "duffing", "--data", str(empty))
    assert code == 2 and "at least 20 samples, got 0" in err


def test_input_hold_option_and_a_mismatch_printed_once(log, tmp_path):
    """``--input-hold`` reaches identify; a log the model does not explain (a state's sign flipped) exits 0 with
    one note saying so (the library's ModelMismatchWarning is not printed a second time)."""
    code, out, err = _run("identify", "--model", "pendulum", "--data", str(log), "--input-hold", "zoh", "--json")
    assert code == 0, err
    assert json.loads(out)["method"]["input_hold"] == "zoh"

    bad = tmp_path / "flipped.csv"
    df = rigs.make_log("friction", snr_db=40, seed=2, t_final=20.0, rate=500.0)
    df["w"] = -df["w"]
    df.to_csv(bad, index=False)
    code, out, err = _run("identify", "--model", "friction", "--data", str(bad))
    assert code == 0, err
    assert out.count("does not explain the data") == 1 and "ModelMismatchWarning" not in err
