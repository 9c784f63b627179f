"""No user text is ever executed: a static scan of the package and a canary at every symbolic entry point."""

from __future__ import annotations

import ast
import os
import pathlib

import numpy as np
import pytest
import sympy as sp

import powerbalance as pb
from powerbalance.symbolic import (DissipativeModel, check_monotone, compile_function, euler_lagrange,
                                   port_hamiltonian)

PACKAGE = pathlib.Path(pb.__file__).parent

#: Calls that evaluate text, and the only places allowed to make them (with why).
BUILTINS = {"eval", "exec", "compile", "__import__"}
SYMPY = {"sympify", "parse_expr", "S", "simplify_logic", "lambdastr"}
ALLOWED = {
    # generated source printed from sympy expressions or by the compiled engine (never user text)
    ("symbolic/codegen.py", "exec"), ("symbolic/codegen.py", "compile"), ("compiled/codegen.py", "exec"), ("compiled/codegen.py", "compile"),
    # the user's own Python function, rewritten by AST (a function object, not a string)
    ("_into.py", "exec"), ("_into.py", "compile"),
    # sympify(strict=True) on a value that is already a real number (text refused before)
    ("symbolic/values.py", "sympify"),
}


def _calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and (f.id in BUILTINS or f.id in SYMPY):
                yield f.id, node.lineno
            elif isinstance(f, ast.Attribute) and f.attr in SYMPY:
                yield f.attr, node.lineno


def test_package_scan_no_text_evaluation():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for name, line in _calls(ast.parse(path.read_text(), filename=str(path))):
            if (rel, name) not in ALLOWED:
                found.append(f"{rel}:{line}: {name}(...)")
    assert not found, "calls that may evaluate text:\n" + "\n".join(found)


def test_scan_would_catch_a_call(tmp_path):
    bad = ast.parse("import sympy as sp\nsp.sympify(user_text)\nfoo = eval(s)\n")
    assert sorted(n for n, _ in _calls(bad)) == ["eval", "sympify"]


def test_allowed_sympify_is_strict():
    src = (PACKAGE / "symbolic" / "values.py").read_text()
    calls = [n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.Call)
             and getattr(n.func, "attr", None) == "sympify"]
    assert calls and all(any(k.arg == "strict" and k.value.value is True for k in c.keywords) for c in calls)


MARK = "PB_CANARY_EXECUTED"
PAYLOAD = f"__import__('os').environ.__setitem__('{MARK}', '1')"

x1, x2, u, k, c = sp.symbols("x1 x2 u k c")
q, qd, tau, m = sp.symbols("q q_dot tau m")


def _dm(**over):
    kw = dict(states=[x1, x2], controls=[u], params=[k, c], storage=k * x1 ** 2 / 2 + x2 ** 2 / 2,
              dissipation=c * x2 ** 2, supply=x2 * u, dynamics=[x2, -k * x1 - c * x2 + u], verify=False, numba=False)
    kw.update(over)
    return DissipativeModel(**kw)


