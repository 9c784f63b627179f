"""Model files: a dissipative model (A2) written in TOML, read without evaluating any code.

Every expression is parsed by :func:`powerbalance.symbolic.parse.parse_expression`
(a whitelist over Python's :mod:`ast`), so a model file cannot execute code.
A file looks like::

    name = "Duffing oscillator"
    states = ["q", "v"]
    inputs = ["u"]
    params = ["m", "k", "k3", "c"]
    storage = "m*v**2/2 + k*q**2/2 + k3*q**4/4"
    dissipation = "c*v**2"
    supply = "u*v"
    dynamics = ["v", "(u - c*v - k*q - k3*q**3)/m"]

    [bounds]
    m = [0.1, 10.0]

    [constants]
    g = 9.81

sympy is imported on the first call of :func:`load_model`, not when this
module is imported.
"""

from __future__ import annotations

import difflib
import errno
import keyword
import math
import os
import re
import tomllib
import unicodedata
from pathlib import Path

__all__ = ["ModelFileError", "load_model", "KEYS", "REQUIRED_KEYS"]

KEYS = {
    "name": "string", "states": "array of names", "inputs": "array of names", "sources": "array of names",
    "params": "array of names", "storage": "expression", "dissipation": "expression", "supply": "expression",
    "dynamics": "array of expressions", "outputs": "array of expressions or table name -> expression",
    "bounds": "table param -> [lo, hi]", "constants": "table name -> number",
}
REQUIRED_KEYS = ("states", "inputs", "params", "storage", "supply")
_FROM_FILE = ("states", "controls", "sources", "params", "storage", "supply", "dissipation", "dynamics", "outputs",
              "constants", "domain")
_TOML_TYPES = {str: "string", int: "integer", float: "float", bool: "boolean", list: "array", dict: "table"}


class ModelFileError(ValueError):
    """A model file is malformed: TOML syntax, unknown or missing keys, wrong types, invalid or repeated names."""


def _given(value) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{_TOML_TYPES.get(type(value), type(value).__name__)} {text}"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _sampling_box(lo: float, hi: float):
    """Finite sampling box inside ``[lo, hi]``: the bounds themselves, or 1.5 wide next to a finite end."""
    if math.isfinite(lo) and math.isfinite(hi):
        return lo, hi
    if math.isfinite(lo):
        return lo + 0.5, lo + 2.0
    if math.isfinite(hi):
        return hi - 2.0, hi - 0.5
    return None


