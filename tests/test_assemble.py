"""One assembly of a run's result for every solver (:mod:`powerbalance.results`): the outputs cut at the first
non-finite sample, the desired-state series ``x_star`` and the signal names, the same on the scipy and the
compiled engine."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from numba import njit

import powerbalance as pb
from powerbalance.examples import circuit
from powerbalance.results import STATUS_NONFINITE, cut_at_nonfinite, x_star_series


# -- cut_at_nonfinite ---------------------------------------------------------------------------------------------
def _signals(N=6):
    return dict(x=np.ones((N, 2)), u=np.ones((N, 1)), omega=np.ones((N, 3, 2)), delta=np.ones(N),
                t=np.linspace(0.0, 1.0, N))


def test_finite_signals_are_returned_as_they_are():
    sig = _signals()
    cut, first = cut_at_nonfinite(sig, unchecked=("t",))
    assert cut is sig and first is None
    empty = {key: arr[:0] for key, arr in sig.items()}
    assert cut_at_nonfinite(empty)[1] is None


@pytest.mark.parametrize("key, index, value", [
    ("x", (3, 1), np.nan), ("u", (2, 0), np.inf), ("omega", (4, 2, 1), -np.inf), ("delta", (1,), np.nan)])
def test_every_signal_is_cut_before_the_first_nonfinite_row(key, index, value):
    sig = _signals()
    sig[key][index] = value
    cut, first = cut_at_nonfinite(sig, unchecked=("t",))
    assert first == (key, index[0])
    for name, arr in cut.items():
        np.testing.assert_array_equal(arr, sig[name][:index[0]], err_msg=name)


def test_the_earliest_row_wins_and_on_a_tie_the_first_signal():
    sig = _signals()
    sig["omega"][4, 0, 0] = np.nan
    sig["delta"][2] = np.nan
    sig["u"][2, 0] = np.nan
    assert cut_at_nonfinite(sig)[1] == ("u", 2)


def test_unchecked_arrays_are_cut_but_not_checked():
    sig = _signals()
    sig["t"][1] = np.nan
    assert cut_at_nonfinite(sig, unchecked=("t",))[1] is None
    sig["x"][3, 0] = np.nan
    cut, first = cut_at_nonfinite(sig, unchecked=("t",))
    assert first == ("x", 3) and cut["t"].shape == (3,)


def test_overflowing_or_opposite_infinite_values_raise_no_warning():
    """The one-sum shortcut must not warn (the suite turns RuntimeWarning into an error)."""
    sig = _signals()
    sig["x"][:] = 1e308                       # finite values whose sum overflows: nothing is cut
    assert cut_at_nonfinite(sig)[1] is None
    sig["x"][2] = [np.inf, -np.inf]           # inf - inf in the sum
    assert cut_at_nonfinite(sig)[1] == ("x", 2)


# -- x_star_series ------------------------------------------------------------------------------------------------
def test_x_star_series_of_a_set_point_a_trajectory_and_none():
    t = np.linspace(0.0, 1.0, 5)
    point = pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=[1.0, 2.0])
    xs = x_star_series(point, t, 2)
    np.testing.assert_array_equal(xs, np.tile([1.0, 2.0], (5, 1)))
    xs[0, 0] = 7.0                            # its own array, not a view of the controller's set point
    np.testing.assert_array_equal(point.x_star(0.0), [1.0, 2.0])
    path = pb.CertaintyEquivalentController(circuit.beta, m=1, x_star=lambda s: np.array([s, 2.0 * s]))
    np.testing.assert_array_equal(x_star_series(path, t, 2), np.column_stack([t, 2.0 * t]))
    assert x_star_series(path, t[:0], 2).shape == (0, 2)
    assert x_star_series(pb.CertaintyEquivalentController(circuit.beta, m=1), t, 2) is None


# -- both engines: the same result around the same run -----------------------------------------------------------
@njit
def beta_nan_after(x, theta, t):
    """The circuit's law, NaN after t = 0.305 (between two output times)."""
    u = circuit.beta(x, theta, t)
    if t > 0.305:
        u[0] = np.nan
    return u


def _x_star(t):
    return np.array([circuit.X_STAR[0] + np.sin(t), circuit.X_STAR[1]])


@pytest.fixture(scope="module")
def stopped_runs():
    """The circuit's G+D loop on both engines, stopped by a non-finite control after t = 0.305; named signals."""
    plant = pb.Plant(circuit.f, circuit.g, h=circuit.h, n=2, m=1, n_p=2, q=2, theta=circuit.THETA,
                     state_names=["i_L", "v_C"], param_names=["L", "R"], port_names=["u", "E"])
    reg, est, _, _, _ = circuit.EXAMPLE.build("gd")
    ctrl = pb.CertaintyEquivalentController(beta_nan_after, m=1, x_star=_x_star)
    kw = dict(theta=circuit.THETA, x0=np.zeros(2), t_final=1.0, sources=circuit.EXAMPLE.sources, n_points=101,
              stall=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pb.StalledEstimatorWarning)
        return {engine: pb.simulate(plant, reg, est, ctrl, engine=engine, **kw) for engine in ("scipy", "fast")}


def test_both_engines_cut_a_nonfinite_stop_alike(stopped_runs):
    scipy, fast = stopped_runs["scipy"], stopped_runs["fast"]
    assert fast.engine == "fast" and scipy.engine.startswith("scipy")
    for res in (scipy, fast):
        assert res.status == STATUS_NONFINITE and res.nonfinite["signal"] == "u (controller output)"
        assert res.t[-1] == pytest.approx(0.30) and res.t.size == 31
    np.testing.assert_array_equal(fast.t, scipy.t)
    for name in ("x", "u", "theta_hat", "theta_used", "delta", "y", "omega", "x_star"):
        a, b = getattr(fast, name), getattr(scipy, name)
        assert a.shape == b.shape and a.shape[0] == fast.t.size, name
        assert np.all(np.isfinite(a)), name
    np.testing.assert_allclose(fast.x, scipy.x, rtol=0, atol=1e-5)
    assert fast.xc is None and scipy.xc is None


def test_both_engines_give_the_same_x_star_series_and_names(stopped_runs):
    scipy, fast = stopped_runs["scipy"], stopped_runs["fast"]
    expected = np.array([_x_star(t) for t in fast.t])
    np.testing.assert_array_equal(fast.x_star, expected)
    np.testing.assert_array_equal(scipy.x_star, expected)
    assert fast.settings["names"] == scipy.settings["names"]
    assert fast.settings["names"]["x"] == ["i_L", "v_C"]