CASES = [
    ("storage", lambda: _dm(storage=PAYLOAD), "storage"),
    ("dissipation", lambda: _dm(dissipation=PAYLOAD), "dissipation"),
    ("supply", lambda: _dm(supply=PAYLOAD), "supply"),
    ("dynamics entry", lambda: _dm(dynamics=[x2, PAYLOAD]), r"dynamics\[1\]"),
    ("outputs entry", lambda: _dm(outputs=[PAYLOAD]), r"outputs\[0\]"),
    ("constants value", lambda: _dm(constants={sp.Symbol("g0"): PAYLOAD}), r"constants\[g0\]"),
    ("mass_matrix entry", lambda: _dm(mass_matrix=[[1, 0], [0, PAYLOAD]]), r"mass_matrix\[1\]\[1\]"),
    ("mass_matrix as text", lambda: _dm(mass_matrix=PAYLOAD), "mass_matrix"),
    ("G entry", lambda: _dm(G=[PAYLOAD]), "G"),
    ("states as text", lambda: _dm(states=PAYLOAD), "states"),
    ("ph H", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [-1, 0]], R=[[0, 0], [0, c]], H=PAYLOAD,
                                      g=[[0], [1]], controls=[u], params=[c]), "H"),
    ("ph J entry", lambda: port_hamiltonian(states=[x1, x2], J=[[0, PAYLOAD], [-1, 0]], R=[[0, 0], [0, c]],
                                            H=(x1 ** 2 + x2 ** 2) / 2, g=[[0], [1]], controls=[u], params=[c]),
     r"J\[0\]\[1\]"),
    ("ph R as text", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [-1, 0]], R=PAYLOAD,
                                              H=(x1 ** 2 + x2 ** 2) / 2, g=[[0], [1]], controls=[u], params=[c]), "R"),
    ("ph g entry", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [-1, 0]], R=[[0, 0], [0, c]],
                                            H=(x1 ** 2 + x2 ** 2) / 2, g=[[0], [PAYLOAD]], controls=[u],
                                            params=[c]), r"g\[1\]\[0\]"),
    ("ph constants", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [-1, 0]], R=[[0, 0], [0, c]],
                                              H=(x1 ** 2 + x2 ** 2) / 2, g=[[0], [1]], controls=[u], params=[c],
                                              constants={sp.Symbol("g0"): PAYLOAD}), r"constants\[g0\]"),
    ("ph controls as text", lambda: port_hamiltonian(states=[x1, x2], J=[[0, 1], [-1, 0]], R=[[0, 0], [0, c]],
                                                     H=(x1 ** 2 + x2 ** 2) / 2, g=[[0], [1]], controls=[PAYLOAD],
                                                     params=[c]), "controls"),
    ("el V", lambda: euler_lagrange(q=[q], M=[[m]], V=PAYLOAD, params=[m]), "V"),
    ("el M entry", lambda: euler_lagrange(q=[q], M=[[PAYLOAD]], V=q ** 2, params=[m]), r"M\[0\]\[0\]"),
    ("el D entry", lambda: euler_lagrange(q=[q], M=[[m]], V=q ** 2, D=[[PAYLOAD]], params=[m]), r"D\[0\]\[0\]"),
    ("el B entry", lambda: euler_lagrange(q=[q], M=[[m]], V=q ** 2, B=[[PAYLOAD]], params=[m]), r"B\[0\]\[0\]"),
    ("el q as text", lambda: euler_lagrange(q=[PAYLOAD], M=[[m]], V=0, params=[m]), "q"),
    ("el constants", lambda: euler_lagrange(q=[q], M=[[m]], V=q ** 2, params=[m],
                                            constants={sp.Symbol("g0"): PAYLOAD}), r"constants\[g0\]"),
    ("compile_function", lambda: compile_function("f", [PAYLOAD], [("x", [x1])], shape=(1,), numba=False),
     "expression"),
    ("check_monotone G", lambda: check_monotone([PAYLOAD], {k: (0.1, 1.0)}), "G"),
    ("parse_expression", lambda: pb.parse_expression(PAYLOAD, {"x": x1}, key="storage"), "storage"),
]


@pytest.mark.parametrize("label,build,match", CASES, ids=[c[0] for c in CASES])
def test_text_is_refused_not_run(label, build, match):
    os.environ.pop(MARK, None)
    with pytest.raises((TypeError, ValueError), match=match):
        build()
    assert MARK not in os.environ, f"{label}: the payload was executed"


def test_computed_torque_reference_text_refused():
    model = euler_lagrange(q=[q], M=[[m]], V=q ** 2 / 2, params=[m], numba=False)
    t = sp.Symbol("t")
    os.environ.pop(MARK, None)
    with pytest.raises(TypeError, match=r"q_d\[0\].*string"):
        model.computed_torque([PAYLOAD], t, [[1]], [[1]])
    with pytest.raises(TypeError, match=r"Kp\[0\]\[0\]"):
        model.computed_torque([sp.sin(t)], t, [[PAYLOAD]], [[1]])
    assert MARK not in os.environ


@pytest.mark.parametrize("value,exc,match", [
    ("1.5", TypeError, "string"), (True, TypeError, "bool"), (1 + 2j, TypeError, "complex"),
    (float("nan"), ValueError, "finite"), (np.float64("inf"), ValueError, "finite"), (x1, Exception, "number"),
    (None, TypeError, "NoneType"), ([1.0], TypeError, "list"),
])
def test_constants_values_checked(value, exc, match):
    with pytest.raises(exc, match=match):
        _dm(constants={sp.Symbol("g0"): value})


def test_numbers_still_accepted():
    model = _dm(constants={sp.Symbol("g0"): np.float64(9.81)}, mass_matrix=np.eye(2))
    assert model.constants[sp.Symbol("g0")] == sp.Rational("9.81")
    assert model.mass_matrix == sp.eye(2)
