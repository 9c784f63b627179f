"""The paper's reported outcomes (§5.2) and our §5.1 settings, and the integrator against a tight reference."""

import numpy as np
import pytest

from powerbalance import StalledEstimatorWarning
from powerbalance.examples import circuit, ph_lti

PAPER_THETA_HAT_GRADIENT = np.array([1.00, 0.17, 0.25])


@pytest.fixture(scope="module")
def circ_gd():
    return circuit.simulate("gd")


@pytest.fixture(scope="module")
def circ_grad():
    with pytest.warns(StalledEstimatorWarning):   # the paper's failing scheme is flagged
        return circuit.simulate("gradient")


def test_circuit_gd_converges_and_regulates(circ_gd):
    r = circ_gd
    assert r.success
    np.testing.assert_allclose(r.theta_hat[-1], circuit.THETA, atol=1e-6)
    assert r.x[-1, 1] == pytest.approx(circuit.KAPPA, abs=0.01)
    assert r.x[-1, 0] == pytest.approx(circuit.X_STAR[0], abs=0.02)
    assert np.all((r.delta >= 0) & (r.delta <= 1 + 1e-12))
    assert np.all(np.isfinite(r.theta_hat))


def test_circuit_gradient_reproduces_paper_numbers(circ_grad):
    r = circ_grad
    assert r.success
    np.testing.assert_allclose(r.theta_hat[-1], PAPER_THETA_HAT_GRADIENT, atol=0.02)
    np.testing.assert_allclose(r.theta_true, [1.0, 1.0, 1.5])
    assert r.x[-1, 1] < 5.0  # x2 misses the set point 15
    assert abs(r.theta_used[-1, 1] - circuit.THETA2) > 1.0


def test_ph_gd_converges_gradient_stalls():
    gd = ph_lti.simulate("gd")
    with pytest.warns(StalledEstimatorWarning, match="stalled"):
        gr = ph_lti.simulate("gradient")
    assert abs(gd.theta_hat[-1, 0] - ph_lti.THETA_TRUE) < 1e-6
    assert abs(gr.theta_used[-1, 0] - ph_lti.THETA_TRUE) > 0.1
    assert gd.theta_hat[:, 0].min() > 1.0 and gr.theta_used[:, 0].min() > 1.0  # beta stays defined
    assert np.linalg.norm(gd.x[-1]) < 1e-6


def test_default_integrator_matches_tight_reference(circ_gd):
    """LSODA at rtol 1e-9 (default) against Radau at rtol 1e-11 on the stiff closed loop."""
    ref = circuit.simulate("gd", method="Radau", rtol=1e-11, atol=1e-12, t_final=20.0)
    assert ref.success
    assert np.abs(circ_gd.theta_hat - ref.theta_hat).max() < 1e-6
    assert np.abs(circ_gd.x - ref.x).max() < 1e-3


def test_result_to_pandas(circ_gd):
    df = circ_gd.to_pandas()
    assert list(df.columns[:2]) == ["x1", "x2"]
    assert {"theta_hat1", "theta_hat2", "delta", "omega1", "y1", "u1"} <= set(df.columns)
    assert df.index.name == "t" and len(df) == circ_gd.t.size


def test_example_builds_its_immutable_parts_once_per_filter():
    from powerbalance.examples import circuit

    ex = circuit.EXAMPLE
    reg_a, est_a, ctrl_a, _, _ = ex.build("gd")
    reg_b, est_b, ctrl_b, _, _ = ex.build("gd", lam=10.0)
    reg_c, _, _, _, _ = ex.build("gd", lam=20.0)
    assert reg_a is reg_b and ctrl_a is ctrl_b          # the default lam is 10
    assert est_a is not est_b                           # estimators carry state: always new
    assert reg_c is not reg_a and reg_c.filter.order == 1
    num_den = ([10.0], [1.0, 10.0])
    assert ex.build("gd", lam=num_den)[0] is not ex.build("gd", lam=num_den)[0]   # filter objects: not cached
    lre_a = ex.build("gradient")[0]
    assert lre_a is ex.build("gradient")[0] and lre_a is not reg_a
