"""``powerbalance reproduce`` against the paper's §5 numbers, its output files, and its bad-input paths."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from powerbalance import __version__  # noqa: E402
from powerbalance.cli import main  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PAPER_THETA_HAT = np.array([1.00, 0.17, 0.25])  # §5.2, gradient scheme
FIGURES = {
    "circuit": ["fig2_gd_estimates", "fig3_gd_x2", "fig4_gradient_estimates", "fig5_gradient_x2",
                "gd_delta", "error_log"],
    "ph": ["gd_estimates", "gd_states", "gradient_estimates", "gradient_states", "gd_delta", "error_log"],
}
REQUIRED = ["gd.theta_hat_final", "gd.theta_true", "gd.x_final", "gd.delta_final", "gd.error_final",
            "gd.status", "gd.message", "gradient.Theta_hat_final", "gradient.Theta_true", "gradient.x_final",
            "gradient.theta_used_final", "gradient.status", "gradient.message", "x_star", "settings.gd",
            "settings.gradient", "paper", "checks", "version", "engine", "wall_time_s.total", "figures"]


def _reject_constant(name):
    raise ValueError(f"non-standard JSON constant {name}")


def _reproduce(example: str, out: Path):
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["reproduce", example, "--out", str(out), "--json"])
    return code, stdout.getvalue(), stderr.getvalue()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``runs(example)``: one ``reproduce <example> --json`` per module (exit code, stdout, out dir, summary)."""
    cache = {}

    def get(example):
        if example not in cache:
            out = tmp_path_factory.mktemp(example)
            code, stdout, stderr = _reproduce(example, out)
            summary = json.loads((out / "summary.json").read_text(), parse_constant=_reject_constant)
            cache[example] = dict(example=example, code=code, stdout=stdout, stderr=stderr, out=out, summary=summary)
        return cache[example]

    return get


@pytest.fixture(params=["circuit", "ph"])
def run(request, runs):
    return runs(request.param)


def _get(d: dict, dotted: str):
    for key in dotted.split("."):
        d = d[key]
    return d


def test_exit_code_and_stdout_is_the_summary(run):
    assert run["code"] == 0, run["stderr"]
    assert json.loads(run["stdout"], parse_constant=_reject_constant) == run["summary"]


def test_figures_are_png_and_nothing_else_is_left(run):
    names = [f"{stem}.png" for stem in FIGURES[run["example"]]]
    assert run["summary"]["figures"] == names
    for name in names:
        data = (run["out"] / name).read_bytes()
        assert len(data) > 10_000 and data[:8] == PNG_MAGIC, name
    # atomic writes: no temporary files survive
    assert sorted(p.name for p in run["out"].iterdir()) == sorted(names + ["summary.json"])


def test_summary_keys_and_settings(run):
    s = run["summary"]
    for key in REQUIRED:
        _get(s, key)
    assert s["version"] == __version__ and s["engine"] == "scipy"
    assert s["gd"]["status"] == 0 and s["gradient"]["status"] == 0
    gd, gr = s["settings"]["gd"], s["settings"]["gradient"]
    for cfg in (gd, gr):
        for key in ("lam", "gamma", "theta0", "x0", "t_final", "example", "method", "rtol", "atol"):
            assert key in cfg, key
    for key in ("gamma_g", "theta_g0", "T", "P"):
        assert key in gd, key
    assert all(c["ok"] for c in s["checks"].values()), s["checks"]


def test_circuit_reproduces_the_paper(runs):
    s = runs("circuit")["summary"]
    settings = s["settings"]
    assert (settings["gd"]["gamma_g"], settings["gd"]["gamma"], settings["gd"]["lam"]) == (100.0, 50.0, 10.0)
    assert settings["gradient"]["gamma"] == 30.0 and settings["gd"]["kappa"] == 15.0
    np.testing.assert_allclose(s["gd"]["theta_hat_final"], [1.0, 1.5], atol=1e-3)
    np.testing.assert_allclose(s["gd"]["theta_true"], [1.0, 1.5])
    np.testing.assert_allclose(s["gradient"]["Theta_true"], [1.0, 1.0, 1.5])
    np.testing.assert_allclose(s["gradient"]["Theta_hat_final"], PAPER_THETA_HAT, atol=0.02)
    np.testing.assert_allclose(s["paper"]["gradient.Theta_hat_final"], PAPER_THETA_HAT)
    assert abs(s["gd"]["x_final"][1] - 15.0) < 0.05
    assert s["gradient"]["x_final"][1] < 5.0
    np.testing.assert_allclose(s["x_star"], [22.5, 15.0])
    assert 0.0 < s["gd"]["delta_final"] <= 1.0
    chk = s["checks"]["gradient_Theta_hat_vs_paper"]
    assert chk["value"] == pytest.approx(np.max(np.abs(np.array(s["gradient"]["Theta_hat_final"]) - PAPER_THETA_HAT)))


