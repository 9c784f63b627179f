"""Sweeps of a model file (issue 12): a system not in the repository, through pb.sweep and the CLI; bad input.

The system: a body of mass ``m`` in a fluid with linear and cubic drag, ``m v' = u - b v - a v^3``,
storage ``m v^2 / 2``, dissipation ``b v^2 + a v^4``, supply ``u v``; ``G(theta) = (m, b, a) = theta``.
The controller (written in the sweep's configuration: model files hold no controller) tracks
``v* = 1 + 0.5 sin t`` with the estimate: ``u = b v + a v^3 + m (dv*/dt - 4 (v - v*))``.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

xr = pytest.importorskip("xarray")

import powerbalance as pb
from powerbalance.cli import main
from powerbalance.sweeps import STATUS_RAISED, SpecError, SweepSpec, load_sweep, sweep

DRAG = """\
name = "drag"
states = ["v"]
inputs = ["u"]
params = ["m", "b", "a"]
storage = "m*v**2/2"
dissipation = "b*v**2 + a*v**4"
supply = "u*v"
dynamics = ["(u - b*v - a*v**3)/m"]
[bounds]
m = [0.1, 10.0]
b = [0.0, 5.0]
a = [0.0, 5.0]
"""
CONTROLLER = "b*v + a*v**3 + m*(0.5*cos(t) - 4*(v - 1 - 0.5*sin(t)))"
TRUTH = {"m": 2.0, "b": 0.5, "a": 0.3}


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


@pytest.fixture
def drag(tmp_path):
    return write(tmp_path / "drag.toml", DRAG)


def base(model, **extra):
    spec = {"model": str(model), "estimator": "lsd", "t_final": 10.0, "engine": "scipy", "n_points": 201,
            "controller": CONTROLLER, "params": {"theta": dict(TRUTH)},
            "axes": {"theta0.m": [0.5, 1.5, 3.0], "theta0.b": {"grid": [0.1, 2.0, 3]}}}
    spec.update(extra)
    return spec


def test_model_file_sweep_converges_to_the_truth_with_named_coordinates(drag):
    ds = sweep(base(drag), progress=False)
    assert dict(ds.sizes) == {"theta0_m": 3, "theta0_b": 3}                 # the model's names, not 0, 1
    np.testing.assert_array_equal(ds["theta0_b"].values, [0.1, 1.05, 2.0])
    assert ds.attrs["n_runs"] == ds.attrs["n_done"] == ds.attrs["n_converged"] == 9 and ds.attrs["n_failed"] == 0
    assert float(ds["error"].max()) < 1e-5 and float(ds["t_tol"].max()) < 3.0
    for p in ("m", "b", "a"):                                               # signed final error by parameter name
        assert float(np.abs(ds[f"error_{p}"]).max()) < 1e-5
    # one point is the loop built by hand from the same model file
    model = pb.load_model(drag)
    import sympy as sp

    from powerbalance.symbolic.parse import parse_expression

    t = sp.Symbol("t", real=True)
    syms = {str(s): s for s in [*model.states, *model.params]} | {"t": t}
    beta = model.compile_controller([parse_expression(CONTROLLER, syms, key="beta")], t=t)
    est = pb.LSDEstimator(G=model.G_function(), T=np.eye(3), P=np.eye(3), f0=1e4, gamma=50.0,
                          theta0=[3.0, 1.05, model.theta_probe[2]])
    r = pb.simulate(model.plant(), model.pbep(10.0), est, pb.CertaintyEquivalentController(beta, m=1),
                    theta=list(TRUTH.values()), x0=[0.0], t_final=10.0, n_points=201, rtol=1e-7, atol=1e-10)
    got = ds.sel(theta0_m=3.0, theta0_b=1.05)
    assert float(got["error"]) == pytest.approx(np.max(np.abs(r.theta_hat[-1] - list(TRUTH.values()))), rel=1e-6,
                                                abs=1e-12)


def test_processes_and_a_pickled_run_function_give_the_same(drag):
    import pickle

    from powerbalance.sweeps.runs import make_runner

    spec = base(drag, axes={"theta0.m": [0.5, 3.0], "theta0.a": [0.1, 2.0]})
    local = sweep(spec, progress=False)
    xr.testing.assert_identical(sweep(spec, executor="processes", workers=2, progress=False).drop_vars("wall_s"),
                                local.drop_vars("wall_s"))
    s = SweepSpec.from_dict(spec)
    runner = pickle.loads(pickle.dumps(make_runner(s)))        # what dask sends: the path and digest, no compiled code
    assert runner(3, s.point(3))["error"] == float(local["error"].values.ravel()[3])


def test_true_parameters_x0_and_whole_vectors_as_axes(drag):
    spec = base(drag, params={"theta": [2.0, 0.5, 0.3]},
                axes={"theta.b": [0.2, 0.8], "x0": {"values": [[0.0], [2.0]]},
                      "theta0": {"values": [[1.0, 1.0, 1.0]]}})
    s = SweepSpec.from_dict(spec)
    assert [d for d, _ in s.layout.dims] == ["theta_b", "x0", "theta0"]
    assert set(s.layout.coords) >= {"theta_b", "x0_v", "theta0_m", "theta0_b", "theta0_a"}
    ds = sweep(s, progress=False)
    assert bool(ds["converged"].all()), ds["message"].values
    # the estimate converges to the true value of each point: b's final error is small at b = 0.2 and 0.8
    assert float(np.abs(ds["error_b"]).max()) < 1e-5


def test_open_loop_input_and_noise_axes(drag):
    spec = {"model": str(drag), "estimator": "lsd", "t_final": 6.0, "engine": "auto", "n_points": 121,
            "input": "1 + sin(t) + 0.5*sin(2.3*t)", "params": {"theta": dict(TRUTH), "theta0": [1.0, 1.0, 1.0]},
            "axes": {"theta0.a": [0.1, 1.0]}}
    clean = sweep(spec, progress=False)
    assert set(clean["engine"].values.ravel()) == {"scipy-LSODA"}           # open loop: scipy
    assert bool(clean["converged"].all()) and float(clean["error"].max()) < 1e-4
    noisy = sweep(dict(spec, axes={"snr_db": [40.0], "noise_seed": [1, 2]}), progress=False)
    assert (noisy["status"] >= 0).all() and float(noisy["error"].min()) > 1e-4      # noise moves the estimate
    e = noisy["error"].values.ravel()
    assert e[0] != e[1]                                                     # two seeds, two realisations


def test_cli_sweep_of_a_model_file_relative_to_the_config(tmp_path, capsys):
    write(tmp_path / "study" / "models" / "drag.toml", DRAG)
    cfg = write(tmp_path / "study" / "cfg.toml", f"""\
        model = "models/drag.toml"
        estimator = "gd"
        t_final = 10.0
        engine = "scipy"
        n_points = 201
        controller = ["{CONTROLLER}"]
        [params]
        theta = {{ m = 2.0, b = 0.5, a = 0.3 }}
        theta0 = {{ m = 1.9, b = 0.5, a = 0.3 }}
        gamma_g = 100.0
        [axes]
        theta.a = [0.2, 0.4]
        """)
    out = tmp_path / "o"
    assert main(["sweep", str(cfg), "--out", str(out), "--json", "--no-figures"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_runs"] == summary["n_done"] == 2 and summary["n_failed"] == 0
    ds = load_sweep(out)
    assert list(ds.sizes) == ["theta_a"] and list(ds["theta_a"].values) == [0.2, 0.4]
    assert ds.attrs["n_converged"] == 2, ds["error"].values
    bad = write(tmp_path / "study" / "bad.toml", 'model = "models/none.toml"\n[axes]\ntheta0.m = [1.0]\n')
    assert main(["sweep", str(bad)]) == 2
    assert "model: " in (err := capsys.readouterr().err) and "none.toml': no such file" in err


def test_the_key_follows_the_model_content_and_a_changed_file_fails_the_runs(drag, tmp_path):
    s1 = SweepSpec.from_dict(base(drag))
    copy = write(tmp_path / "elsewhere" / "drag.toml", DRAG)
    assert SweepSpec.from_dict(base(copy)).key == s1.key                    # same content, other place
    write(drag, DRAG.replace("[bounds]", "[bounds]\n"))                    # content changed (one newline)
    ds = sweep(s1, progress=False)                                          # built before the change
    assert (ds["status"] == STATUS_RAISED).all() and "changed since" in str(ds["message"].values[0, 0])
    assert SweepSpec.from_dict(base(drag)).key != s1.key


NO_DYNAMICS = DRAG.replace('dynamics = ["(u - b*v - a*v**3)/m"]\n', "")
SQUARED = DRAG.replace('storage = "m*v**2/2"', 'storage = "m**2*v**2/2"').replace("a*v**3)/m", "a*v**3)/m**2")


@pytest.mark.parametrize("change, match", [
    (lambda d, p: dict(d, model=str(p.parent / "nope.toml")), r"model: '.*nope\.toml': no such file"),
    (lambda d, p: dict(d, model=str(write(p.parent / "broken.toml", "states = [\n"))),
     r"model: .*broken\.toml: TOML syntax error"),
    (lambda d, p: dict(d, model=str(write(p.parent / "evil.toml", DRAG.replace('"u*v"', '"__import__(1)*v"')))),
     r"model: .*evil\.toml: supply: unknown function .__import__."),
    (lambda d, p: dict(d, model=str(write(p.parent / "nodyn.toml", NO_DYNAMICS))), r"has no dynamics"),
    (lambda d, p: dict(d, example="circuit"), r"give exactly one.*got example and model"),
    (lambda d, p: {k: v for k, v in d.items() if k != "model"}, r"give exactly one.*got none"),
    (lambda d, p: dict(d, axes={"theta0.zz": [1.0]}),
     r"axes: unknown parameter 'zz' in 'theta0.zz' for model 'drag' \(the model's parameters: m, b, a\)"),
    (lambda d, p: dict(d, axes={"theta": {"k": [1.0]}}), r"unknown parameter 'k' in 'theta.k'"),
    (lambda d, p: dict(d, params={"theta": dict(TRUTH), "x0": {"w": 1.0}}), r"params.x0: unknown state 'w'"),
    (lambda d, p: dict(d, axes={"gama": [1.0]}), r"axes: unknown axis 'gama' for model 'drag'"),
    (lambda d, p: dict(d, params={"theta": {"m": 2.0, "b": 0.5}}), r"params.theta: missing value\(s\) for 'a'"),
    (lambda d, p: dict(d, params={}), r"theta: missing true value\(s\) of 'm', 'b', 'a'"),
    (lambda d, p: dict(d, axes={"theta0": {"values": [[1.0, 2.0]]}}),
     r"axes.theta0: expected vectors of 3 components \(m, b, a\), got 2"),
    (lambda d, p: dict(d, axes={"theta0": [1.0, 2.0]}), r"axes.theta0: expected vectors of 3 components"),
    (lambda d, p: {k: v for k, v in d.items() if k != "controller"}, r"controller: missing: .*holds the plant"),
    (lambda d, p: dict(d, input="sin(t)"), r"controller / input: give one"),
    (lambda d, p: dict(d, controller="k*v"), r"controller: .*undeclared name 'k'"),
    (lambda d, p: dict(d, controller="v.__class__"), r"controller: .*attribute access is not allowed"),
    (lambda d, p: dict(d, controller=["v", "v"]), r"controller: expected 1 expression\(s\), one per input \(u\)"),
    (lambda d, p: {**{k: v for k, v in d.items() if k != "controller"}, "input": "v*t"},
     r"input: .*undeclared name 'v'"),
    (lambda d, p: {**{k: v for k, v in d.items() if k != "controller"}, "input": "sin(t)", "engine": "fast"},
     r"engine: 'fast' runs closed loops only"),
    (lambda d, p: dict(d, sources=[1.0]), r"sources: the model 'drag' has no sources"),
    (lambda d, p: dict(d, estimator="gradient"), r"estimator: a model run builds one of"),
    (lambda d, p: dict(d, axes={"estimator": ["gd", "ivlsd"]}), r"estimator: .* got 'ivlsd'"),
    (lambda d, p: dict(d, model=str(write(p.parent / "sq.toml", SQUARED))), r"T: the model's G\(theta\) has no entry"),
    (lambda d, p: dict(d, axes={"theta0": {"grid": [[1, 2, 2]] * 3}, "theta0.m": [1.0]}),
     r"'theta0' and theta0.m both set"),
    (lambda d, p: dict(d, params={"theta": dict(TRUTH), "theta0.m": 1.0}, axes={"theta0": [[1.0, 1.0, 1.0]]}),
     r"params: a component of 'theta0' is fixed while the axis 'theta0' varies"),
])
def test_bad_model_sweeps_are_named(drag, change, match):
    with pytest.raises(SpecError, match=match):
        SweepSpec.from_dict(change(base(drag), drag))


def test_a_model_without_a_default_T_runs_with_the_T_given(tmp_path):
    sq = write(tmp_path / "sq.toml", SQUARED)                  # G(theta) = (m^2, b, a): T = I, T G monotone for m > 0
    ds = sweep(base(sq, params={"theta": dict(TRUTH), "T": np.eye(3).tolist(), "P": np.eye(3).tolist()},
                    axes={"theta0.m": [1.0, 3.0]}), progress=False)
    assert ds.attrs["n_converged"] == 2 and float(ds["error"].max()) < 1e-5, ds["message"].values


def test_model_settings_are_refused_for_examples():
    with pytest.raises(SpecError, match=r"controller: a setting of a model file's sweep"):
        SweepSpec.from_dict({"example": "circuit", "controller": "u", "axes": {"theta0": [[1.0, 1.0]]}})


def test_a_partial_table_of_fixed_components_beside_component_axes(drag):
    """``[params.theta] m = 2.0, a = 0.3`` with the axis ``"theta.b"``: the table fixes those components (it used
    to be read as the whole vector and refused for the missing b)."""
    spec = base(drag, params={"theta": {"m": 2.0, "a": 0.3}}, axes={"theta.b": [0.2, 0.8], "theta0.m": [1.0]})
    s = SweepSpec.from_dict(spec)
    point = s.point(1)
    assert point["theta.m"] == 2.0 and point["theta.a"] == 0.3 and point["theta.b"] == 0.8
    with pytest.raises(SpecError, match=r"params.theta: missing value\(s\) for 'b'"):
        SweepSpec.from_dict(base(drag, params={"theta": {"m": 2.0, "a": 0.3}}))    # no axis for b: still refused
