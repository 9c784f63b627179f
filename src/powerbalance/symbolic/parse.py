"""Safe parsing of model expressions: text -> sympy, without ``eval`` or ``sympify``.

:func:`parse_expression` reads an arithmetic expression with Python's
:mod:`ast` module and builds the sympy expression node by node from a fixed
whitelist; anything outside it raises :class:`ExpressionError`. The text is
never evaluated, so a model file cannot run code.
"""

from __future__ import annotations

import ast
import io
import math
import re
import tokenize
from fractions import Fraction

import sympy as sp

__all__ = ["ExpressionError", "parse_expression", "FUNCTIONS", "CONSTANTS", "RESERVED_NAMES",
           "MAX_LENGTH", "MAX_DEPTH", "MAX_EXPONENT", "MAX_DIGITS"]

MAX_LENGTH = 10_000
MAX_DEPTH = 100
MAX_EXPONENT = 1000
MAX_DIGITS = 10_000

#: name -> (sympy function, allowed argument counts; ``None`` = two or more)
FUNCTIONS = {
    "sin": (sp.sin, (1,)), "cos": (sp.cos, (1,)), "tan": (sp.tan, (1,)),
    "asin": (sp.asin, (1,)), "acos": (sp.acos, (1,)), "atan": (sp.atan, (1,)), "atan2": (sp.atan2, (2,)),
    "sinh": (sp.sinh, (1,)), "cosh": (sp.cosh, (1,)), "tanh": (sp.tanh, (1,)),
    "asinh": (sp.asinh, (1,)), "acosh": (sp.acosh, (1,)), "atanh": (sp.atanh, (1,)),
    "exp": (sp.exp, (1,)), "log": (sp.log, (1, 2)), "sqrt": (sp.sqrt, (1,)),
    "abs": (sp.Abs, (1,)), "Abs": (sp.Abs, (1,)), "sign": (sp.sign, (1,)),
    "min": (sp.Min, None), "max": (sp.Max, None),
}
CONSTANTS = {"pi": sp.pi, "e": sp.E}
RESERVED_NAMES = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

_NOT_ALLOWED = {
    "Attribute": "attribute access", "Subscript": "subscript", "Slice": "slice", "Lambda": "lambda",
    "ListComp": "comprehension", "SetComp": "comprehension", "DictComp": "comprehension",
    "GeneratorExp": "generator expression", "Compare": "comparison", "BoolOp": "boolean operator",
    "IfExp": "conditional expression", "JoinedStr": "f-string", "FormattedValue": "f-string",
    "Starred": "starred argument", "Tuple": "tuple", "List": "list", "Dict": "dict", "Set": "set",
    "NamedExpr": "assignment expression", "Await": "await", "Yield": "yield", "YieldFrom": "yield",
}
_OPERATORS = {ast.BitXor: "^", ast.Mod: "%", ast.FloorDiv: "//", ast.MatMult: "@", ast.LShift: "<<",
              ast.RShift: ">>", ast.BitAnd: "&", ast.BitOr: "|", ast.Not: "not", ast.Invert: "~"}
_DECIMAL = re.compile(r"(\d*)(?:\.(\d*))?(?:[eE]([+-]?\d+))?")
_INFINITE = (sp.zoo, sp.oo, -sp.oo, sp.nan)


class ExpressionError(ValueError):
    """An expression is outside the accepted grammar (or too large); the message says where and why.

    Attributes
    ----------
    key : str            the name of the expression (e.g. ``"dynamics[1]"``)
    line, column : int   1-based position in the expression text
    piece : str          the offending text
    """

    def __init__(self, message: str, key: str = "", line: int = 0, column: int = 0, piece: str = ""):
        super().__init__(message)
        self.key, self.line, self.column, self.piece = key, line, column, piece


def _allowed(symbols) -> str:
    names = ", ".join(sorted(symbols)) or "none"
    return (f"allowed: numbers, the declared symbols ({names}), the constants pi and e, unary + -, "
            f"binary + - * / **, parentheses and calls of {', '.join(FUNCTIONS)}")


