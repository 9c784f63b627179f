"""Model files (issue 9, item 4): TOML -> DissipativeModel, expressions parsed by an ast whitelist, never evaluated."""

import subprocess
import sys
import textwrap
from importlib.resources import files

import pytest
import sympy as sp

import powerbalance as pb
from powerbalance.modelfile import ModelFileError, load_model
from powerbalance.symbolic.model import ModelDefinitionError
from powerbalance.symbolic.parse import ExpressionError, parse_expression

x, y, k = sp.symbols("x y k", real=True)
SYMS = {"x": x, "y": y, "k": k}
OSCILLATOR = files("powerbalance") / "examples" / "models" / "duffing.toml"

MINIMAL = """\
states = ["q", "v"]
inputs = ["u"]
params = ["m", "c"]
storage = "m*v**2/2 + q**2/2"
dissipation = "c*v**2"
supply = "u*v"
"""


def write(tmp_path, text, name="model.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text), encoding="utf-8")
    return p


# ------------------------------------------------------------------ parse_expression
@pytest.mark.parametrize("text, expected", [
    ("k*x**2/2", k * x**2 / 2),
    ("0.5*x", sp.Rational(1, 2) * x),
    ("1e-3*x + 2.25", x / 1000 + sp.Rational(9, 4)),
    ("1_000*x", 1000 * x),
    ("-x**2", -x**2),
    ("(x - y)*(x + y)", (x - y) * (x + y)),
    ("x/k/2", x / (2 * k)),
    ("x - y - 1", x - y - 1),
    ("x**-1", 1 / x),
    ("x**0.5", sp.sqrt(x)),
    ("+x", x),
    ("sin(x) + cos(y) + exp(k)", sp.sin(x) + sp.cos(y) + sp.exp(k)),
    ("atan2(y, x)", sp.atan2(y, x)),
    ("log(x, 2)", sp.log(x, 2)),
    ("sqrt(k)*abs(x)*sign(y)", sp.sqrt(k) * sp.Abs(x) * sp.sign(y)),
    ("max(x, y, 1) - min(x, y)", sp.Max(x, y, 1) - sp.Min(x, y)),
    ("tanh(x) + asinh(y)", sp.tanh(x) + sp.asinh(y)),
    ("pi*x + e**y", sp.pi * x + sp.exp(y)),
    ("x +\n  y  # a comment", x + y),
    ("2**10", sp.Integer(1024)),
])
def test_parse_valid(text, expected):
    got = parse_expression(text, SYMS, key="e")
    assert got == expected
    assert not got.atoms(sp.Float), "decimal literals must become exact rationals"


@pytest.mark.parametrize("text, match", [
    ("x.__class__", r"e: attribute access is not allowed at line 1, column 1: 'x.__class__'"),
    ("lambda: 1", "lambda is not allowed"),
    ("x[0]", "subscript is not allowed"),
    ("[1, 2]", "list is not allowed"),
    ("(x, y)", "tuple is not allowed"),
    ("{x: 1}", "dict is not allowed"),
    ("[x for x in y]", "comprehension is not allowed"),
    ("z + x", r"undeclared name 'z' at line 1, column 1: 'z'; allowed: .*declared symbols \(k, x, y\)"),
    ("x^2", r"operator '\^' is not allowed.*write powers as '\*\*'"),
    ("x**(10**10)", r"exponent 10000000000 exceeds 1000 in magnitude at line 1, column 5: '10\*\*10'"),
    ("(x**1000)**1000", "exponent 1000000 exceeds 1000"),
    ("((10**1000)**1000)**1000", "more than 10000 digits"),
    ("'os'", "string constant is not allowed"),
    ("b'x'", "bytes constant is not allowed"),
    ("True*x", "boolean constant is not allowed"),
    ("1j*x", "complex number constant is not allowed"),
    ("x < y", "comparison is not allowed"),
    ("x and y", "boolean operator is not allowed"),
    ("x if y else k", "conditional expression is not allowed"),
    ("f'{x}'", "f-string is not allowed"),
    ("sin(*x)", "starred argument is not allowed at line 1, column 5"),
    ("sin(x=1)", "keyword arguments are not allowed"),
    ("sin(x, y)", r"sin\(\) takes 1 argument\(s\), got 2"),
    ("foo(x)", "unknown function 'foo'"),
    ("x(1)", "'x' is a symbol, not a function"),
    ("sin + x", "function 'sin' used without arguments"),
    ("x % 2", "operator '%' is not allowed"),
    ("x // 2", "operator '//' is not allowed"),
    ("~x", "operator '~' is not allowed"),
    ("(y := 1)", "assignment expression is not allowed"),
    ("1/0", "division by zero"),
    ("log(0)", "undefined value"),
    ("1e999", "number literal out of range"),
    ("x +", r"syntax error \(invalid syntax\) at line 1, column 4"),
    ("x +\n\n", r"syntax error .* at line 3"),
    ("sin)(x", r"unmatched '\)'.* at line 1, column 4"),
    ("x\n + y.real", "attribute access is not allowed at line 2, column 4: 'y.real'"),
    ("", "empty expression"),
    ("x" + "+x" * 6000, "exceeds the limit of 10000"),
    ("sin(" * 120 + "x" + ")" * 120, "nesting deeper than 100 levels"),
    ("-" * 5000 + "x", "cannot parse"),
])
def test_parse_rejects(text, match):
    with pytest.raises(ExpressionError, match=match):
        parse_expression(text, SYMS, key="e")


def test_parse_error_attributes_and_argument_types():
    with pytest.raises(ExpressionError) as info:
        parse_expression("x +\n  k.real", SYMS, key="dynamics[1]")
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.key, err.line, err.column, err.piece) == ("dynamics[1]", 2, 3, "k.real")
    with pytest.raises(TypeError, match="expected an expression string"):
        parse_expression(3, SYMS, key="e")
    with pytest.raises(TypeError, match="map names"):
        parse_expression("x", {"x": "x"}, key="e")
    with pytest.raises(ExpressionError, match="'pi' is reserved"):
        parse_expression("pi", {"pi": sp.Symbol("pi")}, key="e")


