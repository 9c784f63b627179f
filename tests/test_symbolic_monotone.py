"""Assumption A4: search of T and P, interval certificate, sampled bound, counterexamples."""

import numpy as np
import pytest
import sympy as sp

import powerbalance as pb

t1, t2 = sp.symbols("theta1 theta2", positive=True)
m, l, R = sp.symbols("m ell R", positive=True)


def _pair_check(res, G, n=400, seed=1):
    """(a-b)^T P (W(a)-W(b)) >= rho |a-b|^2 at random pairs of the box: the certificate is not violated."""
    rng = np.random.default_rng(seed)
    lo, hi = res.box[:, 0], res.box[:, 1]
    worst = np.inf
    for _ in range(n):
        a, b = lo + (hi - lo) * rng.random(lo.size), lo + (hi - lo) * rng.random(lo.size)
        val = (a - b) @ res.P @ (res.T @ (G(a) - G(b)))
        worst = min(worst, val / ((a - b) @ (a - b)))
    return worst


def test_circuit_G_paper_choice_is_found_and_global():
    res = pb.check_monotone([t1, t1 ** 2, t2], {t1: (0.1, 3.0), t2: (0.1, 3.0)})
    assert res.ok and res.certified and res.method == "interval" and res.global_certificate
    np.testing.assert_array_equal(res.T, [[1, 0, 0], [0, 0, 1]])       # the paper's T
    assert res.rho == pytest.approx(1.0, rel=1e-9)                       # P = I, rho = 1


def test_nonlinear_G_needs_a_combination_T():
    """G = (m ell, m ell^2, R): no row selection is monotone on the box, pinv(dG(c)) is, with a proof."""
    G = [m * l, m * l ** 2, R]
    box = {m: (0.5, 1.5), l: (0.4, 0.6), R: (0.5, 5.0)}
    res = pb.check_monotone(G, box)
    assert res.ok and res.certified and not res.global_certificate
    assert res.details["label"].startswith("T = pinv")
    fn = sp.lambdify([m, l, R], G, "numpy")
    worst = _pair_check(res, lambda v: np.array(fn(*v), dtype=float))
    assert worst >= res.rho * (1 - 1e-9) and res.rho > 0.1
    sel = pb.check_monotone(G, box, T=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], P=np.eye(3))
    assert not sel.ok and sel.counterexample[2] <= 0


def test_payload_G_with_lyapunov_P():
    mp, r = sp.symbols("m_p r", positive=True)
    G = [mp, mp * r, mp * r ** 2]
    res = pb.check_monotone(G, {mp: (0.2, 2.0), r: (0.05, 0.5)}, T=[[1, 0, 0], [0, 1, 0]])
    assert res.ok and res.certified and "Lyapunov" in res.details["label"]
    fn = sp.lambdify([mp, r], G, "numpy")
    assert _pair_check(res, lambda v: np.array(fn(*v), dtype=float)) >= res.rho * (1 - 1e-9)
    with_I = pb.check_monotone(G, {mp: (0.2, 2.0), r: (0.05, 0.5)}, T=[[1, 0, 0], [0, 1, 0]], P=np.eye(2))
    assert with_I.ok and with_I.rho < res.rho * 1.5


def test_callable_G_gives_sampled_bound():
    res = pb.check_monotone(lambda th: np.array([th[0], th[0] ** 2, th[1]]), [(0.1, 3.0), (0.1, 3.0)])
    assert res.ok and not res.certified and res.method == "sampled"
    assert res.rho == pytest.approx(1.0, abs=1e-6)


def test_transcendental_G_interval_and_failure():
    th = sp.Symbol("theta")
    ok = pb.check_monotone([th + sp.sin(th) / 2, sp.exp(th)], {th: (-2.0, 2.0)})
    exact = 1 + np.cos(2.0) / 2                                          # min of dW over the box
    assert ok.ok and ok.certified and 0.5 * exact <= ok.rho <= exact + 1e-12
    bad = pb.check_monotone([th + 2 * sp.sin(th)], {th: (-3.0, 3.0)})   # dW = 1 + 2 cos changes sign
    assert not bad.ok and bad.counterexample[2] <= 0


def test_model_method_uses_its_domain():
    from powerbalance.examples import circuit

    res = circuit.symbolic_model().check_monotone()
    assert res.ok and res.certified


@pytest.mark.parametrize("G, match", [
    (lambda a, b: [sp.gamma(a), b], r"G: uses gamma, outside the functions check_monotone evaluates"),
    (lambda a, b: [sp.besselj(0, a), b], r"G: uses besselj, outside"),
    (lambda a, b: [sp.Abs(a) + b, b], r"G: its Jacobian in a, b keeps Derivative\(.*declare the parameters real"),
])
def test_a_sympy_G_numpy_cannot_evaluate_is_named(G, match):
    """A function numpy has no counterpart for, or a Jacobian sympy leaves unevaluated, is a ValueError naming
    it (not a NameError or a printer error from inside lambdify)."""
    a, b = sp.symbols("a b")
    with pytest.raises(ValueError, match=match):
        pb.check_monotone(G(a, b), {a: (0.5, 3.0), b: (0.1, 2.0)})
