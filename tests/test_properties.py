"""Property-based tests (hypothesis): no input may produce a NaN estimate or an unexplained exception.

Every call either returns finite numbers or raises ``TypeError`` / ``ValueError`` /
``FloatingPointError`` whose message starts with the name of the argument at fault;
a failed ``update`` leaves the estimator's state unchanged.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import powerbalance as pb
from powerbalance import _validation as V
from powerbalance.examples import circuit

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

SETTINGS = settings(max_examples=80, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
NAMED = re.compile(r"^[A-Za-z_][\w, ()\[\]]*: ")

T = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def G3(th):
    return np.array([th[0], th[0] ** 2, th[1]])


ESTIMATORS = {
    "gd": lambda: pb.GDEstimator(G=G3, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, theta_g0=np.zeros(3),
                                 theta0=np.ones(2)),
    "lsd": lambda: pb.LSDEstimator(G=G3, T=T, P=np.eye(2), f0=1e3, gamma=50.0, theta0=np.ones(2)),
    "drem": lambda: pb.DREMEstimator(G=G3, T=T, P=np.eye(2), a=1.0, gamma=50.0, theta0=np.ones(2)),
    "ngd": lambda: pb.NormalizedGDEstimator(G=G3, T=T, P=np.eye(2), gamma_g=100.0, gamma=50.0, mu=1e-2,
                                            theta_g0=np.zeros(3), theta0=np.ones(2)),
    "gradient": lambda: pb.GradientEstimator(gamma=1.0, theta0=np.zeros(3)),
}

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
wild_scalar = st.one_of(any_float, st.integers(-10 ** 30, 10 ** 30), st.complex_numbers(max_magnitude=1e10),
                        st.booleans(), st.text(max_size=4), st.none())
wild_array = st.one_of(
    hnp.arrays(np.float64, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4), elements=any_float),
    hnp.arrays(np.complex128, hnp.array_shapes(max_dims=2, max_side=3)),
    hnp.arrays(np.int64, hnp.array_shapes(max_dims=2, max_side=4)),
    hnp.arrays(np.bool_, hnp.array_shapes(max_dims=2, max_side=4)),
    st.lists(wild_scalar, max_size=4),
    st.lists(st.lists(any_float, max_size=3), max_size=3),
    wild_scalar,
)


def _named(exc, names):
    msg = str(exc)
    assert NAMED.match(msg), f"message does not start with an argument name: {msg!r}"
    head = msg.split(":", 1)[0]
    assert any(n in head for n in names), f"message blames {head!r}, expected one of {names}: {msg!r}"


@SETTINGS
@given(value=wild_array, size=st.one_of(st.none(), st.integers(0, 4)))
def test_as_vector_returns_finite_or_names_the_argument(value, size):
    try:
        out = V.as_vector("v", value, size)
    except (TypeError, ValueError) as exc:
        _named(exc, ["v"])
        return
    assert out.dtype == np.float64 and out.ndim == 1 and np.all(np.isfinite(out))
    if size is not None:
        assert out.shape == (size,)


@SETTINGS
@given(value=wild_array)
def test_positive_scalar_returns_positive_or_names_the_argument(value):
    try:
        out = V.positive_scalar("gamma", value)
    except (TypeError, ValueError) as exc:
        _named(exc, ["gamma"])
        return
    assert isinstance(out, float) and 0.0 < out < np.inf


shaped_omega = hnp.arrays(np.float64, st.sampled_from([(3,), (3, 1), (3, 2)]), elements=any_float)
shaped_y = st.one_of(any_float, hnp.arrays(np.float64, st.sampled_from([(1,), (2,)]), elements=any_float))


@SETTINGS
@given(kind=st.sampled_from(sorted(ESTIMATORS)), y=st.one_of(shaped_y, wild_array),
       omega=st.one_of(shaped_omega, shaped_omega, wild_array),
       dt=st.one_of(any_float, st.integers(-3, 3), st.text(max_size=3), st.booleans(), st.none()))
def test_update_never_emits_nan(kind, y, omega, dt):
    est = ESTIMATORS[kind]()
    before = est.state
    try:
        out = est.update(y, omega, dt)
    except (TypeError, ValueError, FloatingPointError) as exc:
        _named(exc, ["y", "omega", "dt", "update", "G", "projection"])
        assert np.array_equal(est.state, before)
        return
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(est.state))


signal = st.floats(-1e3, 1e3, allow_nan=False)


@SETTINGS
@given(kind=st.sampled_from(sorted(ESTIMATORS)),
       steps=st.lists(st.tuples(st.lists(signal, min_size=3, max_size=3), st.floats(1e-6, 10.0)), min_size=1,
                      max_size=25))
def test_long_runs_on_bounded_signals_stay_finite(kind, steps):
    est = ESTIMATORS[kind]()
    th = np.array([1.5, 0.7])
    for om, dt in steps:
        om = np.asarray(om)
        y = float(om @ G3(th)) if kind != "gradient" else float(om @ np.array([1.5, 2.25, 0.7]))
        try:
            est.update(y, om, dt)
        except FloatingPointError as exc:     # a named refusal, state kept
            _named(exc, ["update"])
        assert np.all(np.isfinite(est.state))


@SETTINGS
@given(N=st.integers(0, 30), nx=st.integers(0, 4), nu=st.integers(0, 4),
       t_kind=st.sampled_from(["ok", "decreasing", "nan", "short"]),
       x_val=st.sampled_from([1.0, np.nan, np.inf, 1e200, 1j]))
def test_from_data_returns_finite_or_names_the_input(N, nx, nu, t_kind, x_val):
    reg = circuit.pbep(10.0)
    t = np.linspace(0.0, 1.0, N)
    if t_kind == "decreasing":
        t = t[::-1]
    elif t_kind == "nan" and N:
        t = t.copy()
        t[N // 2] = np.nan
    elif t_kind == "short":
        t = t[: max(N - 1, 0)]
    x = np.full((N, nx), x_val) if x_val != 1j else np.full((N, nx), 1.0) * 1j
    u_p = np.ones((N, nu))
    try:
        Y, Om = reg.from_data(t, x, u_p)
    except (TypeError, ValueError) as exc:
        _named(exc, ["t", "x", "u_p", "y_p"])
        return
    assert np.all(np.isfinite(Y)) and np.all(np.isfinite(Om))
