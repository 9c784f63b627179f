"""IV-LS+D as an estimator of the paper's examples (``simulate("ivlsd")``, the noisy ``"default"``) and of the
robustness study (``powerbalance.robustness``)."""

import dataclasses
import warnings

import numpy as np
import pytest

from powerbalance import robustness as rb
from powerbalance.diagnostics import StalledEstimatorWarning
from powerbalance.estimators import IVLSDEstimator, LSDEstimator
from powerbalance.examples import _common, circuit, ph_lti
from powerbalance.noise import BandLimitedNoise

MODULES = {"circuit": circuit, "ph": ph_lti}
RMS = {"circuit": np.array([20.23, 13.50]), "ph": np.array([0.0948, 0.0822])}  # of the noise-free G+D runs


def _noise(name, snr_db, t_final, seed=1):
    return BandLimitedNoise(RMS[name] / 10 ** (snr_db / 20), t_final=t_final, rate=50.0, seed=seed)


@pytest.mark.parametrize("name", ["circuit", "ph"])
def test_build_ivlsd(name):
    mod = MODULES[name]
    ex = mod.EXAMPLE
    assert "ivlsd" in _common.ESTIMATORS
    reg, est, ctrl, truth, settings = ex.build("ivlsd")
    assert isinstance(est, IVLSDEstimator)
    np.testing.assert_array_equal(truth, ex.theta)
    np.testing.assert_array_equal(est.x0, ex.x0)
    np.testing.assert_array_equal(est.theta_hat, ex.lsd["theta0"])
    assert est.regression is reg and est.controller is ctrl and reg.p == est.p
    assert reg.filter.order == (2 if name == "circuit" else 1)      # circuit: F2' = 25/(p+5)^2, ph: F1
    assert settings["estimator"] == "ivlsd" and "estimator_requested" not in settings
    # the settings are the example's LS+D settings plus IVLSD_EXTRA (one source of truth for the benchmark)
    assert set(ex.settings_of("ivlsd")) == set(ex.lsd) | set(mod.IVLSD_EXTRA)
    assert settings["tau_m"] == mod.IVLSD_EXTRA["tau_m"] and settings["f0"] == dict(ex.lsd, **mod.IVLSD_EXTRA)["f0"]
    # x0 (the auxiliary model's start), theta0, lam and gains are passed through
    x0 = ex.x0 + 0.5
    reg2, est2, *_ = ex.build("ivlsd", x0=x0, theta0=2 * ex.lsd["theta0"], lam=20.0, tau_m=0.5)
    np.testing.assert_array_equal(est2.x0, x0)
    np.testing.assert_array_equal(est2.theta_hat, 2 * ex.lsd["theta0"])
    assert est2.tau_m == 0.5 and reg2.filter.order == 1 and reg2 is not reg


def test_benchmark_reads_the_examples_settings():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import bench_online_noise as bench
    finally:
        sys.path.pop(0)
    for name, mod in MODULES.items():
        assert bench.FILTERS[bench.IVLSD_FILTER[name]] == mod.EXAMPLE.filter_of("ivlsd")
        assert bench.ivlsd_settings(name).keys() == mod.EXAMPLE.settings_of("ivlsd").keys()
    assert bench.IVLSD_FILTER == {"circuit": "F2_5", "ph": "F1"}


def test_default_resolves_by_measurement_noise():
    for mod in MODULES.values():
        ex = mod.EXAMPLE
        assert ex.resolve("default") == ex.default_estimator == "lsd"
        assert ex.resolve("default", noisy=True) == "ivlsd"
        assert ex.resolve("lsd", noisy=True) == "lsd"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        clean = ph_lti.simulate("default", t_final=2.0, n_points=101)
        noisy = ph_lti.simulate("default", t_final=2.0, n_points=101, measurement_noise=_noise("ph", 40, 2.0),
                                rtol=1e-6, atol=1e-8)
    assert clean.settings["estimator"] == "lsd" and clean.settings["estimator_requested"] == "default"
    assert noisy.settings["estimator"] == "ivlsd" and noisy.settings["estimator_requested"] == "default"
    assert noisy.status == 0 and abs(noisy.theta_hat[-1, 0] - ph_lti.THETA_TRUE) < 0.1
    # an example without IV-LS+D settings keeps its default under noise and refuses "ivlsd"
    bare = dataclasses.replace(ph_lti.EXAMPLE, ivlsd=None, ivlsd_lam=None)
    assert bare.resolve("default", noisy=True) == "lsd"
    assert isinstance(bare.build("default", noisy=True)[1], LSDEstimator)
    with pytest.raises(ValueError, match="'ivlsd' is not available"):
        bare.build("ivlsd")


