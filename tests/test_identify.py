"""identify(): analytic references, the rigs' accuracy, interval coverage, names, bad input."""

import json

import numpy as np
import pandas as pd
import pytest
import sympy as sp

import powerbalance as pb
from powerbalance.examples import rigs
from powerbalance.identification import IdentificationError, LogError, identify
from powerbalance.identification.methods import instrumental_G, least_squares_G, regression_from_log
from powerbalance.identification.problem import Problem

SHORT = dict(t_final=20.0, rate=500.0)


def _truth(name, index):
    return np.array([rigs.rig(name).theta[k] for k in index])


def _relerr(res, name):
    tru = _truth(name, res.theta.index)
    return np.abs(res.theta.to_numpy() - tru) / tru


@pytest.mark.parametrize("name", sorted(rigs.RIGS))
def test_noise_free_log_gives_the_parameters(name):
    res = identify(rigs.rig(name).model(), rigs.make_log(name, **SHORT))
    assert res.method["name"] == "ls" and "noise-free" in res.method["why"]
    assert np.max(_relerr(res, name)) < 1e-8
    oe = identify(rigs.rig(name).model(), rigs.make_log(name, **SHORT), method="oe")
    assert np.max(_relerr(oe, name)) < 1e-5


def test_vectorised_regression_equals_the_per_sample_filters():
    """Two routes to (Y, Omega): the identify path (vectorised regressors + filter bank) and PBEP.from_data."""
    model = rigs.rig("pendulum").model()
    df = rigs.make_log("pendulum", snr_db=30, seed=3, t_final=5.0, rate=200.0)
    prob = Problem(model, filter=pb.LTIFilter([36.0], [1.0, 12.0, 36.0]))
    x, u = df[["phi", "w"]].to_numpy(), df[["u"]].to_numpy()
    Y, Om = regression_from_log(prob, df["t"].to_numpy(), x, u, np.zeros((len(df), 0)))
    Y2, Om2 = model.pbep(pb.LTIFilter([36.0], [1.0, 12.0, 36.0])).from_data(df["t"].to_numpy(), x, u)
    np.testing.assert_allclose(Y, Y2[:, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Om, Om2[:, :, 0], rtol=1e-10, atol=1e-12)


def test_ls_and_iv_closed_forms():
    """Errors in variables: LS tends to G / (1 + s^2) (white regressors, noise s), IV with clean instruments to G."""
    rng = np.random.default_rng(0)
    N, G, s = 20000, np.array([2.0, -1.0, 0.5]), 0.5
    Om_true = rng.standard_normal((N, 3))
    Y = Om_true @ G
    Om = Om_true + s * rng.standard_normal((N, 3))
    ls = least_squares_G(Y, Om)
    np.testing.assert_allclose(ls.G, np.linalg.solve(Om.T @ Om, Om.T @ Y), rtol=1e-10)
    np.testing.assert_allclose(ls.G, G / (1 + s**2), atol=0.03)
    iv = instrumental_G(Y, Om, Om_true)
    np.testing.assert_allclose(iv.G, np.linalg.solve(Om_true.T @ Om, Om_true.T @ Y), rtol=1e-10)
    np.testing.assert_allclose(iv.G, G, atol=0.03)
    assert np.all(np.linalg.eigvalsh(iv.cov) > 0)


def test_40db_within_half_a_percent_and_names_flow_through():
    name = "friction"
    res = identify(rigs.rig(name).model(), rigs.make_log(name, snr_db=40, seed=2, **SHORT))
    assert np.max(_relerr(res, name)) < 5e-3
    params = ["J", "k", "c", "fc"]
    assert list(res.theta.index) == params
    assert list(res.ci().index) == params and list(res.ci().columns) == ["lower", "upper"]
    assert list(res.cov.index) == params and list(res.cov.columns) == params
    assert list(res.summary().index) == params
    assert list(res.x0.index) == ["q", "w"]
    d = json.loads(res.to_json())
    assert list(d["theta"]) == params and list(d["ci95"]) == params
    assert d["method"]["name"] == "oe" and len(d["method"]["steps"]) >= 3
    assert set(res.residuals.columns) == {"regression", "q", "w"}
    snr = 20 * np.log10(res.fit["q"].std() / res.noise["q"])
    assert 35 < snr < 45


def test_interval_coverage_monte_carlo():
    """95 % intervals from output error cover the truth in most of 8 seeds x 4 parameters (seeded, 30 dB)."""
    name = "duffing"
    hits = []
    for seed in range(8):
        res = identify(rigs.rig(name).model(), rigs.make_log(name, snr_db=30, seed=100 + seed, t_final=20.0,
                                                            rate=250.0))
        ci = res.ci()
        tru = _truth(name, res.theta.index)
        hits.extend(((ci["lower"] <= tru) & (tru <= ci["upper"])).tolist())
    assert np.mean(hits) >= 0.8


def test_output_error_beats_least_squares_at_20db():
    name = "friction"
    df = rigs.make_log(name, snr_db=20, seed=5, **SHORT)
    ls = identify(rigs.rig(name).model(), df, method="ls")
    oe = identify(rigs.rig(name).model(), df)
    assert np.max(_relerr(oe, name)) < 0.5 * np.max(_relerr(ls, name))
    assert any("biased" in n for n in ls.notes)


def test_irregular_stamps_and_renamed_columns():
    name = "duffing"
    df = rigs.make_log(name, jitter=0.3, seed=1, **SHORT).rename(columns={"q": "pos", "v": "vel", "u": "force"})
    res = identify(rigs.rig(name).model(), df, columns={"pos": "q", "vel": "v", "force": "u"}, method="oe")
    assert np.max(_relerr(res, name)) < 1e-5
    assert any("irregular" in n for n in res.notes)


def test_core_power_balance_with_names():
    model = rigs.rig("duffing").model()
    res = identify(model.power_balance(), rigs.make_log("duffing", **SHORT),
                   names={"params": ["m", "k", "k3", "c"], "states": ["q", "v"], "ports": ["u"]})
    assert res.method["name"] == "ls"
    assert np.max(_relerr(res, "duffing")) < 1e-8


def test_csv_and_parquet_paths(tmp_path):
    df = rigs.make_log("pendulum", t_final=10.0, rate=200.0)
    df.to_csv(tmp_path / "log.csv", index=False)
    df.to_parquet(tmp_path / "log.parquet", index=False)
    model = rigs.rig("pendulum").model()
    a = identify(model, tmp_path / "log.csv", method="ls")
    b = identify(model, str(tmp_path / "log.parquet"), method="ls")
    np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9)


