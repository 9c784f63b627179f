"""One vocabulary: time first, then state, input, parameters (as python-control's ``updfcn(t, x, u, params)``).

A control law is given as ``law=fn`` with ``fn(t, x, theta)`` or positionally in the paper's form
``beta(x, theta, t)`` (Proposition 3); both run the same loop, bit for bit, on both engines. Inputs
are called ``controller(t, x, theta)``, the plant's field ``plant.dynamics(t, x, u_p, theta)``; a
call in the old order is a clear ``TypeError``, never a number computed with swapped arguments.
"""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

import powerbalance as pb
from powerbalance.compiled.controller import controller_key
from powerbalance.examples import circuit, integral


# the laws are top-level functions so that numba compiles them (engine="fast"); they depend on t, so an
# argument passed in the wrong place would change the run
@njit(cache=False)
def beta_t(x, theta, t):
    """The circuit's eq. (beta2) plus a small time-varying term, in the paper's order ``(x, theta, t)``."""
    return circuit.beta(x, theta, t) + 0.05 * np.sin(3.0 * t)


@njit(cache=False)
def law_t(t, x, theta):
    """The same law in the time-first order ``(t, x, theta)`` (compiled)."""
    return beta_t(x, theta, t)


def law_plain(t, x, theta):
    """The same law as a plain Python function (numba compiles it for engine="fast")."""
    return circuit.beta(x, theta, t) + 0.05 * np.sin(3.0 * t)


def _run(ctrl, engine, estimator="gd"):
    reg, est, _, _, _ = circuit.EXAMPLE.build(estimator)
    return pb.simulate(circuit.plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=2.0,
                       sources=circuit.EXAMPLE.sources, n_points=41, engine=engine, stall=None)