class _Reader:
    def __init__(self, path: Path, doc: dict):
        import sympy as sp

        from .symbolic.parse import RESERVED_NAMES

        self.sp = sp
        self.reserved = RESERVED_NAMES
        self.path = path
        self.doc = doc
        self.roles: dict = {}
        self.symbols: dict = {}

    def fail(self, key: str, message: str):
        raise ModelFileError(f"{self.path}: {key}: {message}")

    def expect(self, key: str, value, what: str):
        self.fail(key, f"expected {what}, got {_given(value)}")

    # ----------------------------------------------------------- structure
    def check_keys(self):
        for k in self.doc:
            if k not in KEYS:
                close = difflib.get_close_matches(k, KEYS, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                self.fail(k, f"unknown key{hint}; allowed keys: {', '.join(KEYS)}")
        for k in REQUIRED_KEYS:
            if k not in self.doc:
                self.fail(k, f"missing required key ({KEYS[k]}); required keys: {', '.join(REQUIRED_KEYS)}")

    def declare(self, key: str, name, role: str):
        if not isinstance(name, str):
            self.expect(key, name, "a name (string)")
        if not name.isidentifier() or unicodedata.normalize("NFKC", name) != name:
            self.fail(key, f"{name!r} is not a valid name (letters, digits and '_', not starting with a digit)")
        if keyword.iskeyword(name):
            self.fail(key, f"{name!r} is a Python keyword and cannot be a name")
        if name in self.reserved:
            self.fail(key, f"{name!r} is reserved for a function or constant "
                           f"({', '.join(sorted(self.reserved))})")
        if name in self.roles:
            self.fail(key, f"name {name!r} is already declared in {self.roles[name]}; each name has one role")
        self.roles[name] = role

    def names(self, key: str, required: bool) -> list:
        value = self.doc.get(key, [])
        if not isinstance(value, list):
            self.expect(key, value, "an array of names (strings)")
        if required and not value:
            self.fail(key, "expected at least one name, got an empty array")
        for i, n in enumerate(value):
            self.declare(f"{key}[{i}]", n, key)
        return list(value)

    def table(self, key: str) -> dict:
        value = self.doc.get(key, {})
        if not isinstance(value, dict):
            self.expect(key, value, f"a table ({KEYS[key]})")
        return value

    def symbol(self, name: str, **assumptions):
        s = self.sp.Symbol(name, **assumptions)
        self.symbols[name] = s
        return s

    # ----------------------------------------------------------- values
    def bounds(self, params: list) -> dict:
        out = {}
        for name, v in self.table("bounds").items():
            key = f"bounds.{name}"
            if name not in params:
                self.fail(key, f"{name!r} is not a parameter; parameters: {', '.join(params)}")
            if not (isinstance(v, list) and len(v) == 2 and all(_is_number(b) for b in v)):
                self.expect(key, v, "[lo, hi] (two numbers)")
            lo, hi = float(v[0]), float(v[1])
            if math.isnan(lo) or math.isnan(hi) or not lo < hi:
                self.fail(key, f"expected lo < hi, got [{v[0]}, {v[1]}]")
            out[name] = (lo, hi)
        return out

    def number(self, key: str, v):
        if not _is_number(v) or not math.isfinite(v):
            self.expect(key, v, "a finite number")
        sp = self.sp
        return sp.Integer(v) if isinstance(v, int) else sp.Rational(repr(v))

    def expression(self, key: str, v):
        from .symbolic.parse import ExpressionError, parse_expression

        if _is_number(v):
            return self.number(key, v)
        if not isinstance(v, str):
            self.expect(key, v, "an expression (string) or a number")
        try:
            return parse_expression(v, self.symbols, key=key)
        except ExpressionError as exc:
            raise ExpressionError(f"{self.path}: {exc}", exc.key, exc.line, exc.column, exc.piece) from None

    def expressions(self, key: str, count: int, per: str) -> list:
        value = self.doc[key]
        if not isinstance(value, list):
            self.expect(key, value, f"an array of {count} expression(s)")
        if len(value) != count:
            self.fail(key, f"expected {count} expression(s), one per {per}, got {len(value)}")
        return [self.expression(f"{key}[{i}]", e) for i, e in enumerate(value)]

    # ----------------------------------------------------------- model
    def arguments(self) -> tuple[dict, dict]:
        self.check_keys()
        name = self.doc.get("name", self.path.stem)
        if not isinstance(name, str):
            self.expect("name", name, "a string")
        states = self.names("states", True)
        inputs = self.names("inputs", True)
        sources = self.names("sources", False)
        params = self.names("params", True)
        constants = self.table("constants")
        for c in constants:
            self.declare(f"constants.{c}", c, "constants")
        outputs = self.doc.get("outputs")
        if isinstance(outputs, dict):
            for o in outputs:
                self.declare(f"outputs.{o}", o, "outputs")
        bounds = self.bounds(params)

        real = dict(real=True)
        X = [self.symbol(n, **real) for n in states]
        U = [self.symbol(n, **real) for n in inputs]
        E = [self.symbol(n, **real) for n in sources]
        TH = [self.symbol(n, **(dict(positive=True) if n in bounds and bounds[n][0] >= 0 else real))
              for n in params]
        consts = {self.symbol(c, **real): self.number(f"constants.{c}", v) for c, v in constants.items()}
        Y = [self.symbol(o, **real) for o in outputs] if isinstance(outputs, dict) else []

        kw = dict(states=X, controls=U, sources=E, params=TH, constants=consts, name=name,
                  storage=self.expression("storage", self.doc["storage"]),
                  supply=self.expression("supply", self.doc["supply"]),
                  dissipation=self.expression("dissipation", self.doc.get("dissipation", 0)))
        if "dynamics" in self.doc:
            kw["dynamics"] = self.expressions("dynamics", len(X), f"state ({', '.join(states)})")
        if isinstance(outputs, dict):
            kw["outputs"] = {y: self.expression(f"outputs.{o}", outputs[o]) for o, y in zip(outputs, Y)}
        elif outputs is not None:
            kw["outputs"] = self.expressions("outputs", len(U) + len(E),
                                             f"port u_p = ({', '.join(inputs + sources)})")
        domain = {}
        for n, (lo, hi) in bounds.items():
            box = _sampling_box(lo, hi)
            if box is not None:
                domain[self.symbols[n]] = box
        kw["domain"] = domain
        return kw, bounds


def _syntax_error(path: Path, exc: Exception) -> ModelFileError:
    msg = str(exc)
    m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
    if m:
        where = f"line {m.group(1)}, column {m.group(2)}"
        msg = msg[:m.start()].rstrip()
    elif "end of document" in msg:
        where = "end of file"
        msg = re.sub(r"\s*\(at end of document\)", "", msg)
    else:
        where = "unknown position"
    return ModelFileError(f"{path}: TOML syntax error at {where}: {msg}")


SHIPPED = ("duffing", "pendulum", "friction")


def _shipped(path) -> Path:
    """``path`` itself, or the shipped model file of that name when ``path`` is a bare name that is not a file."""
    p = Path(os.fspath(path))
    if not p.exists() and p.suffix == "" and str(p) in SHIPPED:
        from importlib.resources import files

        return Path(str(files("powerbalance") / "examples" / "models" / f"{p}.toml"))
    return p


def load_model(path, **overrides):
    """Read a dissipative model from a TOML file; no code in the file is ever evaluated.

    Parameters
    ----------
    path : str or os.PathLike
        The model file (UTF-8 TOML), or the name of a shipped one
        (``"duffing"``, ``"pendulum"``, ``"friction"``: :mod:`powerbalance.examples.rigs`). Keys:

        ``name`` (string, optional; default the file's stem),
        ``states``, ``inputs`` (the controls ``u``), ``params`` (arrays of
        names, at least one each), ``sources`` (array of names, optional: the
        external sources ``E``, ports after the controls),
        ``storage``, ``supply`` and ``dissipation`` (expressions; dissipation
        defaults to 0), ``dynamics`` (optional, one expression per state:
        ``x' = f + g u_p``), ``outputs`` (optional: one expression per port,
        or a table output name -> expression whose names the supply may use),
        ``[bounds]`` (table param -> ``[lo, hi]``, ``inf`` allowed) and
        ``[constants]`` (table name -> number, substituted as known values).

        Expressions are strings in the grammar of
        :func:`~powerbalance.symbolic.parse.parse_expression`, or plain
        numbers. Names are identifiers, not Python keywords nor function or
        constant names (``sin``, ``pi``, ``e``, ...), and each has one role.
        States, inputs, sources, outputs and constants are real symbols;
        a parameter whose lower bound is ``>= 0`` is ``positive`` (so that
        fractional powers separate), the others real.
    **overrides
        Further keywords of :class:`~powerbalance.symbolic.model.DissipativeModel`
        (e.g. ``numba=False``, ``verify=False``, ``seed=1``, ``name=...``);
        those the file defines (``states``, ``storage``, ``domain``, ...) are
        refused.

    Returns
    -------
    DissipativeModel
        Its sampling ``domain`` holds the finite bounds (a half-infinite
        ``[lo, inf]`` samples ``(lo + 0.5, lo + 2)``) and its extra attribute
        ``bounds`` is the dict ``param name -> (lo, hi)`` from ``[bounds]``,
        for the parameter bounds of the identification. Without ``dynamics``,
        ``verification["power_balance"]`` is ``"not checked (no dynamics)"``.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ModelFileError
        TOML syntax (with line and column), unknown or missing keys, wrong
        types (naming the key, the expected type and what was given), invalid
        or repeated names, wrong array lengths.
    ExpressionError
        An expression outside the grammar (naming the key, line and column).
    ModelDefinitionError, SeparationError, PowerBalanceError
        From the model itself (prefixed with the file name).

    Examples
    --------
    >>> from importlib.resources import files
    >>> m = load_model(files("powerbalance") / "examples/models/duffing.toml", numba=False)
    >>> sorted(map(str, m.separation.G))
    ['c', 'k', 'k3', 'm']
    """
    given = sorted(k for k in overrides if k in _FROM_FILE)
    if given:
        raise TypeError(f"load_model: {given} come(s) from the model file and cannot be overridden")
    path = _shipped(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(errno.ENOENT, f"model file not found (shipped models: {', '.join(SHIPPED)})",
                                str(path)) from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ModelFileError(f"{path}: not UTF-8 text (invalid byte at offset {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise _syntax_error(path, exc) from None

    from .symbolic.model import DissipativeModel, ModelDefinitionError, PowerBalanceError
    from .symbolic.separation import SeparationError

    kw, bounds = _Reader(path, doc).arguments()
    kw.update(overrides)
    try:
        model = DissipativeModel(**kw)
    except (ModelDefinitionError, SeparationError, PowerBalanceError) as exc:
        raise type(exc)(f"{path}: {exc}") from exc
    model.bounds = bounds
    return model