@pytest.fixture(scope="module")
def small_log():
    return rigs.make_log("duffing", t_final=4.0, rate=100.0)


def _with(df, fn):
    df = df.copy()
    fn(df)
    return df


def _set(df, col, row, value):
    df[col] = df[col].astype(object) if isinstance(value, str) else df[col]
    df.loc[row, col] = value


BAD_LOGS = [
    (lambda d: d.drop(columns=["v"]), LogError, r"missing column\(s\) \['v'\]"),
    (lambda d: _with(d, lambda x: _set(x, "q", 7, np.nan)), LogError, r"column 'q' .*row 7"),
    (lambda d: _with(d, lambda x: _set(x, "u", 3, np.inf)), LogError, r"column 'u' .*row 3"),
    (lambda d: _with(d, lambda x: _set(x, "v", 5, "oops")), LogError, r"column 'v' is not numeric.*row 5"),
    (lambda d: _with(d, lambda x: _set(x, "t", 10, d["t"][9])), LogError, r"duplicated time stamp .* row 10"),
    (lambda d: _with(d, lambda x: _set(x, "t", 10, d["t"][8])), LogError, r"decreases at row 10"),
    (lambda d: d.drop(index=range(50, 200)).reset_index(drop=True), LogError, r"gap\(s\) .*gaps='keep'"),
    (lambda d: d.iloc[:5], LogError, r"at least 20 samples, got 5"),
    (lambda d: d.assign(u=d["u"] * (1 + 1j)), LogError, r"column 'u'"),
    (lambda d: pd.concat([d, d[["q"]]], axis=1), LogError, r"\['q'\] appear more than once"),
]


@pytest.mark.parametrize("make, exc, match", BAD_LOGS)
def test_bad_logs(small_log, make, exc, match):
    with pytest.raises(exc, match=match):
        identify(rigs.rig("duffing").model(), make(small_log), method="ls")


BAD_CALLS = [
    (dict(method="magic"), ValueError, r"method: expected one of"),
    (dict(speed=3), TypeError, r"speed"),
    (dict(columns={"nope": "q"}), LogError, r"columns: \['nope'\] not in the data"),
    (dict(bounds={"mass": (0, 1)}), ValueError, r"bounds: 'mass' is not a parameter"),
    (dict(bounds={"m": (2, 1)}), ValueError, r"bounds\['m'\]: expected lo < hi"),
    (dict(iv_iterations=0), ValueError, r"iv_iterations"),
    (dict(gaps="fill"), ValueError, r"gaps: expected"),
]