def _same(a, b):
    assert a.success and b.success
    for key in ("t", "x", "theta_hat", "u", "theta_used"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


@pytest.mark.parametrize("engine", ["scipy", "fast"])
def test_law_and_beta_forms_give_bit_identical_runs(engine):
    ref = _run(pb.CertaintyEquivalentController(beta_t, m=1), engine)
    assert ref.settings["engine"] == engine
    _same(_run(pb.CertaintyEquivalentController(law=law_t, m=1), engine), ref)
    _same(_run(pb.CertaintyEquivalentController(law=law_plain, m=1), engine), ref)
    # the time-varying term is seen (the law is not called with t in another slot)
    u_const = _run(pb.CertaintyEquivalentController(circuit.beta, m=1), engine).u
    assert np.abs(ref.u - u_const).max() > 1e-3


def test_law_form_with_recover_matches_beta_form():
    """The gradient scheme estimates ``Theta = C(theta)``; ``recover`` maps it back for either form."""
    kw = dict(m=1, recover=circuit.recover)
    _same(_run(pb.CertaintyEquivalentController(law=law_plain, **kw), "scipy", "gradient"),
          _run(pb.CertaintyEquivalentController(beta_t, **kw), "scipy", "gradient"))


def test_one_attribute_names_the_form_and_the_cache_key_holds_it():
    def sym(a, b, c):                       # the same function object in both forms is two different laws
        return np.zeros(1)

    by_beta, by_law = pb.CertaintyEquivalentController(sym, m=1), pb.CertaintyEquivalentController(law=sym, m=1)
    assert (by_beta.form, by_beta.beta, by_beta.law, by_beta.function) == ("beta", sym, None, sym)
    assert (by_law.form, by_law.beta, by_law.law, by_law.function) == ("law", None, sym, sym)
    assert "beta" in controller_key(by_beta) and "law" in controller_key(by_law)
    assert controller_key(by_beta) != controller_key(by_law)


def test_controllers_and_inputs_are_called_time_first():
    x, th = np.array([3.0, 4.0]), circuit.THETA
    ce = pb.CertaintyEquivalentController(circuit.beta, m=1)
    np.testing.assert_array_equal(ce(0.7, x, th), circuit.beta(x, th, 0.7))
    np.testing.assert_array_equal(pb.CertaintyEquivalentController(law=law_t, m=1)(0.7, x, th), beta_t(x, th, 0.7))
    np.testing.assert_array_equal(ce(np.float64(0.7), x, th), ce(np.array(0.7), x, th))   # 0-d time is a scalar
    ol = pb.OpenLoop(np.cos)
    np.testing.assert_array_equal(ol(0.3, x, th), [np.cos(0.3)])
    dc = integral.controller("pi")
    xi, xc = np.array([1.0]), np.array([0.5])
    np.testing.assert_array_equal(dc(0.2, xi, integral.THETA, xc=xc), integral.h_c(0.2, xi, xc, integral.THETA))


@pytest.mark.parametrize("call, where", [
    (lambda: pb.CertaintyEquivalentController(circuit.beta, m=1)(np.ones(2), circuit.THETA, 0.0),
     r"controller\(t, x, theta\)"),
    (lambda: pb.CertaintyEquivalentController(law=law_t, m=1)(np.ones(2), circuit.THETA, 0.0),
     r"controller\(t, x, theta\)"),
    (lambda: pb.OpenLoop(np.cos)(np.ones(2), circuit.THETA, 0.0), r"open_loop\(t, x, theta\)"),
    (lambda: integral.controller("pi")(np.ones(1), integral.THETA, 0.0, xc=[0.0]),
     r"dynamic_controller\(t, x, theta, xc=\.\.\.\)"),
    (lambda: circuit.plant.dynamics(np.ones(2), np.ones(2), circuit.THETA), r"plant\.dynamics\(t, x, u_p, theta\)"),
])
def test_a_call_in_the_old_order_is_a_clear_type_error(call, where):
    with pytest.raises(TypeError, match=r"t: expected the time \(a real scalar\) first, as in " + where
                       + r"; got an array of shape \(\d,\) -- the order changed from \("):
        call()


@pytest.mark.parametrize("kwargs, said", [
    (dict(beta=circuit.beta, law=law_t), "both"), (dict(), "neither")])
def test_both_or_neither_form_is_a_type_error(kwargs, said):
    with pytest.raises(TypeError, match=r"beta / law: expected exactly one: law=fn with fn\(t, x, theta\).*"
                       r"beta\(x, theta, t\).*got " + said):
        pb.CertaintyEquivalentController(m=1, **kwargs)


def test_plant_dynamics_is_f_plus_g_u_time_first():
    rng = np.random.default_rng(3)
    for _ in range(4):
        t, x, th, up = float(rng.uniform(0, 5)), rng.uniform(0.1, 3, 2), rng.uniform(0.5, 2, 2), rng.standard_normal(2)
        np.testing.assert_array_equal(circuit.plant.dynamics(t, x, up, th),
                                      np.asarray(circuit.f(x, th)) + np.asarray(circuit.g(x, th)) @ up)
        np.testing.assert_array_equal(circuit.plant.output(t, x, up, th), circuit.h(x, th))
        # time invariant: t is accepted first and unused
        np.testing.assert_array_equal(circuit.plant.dynamics(t, x, up, th), circuit.plant.dynamics(0.0, x, up, th))


class _OldOrderPlant(pb.Plant):
    """A plant whose ``dynamics`` override keeps the old argument order ``(x, u_p, theta)``."""

    def dynamics(self, x, u_p, theta):
        return np.asarray(self.f(x, theta)) + np.asarray(self.g(x, theta)) @ u_p


def test_a_plant_dynamics_override_in_the_old_order_fails_naming_the_new_one():
    plant = _OldOrderPlant(circuit.f, circuit.g, h=circuit.h, n=2, m=1, n_p=2, q=2, theta=circuit.THETA)
    x, up = np.array([0.5, 1.0]), np.array([1.0, 15.0])
    np.testing.assert_array_equal(plant.dynamics(x, up, circuit.THETA),       # its own calls still work
                                  circuit.plant.dynamics(0.0, x, up, circuit.THETA))
    reg, est, ctrl, _, _ = circuit.EXAMPLE.build("gd")
    with pytest.raises(pb.loop.UserFunctionError,
                       match=r"plant\.dynamics raised TypeError: .*dynamics\(\) takes 4 positional arguments but 5 "
                             r"were given -- the order changed from \(x, u_p, theta\) to "
                             r"plant\.dynamics\(t, x, u_p, theta\), time first"):
        pb.simulate(plant, reg, est, ctrl, theta=circuit.THETA, x0=np.zeros(2), t_final=0.1,
                    sources=circuit.EXAMPLE.sources, engine="scipy", stall=None)
    # a time-first override is left as it is
    def dynamics(self, t, x, u_p, theta):
        return x

    assert vars(type("NewOrder", (pb.Plant,), {"dynamics": dynamics}))["dynamics"] is dynamics