def test_malicious_expression_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    payload = f"__import__('os').system('echo PWNED > {marker}')"
    with pytest.raises(ExpressionError, match="attribute access is not allowed"):
        parse_expression(payload, SYMS, key="storage")
    path = write(tmp_path, MINIMAL.replace('"m*v**2/2 + q**2/2"', f'"{payload}"'))
    with pytest.raises(ExpressionError, match=f"{path.name}: storage: attribute access"):
        load_model(path, numba=False)
    for p in (f"__import__('os').system('touch {marker}')", "().__class__.__base__.__subclasses__()",
              "[c for c in ().__class__.__base__.__subclasses__()]", f"eval(\"open('{marker}', 'w')\")",
              f"exec(\"open('{marker}', 'w')\")"):
        with pytest.raises(ExpressionError):
            parse_expression(p, SYMS, key="e")
    assert not marker.exists()


# ------------------------------------------------------------------ model files
def test_oscillator_round_trip():
    m = load_model(OSCILLATOR, numba=False)
    assert m.name == "Duffing oscillator"
    assert m.verification["power_balance"] == "symbolic (dS/dt + d - s == 0)"
    assert sorted(map(str, m.separation.G)) == ["c", "k", "k3", "m"]
    assert set(m.separation.G) == set(m.params)
    assert all(s.is_positive for s in m.params)
    assert all(s.is_real and s.is_positive is None for s in m.states + m.controls)
    assert m.bounds == {name: (0.0, float("inf")) for name in ("m", "k", "k3", "c")}
    assert m.domain[m.params[0]] == (0.5, 2.0)
    assert m.outputs is not None and list(m.outputs) == [m.states[1]]