@pytest.mark.parametrize("kw, exc, match", BAD_CALLS)
def test_bad_calls(small_log, kw, exc, match):
    with pytest.raises(exc, match=match):
        identify(rigs.rig("duffing").model(), small_log, **kw)


def test_bad_data_argument_and_files(tmp_path):
    model = rigs.rig("duffing").model()
    with pytest.raises(TypeError, match="data: expected a pandas DataFrame or a path"):
        identify(model, np.zeros((10, 4)))
    with pytest.raises(FileNotFoundError, match="no such file"):
        identify(model, tmp_path / "missing.csv")
    (tmp_path / "log.xlsx").write_text("x")
    with pytest.raises(LogError, match=r"expected a .csv or .parquet file"):
        identify(model, tmp_path / "log.xlsx")
    with pytest.raises(ValueError, match="level: expected a probability"):
        identify(model, rigs.make_log("duffing", t_final=4.0, rate=100.0), method="ls").ci(1.5)


def test_parameters_the_data_cannot_separate_are_named():
    """Only the product a*b enters: an error names a and b instead of returning tight intervals."""
    q, v, u = sp.symbols("q v u", real=True)
    a, b, c = sp.symbols("a b c", positive=True)
    m, k = a * b, (a * b) ** 2
    model = pb.DissipativeModel(states=[q, v], controls=[u], params=[a, b, c],
                                storage=m * v**2 / 2 + k * q**2 / 2, dissipation=c * v**2, supply=u * v,
                                dynamics=[v, (u - c * v - k * q) / m], name="product")
    df = rigs.make_log("duffing", t_final=10.0, rate=200.0)
    with pytest.raises(IdentificationError, match=r"cannot separate parameter\(s\) \['a', 'b'\]"):
        identify(model, df.rename(columns={}), method="ls")


def test_model_without_dynamics_refuses_simulation_methods(small_log):
    q, v, u = sp.symbols("q v u", real=True)
    m, k, k3, c = sp.symbols("m k k3 c", positive=True)
    model = pb.DissipativeModel(states=[q, v], controls=[u], params=[m, k, k3, c],
                                storage=m * v**2 / 2 + k * q**2 / 2 + k3 * q**4 / 4, dissipation=c * v**2,
                                supply=u * v, name="no dynamics")
    res = identify(model, small_log)
    assert res.method["name"] == "ls"
    assert any("not checked" in n for n in res.notes)
    with pytest.raises(IdentificationError, match="has no dynamics"):
        identify(model, small_log, method="oe")


def test_identify_stays_callable_after_importing_the_subpackage():
    import powerbalance.identification.core  # noqa: F401

    assert callable(pb.identify) and pb.identify is pb.identification.identify


def test_input_hold_zoh_for_a_digital_rig():
    """A DAC holds the input: input_hold="zoh" fits it; the default (a smooth input) leaves a bias."""
    from scipy.integrate import solve_ivp

    r = rigs.rig("duffing")
    m, k, k3, c = (r.theta[s] for s in ("m", "k", "k3", "c"))
    rate, T = 100.0, 20.0
    t = np.arange(0.0, T + 0.5 / rate, 1.0 / rate)
    u = pb.multisine(T, band=(0.05, 2.0), amplitude=6.0).sample(t)[:, 0]

    def rhs(tt, x):
        uk = u[min(int(tt * rate + 1e-9), len(u) - 1)]
        return [x[1], (uk - c * x[1] - k * x[0] - k3 * x[0] ** 3) / m]

    x, x0 = [np.array(r.x0, float)], np.array(r.x0, float)
    for j in range(len(t) - 1):     # exact zero-order hold: one integration per held interval
        x0 = solve_ivp(rhs, (t[j], t[j + 1]), x0, method="DOP853", rtol=1e-12, atol=1e-13).y[:, -1]
        x.append(x0)
    x = np.array(x)
    x = x + 1e-3 * x.std(axis=0) * np.random.default_rng(0).standard_normal(x.shape)
    df = pd.DataFrame({"t": t, "q": x[:, 0], "v": x[:, 1], "u": u})
    zoh = identify(r.model(), df, input_hold="zoh")
    with pytest.warns(pb.ModelMismatchWarning):       # a smooth input assumed: residuals 6-8x the noise
        foh = identify(r.model(), df)
    assert zoh.method["input_hold"] == "zoh"
    assert max(zoh.method["residual_to_noise"].values()) < 1.5
    assert np.max(_relerr(zoh, "duffing")) < 2e-3
    assert np.max(_relerr(zoh, "duffing")) < 0.2 * np.max(_relerr(foh, "duffing"))
    with pytest.raises(ValueError, match="input_hold: expected one of"):
        identify(r.model(), df, input_hold="spline")