class _Builder:
    def __init__(self, text: str, symbols: dict, key: str):
        self.src = "(\n" + text + "\n)"
        self.lines = self.src.split("\n")
        self.nlines = text.count("\n") + 1
        self.symbols = symbols
        self.key = key

    # ----------------------------------------------------------- errors
    def fail(self, what: str, line: int, column: int, piece: str, hint: str | None = None):
        piece = " ".join(piece.split())
        if len(piece) > 60:
            piece = piece[:57] + "..."
        hint = _allowed(self.symbols) if hint is None else hint
        raise ExpressionError(f"{self.key}: {what} at line {line}, column {column}: {piece!r}; {hint}",
                              self.key, line, column, piece)

    def position(self, node) -> tuple[int, int]:
        lineno = node.lineno
        raw = self.lines[lineno - 1].encode("utf-8")[:node.col_offset]
        col = len(raw.decode("utf-8", errors="replace")) + 1
        line = min(max(lineno - 1, 1), self.nlines)
        if lineno == 1:
            col = 1
        return line, col

    def node_fail(self, node, what: str, hint: str | None = None):
        piece = ast.get_source_segment(self.src, node) or type(node).__name__
        self.fail(what, *self.position(node), piece, hint)

    def check_brackets(self):
        """Reject text whose brackets close the added outer parenthesis (``sin)(x`` would parse wrapped)."""
        depth = 0
        for tok in tokenize.generate_tokens(io.StringIO(self.src).readline):
            row, col = tok.start
            if tok.type != tokenize.OP or not 2 <= row <= self.nlines + 1:
                continue
            if tok.string in {"(", "[", "{"}:
                depth += 1
            elif tok.string in {")", "]", "}"}:
                depth -= 1
                if depth < 0:
                    self.fail(f"syntax error (unmatched '{tok.string}')", row - 1, col + 1,
                              self.lines[row - 1][col:][:20])

    # ----------------------------------------------------------- walk
    def build(self, node, depth: int = 0):
        if depth > MAX_DEPTH:
            self.node_fail(node, f"nesting deeper than {MAX_DEPTH} levels", "simplify the expression")
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub)):
            terms = []
            while isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub)):
                right = self.build(node.right, depth + 1)
                terms.append(-right if isinstance(node.op, ast.Sub) else right)
                node = node.left
            terms.append(self.build(node, depth + 1))
            return self.checked(node, sp.Add(*reversed(terms)))
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mult, ast.Div)):
            top, factors = node, []
            while isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mult, ast.Div)):
                right = self.build(node.right, depth + 1)
                factors.append(sp.Pow(right, -1) if isinstance(node.op, ast.Div) else right)
                node = node.left
            factors.append(self.build(node, depth + 1))
            return self.checked(top, sp.Mul(*reversed(factors)), "division by zero")
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
            return self.power(node, depth)
        if isinstance(node, ast.BinOp):
            sym = _OPERATORS.get(type(node.op), type(node.op).__name__)
            hint = ("'^' is bitwise xor in Python; write powers as '**' (x**2)" if sym == "^"
                    else _allowed(self.symbols))
            self.node_fail(node, f"operator '{sym}' is not allowed", hint)
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, ast.USub):
                return -self.build(node.operand, depth + 1)
            if isinstance(node.op, ast.UAdd):
                return self.build(node.operand, depth + 1)
            self.node_fail(node, f"operator '{_OPERATORS.get(type(node.op), '?')}' is not allowed")
        if isinstance(node, ast.Constant):
            return self.number(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.Call):
            return self.call(node, depth)
        self.node_fail(node, f"{_NOT_ALLOWED.get(type(node).__name__, type(node).__name__)} is not allowed")

    def checked(self, node, value, what: str = "undefined value"):
        if value in _INFINITE:
            self.node_fail(node, f"{what} (the expression evaluates to {value})", "give a finite expression")
        return value

    def number(self, node):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            kind = {bool: "boolean", str: "string", bytes: "bytes", complex: "complex number"}.get(
                type(v), type(v).__name__)
            self.node_fail(node, f"{kind} constant is not allowed")
        if isinstance(v, int):
            return sp.Integer(v)
        text = (ast.get_source_segment(self.src, node) or repr(v)).replace("_", "")
        m = _DECIMAL.fullmatch(text)
        exponent = (m.group(3) or "0") if m else "9999"
        if len(exponent.lstrip("+-0")) > 3 or abs(int(exponent)) > 400 or not math.isfinite(v):
            self.node_fail(node, "number literal out of range", "use a number of magnitude 1e-400 .. 1e400")
        f = Fraction(text)
        return sp.Rational(f.numerator, f.denominator)

    def name(self, node):
        n = node.id
        if n in self.symbols:
            return self.symbols[n]
        if n in CONSTANTS:
            return CONSTANTS[n]
        if n in FUNCTIONS:
            self.node_fail(node, f"function '{n}' used without arguments", f"call it as {n}(...)")
        self.node_fail(node, f"undeclared name '{n}'")

    def call(self, node, depth):
        f = node.func
        if not isinstance(f, ast.Name):
            if isinstance(f, ast.Attribute):
                self.node_fail(f, "attribute access is not allowed")
            self.node_fail(node, "only calls of named functions are allowed")
        if f.id not in FUNCTIONS:
            what = (f"'{f.id}' is a symbol, not a function" if f.id in self.symbols or f.id in CONSTANTS
                    else f"unknown function '{f.id}'")
            self.node_fail(node, what, f"functions: {', '.join(FUNCTIONS)}")
        for kw in node.keywords:
            self.node_fail(kw, "keyword arguments are not allowed")
        for a in node.args:
            if isinstance(a, ast.Starred):
                self.node_fail(a, "starred argument is not allowed")
        fn, nargs = FUNCTIONS[f.id]
        ok = len(node.args) >= 2 if nargs is None else len(node.args) in nargs
        if not ok:
            want = "2 or more" if nargs is None else " or ".join(map(str, nargs))
            self.node_fail(node, f"{f.id}() takes {want} argument(s), got {len(node.args)}",
                           f"call it as {f.id}({', '.join(['x', 'y'][:(nargs or (2,))[0]])})")
        args = [self.build(a, depth + 1) for a in node.args]
        return self.checked(node, fn(*args))

    def power(self, node, depth):
        base = self.build(node.left, depth + 1)
        ex = self.build(node.right, depth + 1)
        if not ex.free_symbols:
            try:
                mag = abs(complex(ex.evalf(20)))
            except (TypeError, ValueError):
                mag = 0.0
            if mag > MAX_EXPONENT:
                self.node_fail(node.right, f"exponent {ex} exceeds {MAX_EXPONENT} in magnitude",
                               f"use exponents of magnitude <= {MAX_EXPONENT}")
            if ex.is_Rational:
                digits = max((len(str(abs(r.p))) + len(str(r.q)) for r in base.atoms(sp.Rational)), default=1)
                if digits * mag > MAX_DIGITS:
                    self.node_fail(node, f"the power would have more than {MAX_DIGITS} digits",
                                   "use smaller numbers")
        out = self.checked(node, sp.Pow(base, ex), "division by zero")
        if isinstance(out, sp.Pow) and out.exp.is_Number and abs(out.exp) > MAX_EXPONENT:
            self.node_fail(node, f"exponent {out.exp} exceeds {MAX_EXPONENT} in magnitude",
                           f"use exponents of magnitude <= {MAX_EXPONENT}")
        return out


