"""``from_data`` evaluates the user's maps on whole columns when they broadcast, and loops when they do not."""

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.examples import circuit


def _data(N=400, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, N))
    x = np.column_stack([1.0 + np.sin(3 * t), 2.0 + np.cos(2 * t)]) + 1e-3 * rng.standard_normal((N, 2))
    u_p = np.column_stack([np.sin(5 * t), np.full(N, 15.0)])
    return t, x, u_p


def _loop(reg, t, x, u_p, y_p=None):
    """The row-by-row path (what from_data did before), for the reference."""
    original = reg.inputs_many
    reg.inputs_many = lambda *a: None
    try:
        return reg.from_data(t, x, u_p, y_p)
    finally:
        reg.inputs_many = original


def test_circuit_numba_maps_broadcast_and_match_the_loop():
    reg = circuit.pbep(10.0)
    t, x, u_p = _data()
    y_p = np.column_stack([np.zeros(len(t)), x[:, 0]])
    assert reg.inputs_many(x, u_p, y_p) is not None
    Y, Om = reg.from_data(t, x, u_p, y_p)
    Y0, Om0 = _loop(reg, t, x, u_p, y_p)
    np.testing.assert_allclose(Y, Y0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(Om, Om0, rtol=1e-13, atol=1e-13)


def _pb(phi_d, b_d=None):
    return pb.PowerBalance(q=2, n=2, n_p=1, phi_S=lambda x: np.array([0.5 * x[0] ** 2]), G_S=lambda th: th[:1],
                           phi_d=phi_d, G_d=lambda th: th[1:], b_d=b_d,
                           phi_s=None, b_s=lambda x, u, y: u[0] * x[1])


@pytest.mark.parametrize("label,phi_d,broadcasts", [
    ("numpy expression", lambda x: np.array([x[1] ** 2]), True),
    ("scalar result", lambda x: x[1] ** 2 * np.tanh(x[0]), True),
    ("float() of an entry", lambda x: np.array([float(x[1]) ** 2]), False),
    ("branch on a value", lambda x: np.array([x[1] ** 2 if x[0] > 0 else 0.0]), False),
    ("reduction over the state", lambda x: np.array([np.sum(x ** 2)]), False),
    ("math module", lambda x: np.array([__import__("math").exp(x[1])]), False),
])
def test_maps_that_do_not_broadcast_fall_back_to_the_loop(label, phi_d, broadcasts):
    reg = pb.PBEP(_pb(phi_d), 10.0)
    t, x, u_p = _data(300)
    u_p = u_p[:, :1]
    assert (reg.inputs_many(x, u_p, np.zeros_like(u_p)) is not None) == broadcasts
    Y, Om = reg.from_data(t, x, u_p)
    Y0, Om0 = _loop(reg, t, x, u_p)
    np.testing.assert_allclose(Y, Y0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(Om, Om0, rtol=1e-13, atol=1e-13)


def test_a_map_wrong_only_on_columns_is_caught_by_the_row_check():
    calls = {"n": 0}

    def sneaky(x):          # broadcasts, but its column result differs from its row result
        calls["n"] += 1
        x = np.asarray(x)
        return np.array([x[1] ** 2]) if x.ndim == 1 else np.array([x[1] ** 2 + 1.0])

    reg = pb.PBEP(_pb(sneaky), 10.0)
    t, x, u_p = _data(200)
    assert reg.inputs_many(x, u_p[:, :1], np.zeros((200, 1))) is None


def test_from_data_60k_rows_is_fast():
    import time

    reg = circuit.pbep(10.0)
    N = 60_000
    t = np.linspace(0.0, 60.0, N)
    x = np.column_stack([1 + np.sin(t), 2 + np.cos(t)])
    u_p = np.column_stack([np.sin(3 * t), np.full(N, 15.0)])
    y_p = np.column_stack([np.zeros(N), x[:, 0]])
    reg.from_data(t[:50], x[:50], u_p[:50], y_p[:50])
    best = min(_timed(lambda: reg.from_data(t, x, u_p, y_p)) for _ in range(3))
    assert best < 0.25, best      # measured ~9 ms; the row loop took ~0.7 s


def _timed(fn):
    import time

    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0