@pytest.mark.parametrize("spoil", ["time in ms", "a state's sign flipped"])
def test_a_model_that_does_not_explain_the_data_is_flagged(spoil):
    """Wrong units or a flipped sign give a confident wrong estimate; the output-error residual, far above the
    noise the log's fourth differences show, says so (a note, a ModelMismatchWarning, the ratios in method)."""
    name = "friction"
    df = rigs.make_log(name, snr_db=40, seed=2, **SHORT)
    with pytest.warns() as record:                      # the right model on its own log: no mismatch
        good = identify(rigs.rig(name).model(), df)
        import warnings
        warnings.warn("sentinel", UserWarning)
    assert not any(issubclass(w.category, pb.ModelMismatchWarning) for w in record)
    assert max(good.method["residual_to_noise"].values()) < 1.3
    bad = df.copy()
    if spoil == "time in ms":
        bad["t"] = bad["t"] * 1e3
    else:
        bad["w"] = -bad["w"]
    if spoil == "time in ms":     # this log then separates nothing: the error says why
        with pytest.warns(pb.ModelMismatchWarning), pytest.raises(
                IdentificationError, match="cannot separate .* But first: the model does not explain the data"):
            identify(rigs.rig(name).model(), bad)
        return
    with pytest.warns(pb.ModelMismatchWarning, match="does not explain the data") as record:
        res = identify(rigs.rig(name).model(), bad)
    assert all(w.filename == __file__ for w in record if issubclass(w.category, pb.ModelMismatchWarning))
    assert any("does not explain the data" in n for n in res.notes)
    assert max(res.method["residual_to_noise"].values()) > 10
    assert list(res.method["residual_to_noise"]) == ["q", "w"]


def test_a_parameter_outside_the_power_balance_is_named():
    """A DC motor's torque constant K cancels in its power balance (a gyrator): named, before any A3 error."""
    i, w, V = sp.symbols("i w V", real=True)
    R, K, J = sp.symbols("R K J", positive=True)
    L, b = 0.005, 1e-4
    with pytest.warns(UserWarning, match="do not enter the power balance"):
        model = pb.DissipativeModel(states=[i, w], controls=[V], params=[R, K, J],
                                    storage=L * i**2 / 2 + J * w**2 / 2, dissipation=R * i**2 + b * w**2,
                                    supply=V * i, dynamics=[(V - R * i - K * w) / L, (K * i - b * w) / J],
                                    name="dc motor")
    t = np.linspace(0.0, 1.0, 201)
    df = pd.DataFrame({"t": t, "i": np.sin(t), "w": np.cos(t), "V": np.ones_like(t)})
    with pytest.raises(IdentificationError, match=r"parameter\(s\) \['K'\] do not enter the power balance"):
        identify(model, df)


def test_a_european_csv_and_a_reversed_renaming(tmp_path):
    """A ';'-separated CSV with decimal commas reads as the comma CSV (a note says so); a renaming given the other
    way round is refused with the hint."""
    df = rigs.make_log("pendulum", t_final=5.0, rate=200.0)
    df.to_csv(tmp_path / "log.csv", index=False)
    df.to_csv(tmp_path / "eu.csv", index=False, sep=";", decimal=",")
    model = rigs.rig("pendulum").model()
    ref = identify(model, tmp_path / "log.csv", method="ls")
    eu = identify(model, tmp_path / "eu.csv", method="ls")
    np.testing.assert_allclose(eu.theta.to_numpy(), ref.theta.to_numpy(), rtol=1e-9)
    assert any("not separated by commas" in n and "decimal commas" in n for n in eu.notes)
    renamed = df.rename(columns={"phi": "angle"})
    with pytest.raises(LogError, match=r"the renaming looks reversed: .* \(angle=phi\)"):
        identify(model, renamed, columns={"phi": "angle"}, method="ls")


def test_save_wants_a_directory(tmp_path):
    res = identify(rigs.rig("pendulum").model(), rigs.make_log("pendulum", t_final=5.0, rate=200.0), method="ls")
    with pytest.raises(ValueError, match=r"out_dir: expected a directory .* got the file name"):
        res.save(tmp_path / "id.json")
    assert not (tmp_path / "id.json").exists()
    paths = res.save(tmp_path / "out")
    assert sorted(paths) == ["json", "png", "svg"] and json.loads((tmp_path / "out" / "identification.json").read_text())
