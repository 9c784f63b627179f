"""Malformed symbolic models are rejected with a message naming the culprit."""

import numpy as np
import pytest
import sympy as sp

import powerbalance as pb
from powerbalance.symbolic import (AssumptionA6Error, DissipativeModel, DissipativityWarning, ModelDefinitionError,
                                   MonotonicityError, PowerBalanceError, SeparationError, euler_lagrange,
                                   port_hamiltonian)

x1, x2, u, E, k = sp.symbols("x1 x2 u E k")
t1, t2 = sp.symbols("theta1 theta2", positive=True)

GOOD = dict(states=[x1, x2], controls=[u], sources=[E], params=[t1, t2],
            storage=(t1 * x1 ** 2 + t1 ** 2 * x2 ** 2) / 2, dissipation=t2 * x2 ** 2, supply=E * x1,
            dynamics=[(-x2 * u + E) / t1, (-t2 * x2 + x1 * u) / t1 ** 2], outputs=[0, x1])


def model(**kw):
    args = dict(GOOD)
    args.update(kw)
    return DissipativeModel(**args)


CASES = [
    ("undeclared symbol", lambda: model(dissipation=k * t2 * x2 ** 2), ModelDefinitionError,
     r"dissipation: symbol\(s\) \['k'\] are neither states, controls, sources, outputs nor parameters"),
    ("non-separable term", lambda: model(dissipation=t2 * x2 ** 2 + sp.exp(t1 * x1) * x2 ** 2, verify=False),
     SeparationError, r"d: the term .*exp\(theta1\*x1\).* is not separable.*mixes parameters \['theta1'\] and "
                      r"signals \['x1'\]"),
    ("parameter left in phi by the given G", lambda: model(G={"d": [t1]}), SeparationError,
     r"G: in d, the parameter function theta2 .*would have to contain the parameter\(s\) \['theta2'\]"),
    ("G entry with a state", lambda: model(G={"d": [t2 * x1]}), ModelDefinitionError,
     r"G_d: entry theta2\*x1 contains \['x1'\], which are not parameters"),
    ("unused G entry", lambda: model(G=[t1, t1 ** 2, t2, t1 * t2]), SeparationError,
     r"G: entry \[theta1\*theta2\] not used by any term"),
    ("dynamics of wrong length", lambda: model(dynamics=[0]), ModelDefinitionError,
     r"dynamics: expected 2 expression\(s\), one per state \[x1, x2\], got 1"),
    ("outputs of wrong length", lambda: model(outputs=[x1]), ModelDefinitionError,
     r"outputs: expected 2 expression\(s\), one per port u_p = \[u, E\], got 1"),
    ("power balance fails (wrong sign of d)", lambda: model(dissipation=-t2 * x2 ** 2), PowerBalanceError,
     r"dS/dt \+ d - s = -2\*theta2\*x2\*\*2"),
    ("storage depends on a control", lambda: model(storage=t1 * x1 ** 2 / 2 + u * x2), ModelDefinitionError,
     r"storage: depends on \['u'\], but S\(x, theta\) of A2"),
    ("dissipation depends on a source", lambda: model(dissipation=t2 * x2 ** 2 * E), ModelDefinitionError,
     r"dissipation: depends on \['E'\]"),
    ("dynamics not input affine", lambda: model(dynamics=[(-x2 * u ** 2 + E) / t1, 0]), ModelDefinitionError,
     r"dynamics\[0\]: .* is not input affine .* nonlinear in u"),
    ("symbol with two roles", lambda: model(params=[t1, t2, x1]), ModelDefinitionError,
     r"params: symbol x1 is also listed in states"),
    ("expression instead of symbol", lambda: model(states=[x1, x2 + 1]), TypeError,
     r"states: expected sympy Symbols, got x2 \+ 1"),
    ("unknown keyword", lambda: model(stroage=0), TypeError, r"DissipativeModel: unexpected keyword argument\(s\): stroage"),
    ("promote a non-source", lambda: model().promote_sources(u), ModelDefinitionError,
     r"promote_sources: u is not a source of this model"),
    ("no parameter in the balance", lambda: model(storage=(x1 ** 2 + x2 ** 2) / 2, dissipation=x2 ** 2,
                                                  verify=False), SeparationError,
     r"no term of the power balance depends on the parameters"),
    ("J not skew-symmetric", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [1, 0]], R=sp.zeros(2, 2),
                                                      H=(x1 ** 2 + x2 ** 2) / 2, g=[[t1], [0]], controls=[u],
                                                      params=[t1]),
     ModelDefinitionError, r"J: expected a skew-symmetric matrix"),
    ("M not symmetric", lambda: euler_lagrange(q=[x1, x2], M=[[t1, 1], [0, t1]], V=0, params=[t1]),
     ModelDefinitionError, r"M: expected a symmetric matrix"),
    ("bad monotone box", lambda: pb.check_monotone([t1], {t1: (2.0, 1.0)}), ValueError,
     r"box: expected finite intervals with lo < hi"),
]


@pytest.mark.parametrize("label, build, exc, match", CASES, ids=[c[0] for c in CASES])
def test_bad_symbolic_input(label, build, exc, match):
    with pytest.raises(exc, match=match):
        build()


def test_A6_failure_says_why():
    """An arm whose inertia depends on theta: f = M^-1 r has 1/det M, which mixes q and theta."""
    q_, qd_ = sp.symbols("q q_dot")
    arm = euler_lagrange(q=[q_, x2], qdot=[qd_, x1], M=[[t1 + t2 * sp.cos(x2), t2], [t2, t2]], V=0, params=[t1, t2],
                         domain={t1: (3.0, 4.0), t2: (0.5, 1.0)})
    with pytest.raises(AssumptionA6Error, match=r"assumption A6 .* fails.*not separable.*mixes parameters"):
        arm.standard_lre(10.0)


def test_storage_negative_on_sample_warns():
    with pytest.warns(DissipativityWarning, match=r"storage S = .* is negative on the sample, e.g. .* at \{"):
        DissipativeModel(states=[x1], controls=[u], params=[t1], storage=t1 * x1 ** 2 / 2 - 1, supply=u * x1,
                         verify=False)


def test_G_failing_A4_gives_counterexample():
    th = sp.Symbol("theta")
    res = pb.check_monotone([th ** 3 - th], {th: (-1.0, 1.0)})
    assert not res.ok and res.counterexample is not None
    a, b, val = res.counterexample
    W = lambda v: res.T @ np.array([v[0] ** 3 - v[0]])
    assert val <= 0 and (a - b) @ res.P @ (W(a) - W(b)) == pytest.approx(val)
    with pytest.raises(MonotonicityError, match=r"A4 fails: .* counterexample a = \[.*\], b = \[.*\]"):
        res.require()
    m = DissipativeModel(states=[x1], controls=[u], params=[th], storage=x1 ** 2 / 2,
                         dissipation=(th ** 3 - th + 2) * x1 ** 2, supply=u * x1, domain={th: (-1.0, 1.0)},
                         verify=False)
    assert not m.check_monotone().ok