def test_ph_contrast(runs):
    s = runs("ph")["summary"]
    assert s["gd"]["error_final"] < 1e-6
    assert abs(s["gd"]["theta_hat_final"][0] - 2.0) < 1e-6
    assert abs(s["gradient"]["theta_used_final"][0] - 2.0) > 0.1
    assert s["gradient"]["error_final"] > 0.1
    np.testing.assert_allclose(s["gradient"]["Theta_true"], [2.0, 4.0])
    np.testing.assert_allclose(s["x_star"], [0.0, 0.0])
    assert np.max(np.abs(s["gd"]["x_final"])) < 1e-6


def _main_captured(argv, capsys):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("argv, fragment", [
    (["reproduce", "pendulum"], "argument example: invalid choice: 'pendulum'"),
    (["reproduce", "circuit", "--engine", "jax"], "argument --engine: invalid choice: 'jax'"),
    (["reproduce", "circuit", "--t-final", "-1"], "argument --t-final"),
    (["reproduce", "circuit", "--t-final", "nan"], "argument --t-final"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    ([], "reproduce"),
])
def test_bad_arguments_exit_2(argv, fragment, capsys):
    code, out, err = _main_captured(argv, capsys)
    assert code == 2
    assert fragment in err and "Traceback" not in err


@pytest.mark.parametrize("make_out", [
    lambda tmp: tmp / "a_file",                 # --out is an existing file
    lambda tmp: tmp / "a_file" / "sub",         # --out below a file
])
def test_out_not_a_directory_exits_2_before_simulating(make_out, tmp_path, capsys, monkeypatch):
    (tmp_path / "a_file").write_text("keep me")
    from powerbalance.examples import circuit

    monkeypatch.setattr(circuit, "simulate", lambda *a, **k: pytest.fail("simulated despite a bad --out"))
    code, out, err = _main_captured(["reproduce", "circuit", "--out", str(make_out(tmp_path))], capsys)
    assert code == 2
    assert "argument --out" in err and "a_file" in err and "Traceback" not in err
    assert (tmp_path / "a_file").read_text() == "keep me"


def test_interrupted_write_keeps_the_old_file(tmp_path):
    from powerbalance.cli import _write_atomic

    target = tmp_path / "summary.json"
    target.write_text("old")

    def half_then_fail(fh):
        fh.write(b"{\"trunc")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _write_atomic(target, half_then_fail)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["summary.json"]
    _write_atomic(target, lambda fh: fh.write(b"new"))
    assert target.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_version(capsys):
    code, out, err = _main_captured(["--version"], capsys)
    assert code == 0 and out.strip() == f"powerbalance {__version__}"


def test_only_plotting_imports_matplotlib():
    src = Path(__file__).resolve().parents[1] / "src" / "powerbalance"
    importers = sorted(str(p.relative_to(src)) for p in src.rglob("*.py")
                       if "import matplotlib" in p.read_text() or "from matplotlib" in p.read_text())
    assert importers == ["plotting.py", "sweeps/figures.py"]     # the sweep report's figures: lazily, inside functions
    code = ("import sys, powerbalance, powerbalance.examples, powerbalance.cli; "
            "sys.exit('matplotlib' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


def test_plot_result_panels():
    from powerbalance.examples import ph_lti

    r = ph_lti.simulate("gd", t_final=1.0, n_points=201)
    fig = r.plot(which=("estimates", "states", "delta"), log_error=True)
    axes = fig.axes
    assert len(axes) == 4 and axes[-1].get_yscale() == "log"
    dashed = [ln for ln in axes[0].get_lines() if ln.get_linestyle() == "--"]
    assert [ln.get_ydata()[0] for ln in dashed] == [2.0]  # the true theta
    with pytest.raises(ValueError, match="which"):
        r.plot(which=("estimates", "bode"))
    g = ph_lti.simulate("gradient", t_final=0.2, n_points=51)
    with pytest.raises(ValueError, match="Delta"):
        g.plot(which=("delta",))
    import matplotlib.pyplot as plt

    plt.close("all")