def parse_expression(text: str, symbols: dict, *, key: str) -> sp.Expr:
    """Parse an arithmetic expression into sympy without evaluating any code.

    Accepted grammar (everything else is an :class:`ExpressionError`)::

        expr   := term (("+" | "-") term)*
        term   := factor (("*" | "/") factor)*
        factor := ("+" | "-") factor | atom ("**" factor)?
        atom   := NUMBER | NAME | FUNC "(" expr ("," expr)* ")" | "(" expr ")"

    * ``NUMBER``: an integer or decimal literal (``2``, ``0.5``, ``1e-3``,
      ``1_000``), converted *exactly* (``0.5`` is ``Rational(1, 2)``), so
      that the separation of terms stays exact. Booleans, complex numbers,
      strings and bytes are rejected.
    * ``NAME``: a key of ``symbols``, or the constants ``pi`` and ``e``.
    * ``FUNC``: one of :data:`FUNCTIONS` with its number of arguments
      (``sin cos tan asin acos atan atan2(y, x) sinh cosh tanh asinh acosh
      atanh exp log(x[, base]) sqrt abs Abs sign min max``); no keyword or
      starred arguments.
    * ``^`` is rejected (in Python it is xor): write powers as ``**``.
    * The text may span several lines (it is read as if parenthesised) and
      may contain ``#`` comments.

    Limits against pathological input: at most :data:`MAX_LENGTH` characters,
    :data:`MAX_DEPTH` levels of nesting (long sums and products do not
    count), numeric exponents of magnitude at most :data:`MAX_EXPONENT`, and
    numeric powers of at most :data:`MAX_DIGITS` digits. Expressions that
    evaluate to an infinite or undefined value (``1/0``, ``log(0)``) are
    rejected too.

    Parameters
    ----------
    text : str
        The expression.
    symbols : dict str -> sympy.Symbol
        The declared names. They may not be function or constant names
        (:data:`RESERVED_NAMES`).
    key : str
        Name of the expression used in error messages (e.g. ``"dynamics[1]"``).

    Returns
    -------
    sympy.Expr

    Raises
    ------
    ExpressionError
        Syntax error or a construct outside the grammar; the message names
        ``key``, the 1-based line and column, the offending text and what is
        allowed.
    TypeError
        ``text`` is not a string or ``symbols`` does not map strings to Symbols.

    Examples
    --------
    >>> import sympy as sp
    >>> x, k = sp.symbols("x k")
    >>> parse_expression("k*x**2/2 + 0.25*sin(x)", {"x": x, "k": k}, key="storage")
    k*x**2/2 + sin(x)/4
    """
    if not isinstance(text, str):
        raise TypeError(f"{key}: expected an expression string, got {type(text).__name__} {text!r}")
    for n, s in symbols.items():
        if not isinstance(n, str) or not isinstance(s, sp.Symbol):
            raise TypeError(f"{key}: symbols must map names (str) to sympy Symbols, got {n!r}: {s!r}")
        if n in RESERVED_NAMES:
            raise ExpressionError(f"{key}: the symbol name {n!r} is reserved for a function or constant "
                                  f"({', '.join(sorted(RESERVED_NAMES))})", key)
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"{key}: expression of {len(text)} characters exceeds the limit of {MAX_LENGTH}",
                              key)
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    if not text.strip():
        raise ExpressionError(f"{key}: empty expression; {_allowed(symbols)}", key, 1, 1)
    b = _Builder(text, symbols, key)
    try:
        tree = ast.parse(b.src, mode="eval")
    except SyntaxError as exc:
        syntax, tree = exc, None
    except (ValueError, MemoryError, RecursionError) as exc:
        syntax, tree = None, None
        b.fail(f"cannot parse ({type(exc).__name__}: {exc or 'too deeply nested'})", 1, 1, text[:20],
               None if isinstance(exc, ValueError) else "the expression is too large or nested for the parser")
    if tree is None:
        try:
            b.check_brackets()
        except (tokenize.TokenError, SyntaxError):
            pass
        line, col = (syntax.lineno or 2) - 1, syntax.offset or 1
        if line < 1:
            line, col = 1, 1
        elif line > b.nlines:
            line, col = b.nlines, len(b.lines[b.nlines]) + 1
        piece = b.lines[line][max(col - 1, 0):][:20]
        msg = re.sub(r"line (\d+)", lambda m: f"line {max(int(m.group(1)) - 1, 1)}", syntax.msg)
        b.fail(f"syntax error ({msg})", line, col, piece or "end of expression")
    b.check_brackets()
    try:
        out = b.build(tree.body)
    except RecursionError:
        b.fail("expression too deeply nested", 1, 1, text[:20], "simplify the expression")
    return out