@pytest.mark.slow   # ~23 s; the default run keeps the studies' other tests
def test_noisy_circuit_ivlsd_beats_lsd():
    """5 s at 40 dB: LS+D's estimate of theta2 is off by ~10x (errors in variables), IV-LS+D's by < 5 %."""
    noise = _noise("circuit", 40, 5.0, seed=2)
    errors = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StalledEstimatorWarning)
        for name in ("default", "lsd"):
            r = circuit.simulate(name, t_final=5.0, measurement_noise=noise, rtol=1e-5, atol=1e-7, n_points=101,
                                 x_bound=1e4)
            assert r.status == 0
            errors[r.settings["estimator"]] = np.abs(r.theta_hat[-1] - circuit.THETA).sum()
    assert errors["ivlsd"] < 0.1 and errors["ivlsd"] < errors["lsd"] / 10, errors


def test_fast_engine_and_bad_names_are_refused():
    with pytest.raises(ValueError, match="engine"):
        circuit.simulate("ivlsd", engine="fast")
    with pytest.raises(ValueError, match="engine"):
        ph_lti.simulate("ivlsd", engine="fast", t_final=1.0)
    with pytest.raises(ValueError, match="engine.*default"):
        circuit.simulate("default", engine="fast", measurement_noise=_noise("circuit", 40, 1.0), t_final=1.0)
    with pytest.raises(ValueError, match="engine"):
        circuit.simulate("ivlsd", engine="numba")
    for bad in ("iv-lsd", "IVLSD", "", None):
        with pytest.raises(ValueError, match="estimator"):
            circuit.simulate(bad)
        with pytest.raises(ValueError, match="estimator"):
            ph_lti.EXAMPLE.build(bad)
    with pytest.raises(TypeError, match="unexpected"):
        ph_lti.EXAMPLE.build("ivlsd", no_such_gain=1.0)


def test_robustness_knows_ivlsd(tmp_path, monkeypatch):
    assert "ivlsd" in rb.ESTIMATOR_NAMES and rb.LABELS["ivlsd"] == "IV-LS+D"
    assert "ivlsd" not in rb.StudyConfig().estimators          # the default study is unchanged
    cfg = rb.StudyConfig(n=2, t_final=5.0, estimators=("ivlsd",), engines=("fast", "scipy"))
    # circuit: the fast engine is skipped, LSODA runs it
    r = rb.run_start(circuit, "ivlsd", dict(x0=np.array([45.0, 30.0]), at=(45.0, 30.0)), cfg, rtol=1e-7,
                     atol=1e-10)
    assert r["engine"].startswith("scipy") and r["status"] == 0 and np.isfinite(r["t1"])
    # a grid with a file of finished runs: a re-run reads them back (inf restored) instead of recomputing
    runs_file = tmp_path / "ph_x0_runs.json"
    first = rb.convergence_study("ph", "x0", cfg, runs_file=runs_file)
    assert first["summary"]["ivlsd"]["n"] == 4 and runs_file.exists()
    monkeypatch.setattr(rb, "run_start", lambda *a, **k: pytest.fail("recomputed a stored run"))
    again = rb.convergence_study("ph", "x0", cfg, runs_file=runs_file)
    assert again["summary"] == first["summary"]


def test_noise_study_runs_ivlsd_on_its_own_filter(tmp_path):
    cfg = rb.StudyConfig(estimators=("ivlsd", "lsd"), snr_db=(40.0,), seeds=(1, 2), noise_t_final=3.0,
                         extra={"filters": ("F1 = 10/(p+10)",)})
    assert list(rb.filters_of(circuit, "ivlsd", cfg)) == ["F2' = 25/(p+5)^2"]
    assert list(rb.filters_of(circuit, "lsd", cfg)) == ["F1 = 10/(p+10)"]
    assert list(rb.filters_of(circuit, "lsd", rb.StudyConfig())) == list(rb.FILTERS)
    rows_file = tmp_path / "ph_rows.json"
    study = rb.noise_study("ph", cfg, rows_file=rows_file)
    assert [(r["filter"], r["estimator"]) for r in study["rows"]] == [("F1 = 10/(p+10)", "ivlsd"),
                                                                      ("F1 = 10/(p+10)", "lsd")]
    assert study["filters"] == ["F1 = 10/(p+10)"]
    for row in study["rows"]:
        assert row["failed"] == 0 and row["median_abs_error"] < 0.05
    assert rb.noise_study("ph", cfg, rows_file=rows_file)["rows"] == study["rows"]   # read back
    assert "IV-LS+D" in rb.markdown(dict(example="ph", grids={}, noise=study))