def test_lazy_exports_do_not_import_sympy():
    code = ("import sys, powerbalance as pb; pb.load_model; pb.ModelFileError; "
            "assert 'sympy' not in sys.modules; pb.parse_expression; pb.ExpressionError; "
            "assert 'sympy' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert pb.load_model is load_model and pb.ExpressionError is ExpressionError
    assert {"load_model", "ModelFileError", "parse_expression", "ExpressionError"} <= set(pb.__all__)


def test_no_dynamics_constants_outputs_table_and_bounds(tmp_path):
    path = write(tmp_path, """\
        states = ["q", "v"]
        inputs = ["u"]
        sources = ["E"]
        params = ["m", "c", "b"]
        storage = "m*v**2/2 + g*q**2/2"
        dissipation = "c*v**2"
        supply = "y*u + b*E*v"

        [outputs]
        y = "v"
        w = 0

        [bounds]
        m = [0, inf]
        b = [-1.0, 1.0]

        [constants]
        g = 9.81
        """, name="plain.toml")
    m = load_model(path, numba=False)
    assert m.name == "plain"
    assert m.verification["power_balance"] == "not checked (no dynamics)"
    mm, c, b = m.params
    q, v = m.states
    assert mm.is_positive and c.is_positive is None and c.is_real and b.is_positive is None
    assert m.storage == mm * v**2 / 2 + sp.Rational(981, 100) * q**2 / 2
    assert m.bounds == {"m": (0.0, float("inf")), "b": (-1.0, 1.0)}
    assert m.domain[mm] == (0.5, 2.0) and m.domain[b] == (-1.0, 1.0)
    assert [str(s) for s in m.output_symbols] == ["y", "w"]


@pytest.mark.parametrize("edit, error, match", [
    (lambda t: t + 'colour = "red"\n', ModelFileError, r"colour: unknown key; allowed keys: name, states, inputs"),
    (lambda t: t + 'input = ["w"]\n', ModelFileError, r"input: unknown key \(did you mean 'inputs'\?\)"),
    (lambda t: t.replace('supply = "u*v"\n', ""), ModelFileError, r"supply: missing required key"),
    (lambda t: t + "[constants]\ng = \"9.81\"\n", ModelFileError,
     r"constants.g: expected a finite number, got string '9.81'"),
    (lambda t: t + "[constants]\ng = true\n", ModelFileError, r"constants.g: expected a finite number, got boolean"),
    (lambda t: t + 'dynamics = ["v", "-q", "0"]\n', ModelFileError,
     r"dynamics: expected 2 expression\(s\), one per state \(q, v\), got 3"),
    (lambda t: t + 'dynamics = "v"\n', ModelFileError, r"dynamics: expected an array of 2 expression\(s\), got string"),
    (lambda t: t + 'dynamics = ["v", "-q +* v"]\n', ExpressionError,
     r"model.toml: dynamics\[1\]: syntax error \(invalid syntax\) at line 1, column 5"),
    (lambda t: t + 'outputs = ["v", "q"]\n', ModelFileError, r"outputs: expected 1 expression\(s\), one per port"),
    (lambda t: t.replace('params = ["m", "c"]', 'params = ["m", "q"]'), ModelFileError,
     r"params\[1\]: name 'q' is already declared in states"),
    (lambda t: t.replace('params = ["m", "c"]', 'params = ["m", "m"]'), ModelFileError,
     r"params\[1\]: name 'm' is already declared in params"),
    (lambda t: t.replace('inputs = ["u"]', 'inputs = ["lambda"]'), ModelFileError,
     r"inputs\[0\]: 'lambda' is a Python keyword"),
    (lambda t: t.replace('inputs = ["u"]', 'inputs = ["sin"]'), ModelFileError, r"inputs\[0\]: 'sin' is reserved"),
    (lambda t: t.replace('inputs = ["u"]', 'inputs = ["2u"]'), ModelFileError, r"'2u' is not a valid name"),
    (lambda t: t.replace('states = ["q", "v"]', 'states = "q v"'), ModelFileError,
     r"states: expected an array of names \(strings\), got string 'q v'"),
    (lambda t: t.replace('states = ["q", "v"]', 'states = ["q", 2]'), ModelFileError,
     r"states\[1\]: expected a name \(string\), got integer 2"),
    (lambda t: t.replace('inputs = ["u"]', "inputs = []"), ModelFileError, r"inputs: expected at least one name"),
    (lambda t: t.replace('"c*v**2"', "true"), ModelFileError,
     r"dissipation: expected an expression \(string\) or a number, got boolean True"),
    (lambda t: t.replace('"c*v**2"', '"c*w**2"'), ExpressionError, r"dissipation: undeclared name 'w'"),
    (lambda t: t.replace('"c*v**2"', '"c*v^2"'), ExpressionError, r"dissipation: operator '\^' is not allowed.*'\*\*'"),
    (lambda t: t + "name = 3\n", ModelFileError, r"name: expected a string, got integer 3"),
    (lambda t: t + "bounds = [1, 2]\n", ModelFileError, r"bounds: expected a table"),
    (lambda t: t + "[bounds]\nq = [0, 1]\n", ModelFileError, r"bounds.q: 'q' is not a parameter; parameters: m, c"),
    (lambda t: t + "[bounds]\nm = [2, 1]\n", ModelFileError, r"bounds.m: expected lo < hi, got \[2, 1\]"),
    (lambda t: t + "[bounds]\nm = [0]\n", ModelFileError, r"bounds.m: expected \[lo, hi\] \(two numbers\), got array"),
    (lambda t: t.replace("storage = ", "storage == "), ModelFileError,
     r"model.toml: TOML syntax error at line 4, column 10: Invalid value"),
    (lambda t: t + "dynamics = [\n", ModelFileError, r"TOML syntax error at end of file"),
    (lambda t: t.replace('"m*v**2/2 + q**2/2"', '"m*v**2/2 + q**2/2 + u*q"'), ModelDefinitionError,
     r"model.toml: storage: depends on \['u'\]"),
])
def test_model_file_rejects(tmp_path, edit, error, match):
    path = write(tmp_path, edit(MINIMAL))
    with pytest.raises(error, match=match):
        load_model(path, numba=False)


def test_missing_file_bad_encoding_and_overrides(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.toml"):
        load_model(tmp_path / "nowhere.toml")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(MINIMAL.encode() + b'name = "caf\xe9"\n')
    with pytest.raises(ModelFileError, match="not UTF-8"):
        load_model(bad)
    with pytest.raises(TypeError, match=r"\['storage'\] come\(s\) from the model file"):
        load_model(OSCILLATOR, storage=0)
    m = load_model(write(tmp_path, MINIMAL), numba=False, verify=False, name="renamed")
    assert m.name == "renamed"
