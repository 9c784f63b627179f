"""Allocation-free variants of users' array-returning functions, for the compiled loop.

A model function such as ``f(x, theta)`` returns a new array on every call.
Inside :mod:`powerbalance.fast` that allocation (~40-50 ns in numba, a heap
allocation, a reference count and a free) is most of the cost of a field
evaluation: the paper's circuit calls eight such functions per evaluation.
:func:`into_variant` rewrites a function's source into ``f(x, theta, out)``
that writes its result into a buffer the caller owns, and accepts the rewrite
only if it returns the same values as the original at a set of probe points.

Two shapes of function are rewritten (any number of ``return`` statements,
each of one of these forms):

* ``return np.array([e0, e1, ...])`` (or a tuple, or nested lists for a
  matrix; ``np.asarray`` alike; ``dtype`` float or absent) becomes
  ``out[0] = e0; out[1] = e1; ...; return``;
* ``name = np.empty(shape)`` / ``np.zeros(shape)`` / ``np.ones(shape)``,
  assigned once at the top level of the body, filled in place and returned
  as ``return name``, becomes ``name = out`` (plus ``out.fill(0.0)`` /
  ``out.fill(1.0)``); for a matrix, element access ``name[i, j]`` becomes
  ``name[i * n1 + j]`` and any other use of ``name`` is not handled.

The buffer is flat (row-major): in numba a reshaped view inside the loop's
model function costs more than the allocation it would replace.

Anything else (another return form, ``*args``, defaults, a name rebound,
a nested function, source not available) is left alone: the caller then uses
the original function, so the rewrite changes speed only, never results.
"""

from __future__ import annotations

import ast
import inspect
import textwrap
from typing import Callable, Sequence

import numpy as np
from numba import njit
from numba.core.registry import CPUDispatcher

from ._gencache import distinct_name, generated_file

__all__ = ["into_variant"]

_OUT = "__pb_out"
_ARRAY_CALLS = {"array", "asarray"}
_ALLOC_CALLS = {"empty": None, "zeros": 0.0, "ones": 1.0}


def _np_attr(node: ast.AST, np_names: set[str]) -> str | None:
    """``'array'`` for ``np.array`` (any alias of numpy bound in the function's globals)."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in np_names:
        return node.attr
    return None


def _float_dtype_only(call: ast.Call, np_names: set[str]) -> bool:
    for kw in call.keywords:
        if kw.arg != "dtype":
            return False
        v = kw.value
        ok = (isinstance(v, ast.Name) and v.id == "float") or _np_attr(v, np_names) in ("float64", "double")
        if not ok:
            return False
    return True


def _literal_rows(node: ast.AST):
    """Elements of a list/tuple literal, as ``[(index tuple, expr), ...]`` and the shape; None if not literal."""
    if not isinstance(node, (ast.List, ast.Tuple)):
        return None
    if node.elts and all(isinstance(e, (ast.List, ast.Tuple)) for e in node.elts):
        widths = {len(e.elts) for e in node.elts}
        if len(widths) != 1 or any(isinstance(x, (ast.List, ast.Tuple, ast.Starred)) for e in node.elts
                                   for x in e.elts):
            return None
        return [((i, j), x) for i, e in enumerate(node.elts) for j, x in enumerate(e.elts)], \
            (len(node.elts), widths.pop())
    if any(isinstance(e, (ast.List, ast.Tuple, ast.Starred)) for e in node.elts):
        return None
    return [((i,), e) for i, e in enumerate(node.elts)], (len(node.elts),)


def _out_target(index: tuple[int, ...], shape: tuple[int, ...]) -> ast.Subscript:
    """``out[k]`` with ``k`` the row-major position of ``index`` in ``shape`` (the buffer is flat)."""
    return ast.Subscript(ast.Name(_OUT, ast.Load()), ast.Constant(int(np.ravel_multi_index(index, shape))), ast.Store())


class _NotHandled(Exception):
    pass


class _Flatten(ast.NodeTransformer):
    """``name[i, j]`` -> ``name[i * n1 + j]`` (row-major), for an array of ``shape``; other uses are not handled."""

    def __init__(self, name: str, shape: tuple[int, ...]):
        self.name, self.shape = name, shape

    def visit_Subscript(self, node):
        if not (isinstance(node.value, ast.Name) and node.value.id == self.name):
            return self.generic_visit(node)
        idx = node.slice
        parts = idx.elts if isinstance(idx, ast.Tuple) else [idx]
        if len(parts) != len(self.shape) or any(isinstance(e, (ast.Slice, ast.Starred)) for e in parts):
            raise _NotHandled
        parts = [self.visit(e) for e in parts]
        flat = parts[0]
        for e, n in zip(parts[1:], self.shape[1:]):
            flat = ast.BinOp(ast.BinOp(flat, ast.Mult(), ast.Constant(int(n))), ast.Add(), e)
        return ast.Subscript(node.value, flat, node.ctx)

    def visit_Name(self, node):
        if node.id == self.name:
            raise _NotHandled          # a use other than element access (passed on, sliced, an attribute)
        return node


class _Rewriter(ast.NodeTransformer):
    """Rewrites the returns of one function body; ``ok`` turns False on any form it does not handle."""

    def __init__(self, np_names: set[str], alloc_name: str | None, shape: tuple[int, ...]):
        self.np_names, self.alloc_name, self.shape = np_names, alloc_name, shape
        self.ok, self.n_returns = True, 0

    def visit_FunctionDef(self, node):      # nested function: its returns are not ours
        self.ok = False
        return node

    visit_AsyncFunctionDef = visit_Lambda = visit_FunctionDef

    def visit_Return(self, node):
        self.n_returns += 1
        v = node.value
        if isinstance(v, ast.Name) and v.id == self.alloc_name:
            return ast.Return(None)
        if (isinstance(v, ast.Call) and _np_attr(v.func, self.np_names) in _ARRAY_CALLS and len(v.args) == 1
                and _float_dtype_only(v, self.np_names)):
            rows = _literal_rows(v.args[0])
            if rows is not None and rows[1] == self.shape:
                stmts = [ast.Assign([_out_target(idx, self.shape)], expr) for idx, expr in rows[0]]
                return stmts + [ast.Return(None)]
        self.ok = False
        return node


def _rebinds(body: Sequence[ast.stmt], name: str) -> int:
    """How many statements of the function bind ``name`` (assignment, augmented, for-target, with, ...)."""
    count = 0
    for node in ast.walk(ast.Module(list(body), [])):
        targets = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign, ast.For, ast.withitem, ast.NamedExpr)):
            targets = [getattr(node, "target", None) or getattr(node, "optional_vars", None)]
        for t in targets:
            if t is not None and any(isinstance(s, ast.Name) and s.id == name and isinstance(s.ctx, ast.Store)
                                     for s in ast.walk(t)):
                count += 1
    return count


def _rewrite_source(py_func: Callable, shape: tuple[int, ...]) -> tuple[str, str] | None:
    """``(source, name)`` of the rewritten function (flat buffer for a value of ``shape``), or None."""
    try:
        src = textwrap.dedent(inspect.getsource(py_func))
    except (OSError, TypeError):
        return None
    try:
        tree = ast.parse(src)
    except SyntaxError:
        return None
    if len(tree.body) != 1 or not isinstance(tree.body[0], ast.FunctionDef):
        return None
    fn = tree.body[0]
    a = fn.args
    if a.vararg or a.kwarg or a.kwonlyargs or a.defaults or a.posonlyargs:
        return None
    g = py_func.__globals__
    np_names = {k for k, v in g.items() if v is np}
    if not np_names:
        return None
    body = list(fn.body)
    alloc_name, fill = None, None
    for k, st in enumerate(body):
        if (isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name)
                and isinstance(st.value, ast.Call) and _np_attr(st.value.func, np_names) in _ALLOC_CALLS
                and len(st.value.args) == 1 and _float_dtype_only(st.value, np_names)):
            alloc_name = st.targets[0].id
            if _rebinds(body, alloc_name) != 1:
                return None
            fill = _ALLOC_CALLS[_np_attr(st.value.func, np_names)]
            new = [ast.Assign([ast.Name(alloc_name, ast.Store())], ast.Name(_OUT, ast.Load()))]
            if fill is not None:
                new.append(ast.Expr(ast.Call(ast.Attribute(ast.Name(_OUT, ast.Load()), "fill", ast.Load()),
                                             [ast.Constant(float(fill))], [])))
            body[k:k + 1] = new
            break
    rw = _Rewriter(np_names, alloc_name, tuple(shape))
    new_body = []
    for st in body:
        res = rw.visit(st)
        new_body.extend(res if isinstance(res, list) else [res])
    if alloc_name is not None and len(shape) > 1 and rw.ok:
        # the buffer is flat: rewrite element access of the array; any other use is not handled
        fl = _Flatten(alloc_name, tuple(shape))
        out = []
        try:
            for st in new_body:
                if (isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name)
                        and st.targets[0].id == alloc_name):
                    out.append(st)
                    continue
                out.append(fl.visit(st))
        except _NotHandled:
            return None
        new_body = out
    if not rw.ok or rw.n_returns == 0 or any(arg.arg == _OUT for arg in a.args):
        return None
    fn.body = new_body
    fn.decorator_list = []
    fn.name = f"{fn.name}__into"
    fn.args.args.append(ast.arg(_OUT))
    ast.fix_missing_locations(tree)
    return ast.unparse(tree), fn.name


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.allclose(a, b, rtol=1e-13, atol=0.0, equal_nan=True)


def into_variant(disp: CPUDispatcher, probes: Sequence[tuple], ref_shape: tuple[int, ...]) -> CPUDispatcher | None:
    """``f(*args, out)`` writing ``f(*args).ravel()`` into the flat buffer ``out``, or None.

    Parameters
    ----------
    disp : numba dispatcher
        The user's compiled function.
    probes : sequence of argument tuples
        Points at which the variant must return what ``disp`` returns (to
        relative 1e-13); at least one. Points where ``disp`` itself raises are
        skipped.
    ref_shape : tuple of int
        Shape of ``disp``'s value; the caller passes a flat buffer of that
        many elements, filled in row-major order (a reshaped view would cost
        more than the allocation it replaces in numba).

    Returns
    -------
    numba dispatcher or None
        None if the source cannot be rewritten (see the module docstring),
        does not compile, or disagrees with ``disp`` at a probe.
    """
    py = getattr(disp, "py_func", None)
    if py is None or len(ref_shape) not in (1, 2, 3):
        return None
    res = _rewrite_source(py, tuple(ref_shape))
    if res is None:
        return None
    src, name = res
    ns = dict(py.__globals__)
    code = py.__code__
    if code.co_freevars:
        for var, cell in zip(code.co_freevars, py.__closure__ or ()):
            try:
                ns[var] = cell.cell_contents
            except ValueError:          # unbound cell
                return None
    try:
        tree = ast.parse(src)
    except SyntaxError:
        return None
    used = {nd.id for nd in ast.walk(tree) if isinstance(nd, ast.Name)}
    key_globals = {k: ns[k] for k in sorted(used) if k in ns and k != name}
    opts = {k: v for k, v in getattr(disp, "targetoptions", {}).items() if k not in ("cache", "nopython", "boundscheck")}
    shape = tuple(ref_shape)
    # Without reference counting if it compiles so: a function that allocates nothing has nothing to
    # count, and the count costs two atomic calls per array argument per call. If the body calls other
    # compiled functions, a counted compile goes first: compiled first from uncounted code they would
    # inherit that and, if they allocate, fail and be left unusable for the rest of the process.
    calls_compiled = any(isinstance(ns.get(nd), CPUDispatcher) for nd in used)

    def compiled(**flags):
        # from a file keyed by content (one per counting setting), so numba's disk cache keeps the compile
        text = f"{src}\n# _nrt = {flags.get('_nrt', True)} {sorted(opts.items())!r}\n"
        path = generated_file(text, key_globals)
        env = dict(ns)
        try:
            exec(compile(text, path or f"<powerbalance into-variant of {py.__qualname__}>", "exec"), env)
            var = njit(**opts, **flags, **({"cache": True} if path else {}))(distinct_name(env[name], text, path))
            return var if _check(disp, var, probes, shape) else None
        except Exception:
            return None

    counted = compiled() if calls_compiled else None
    if calls_compiled and counted is None:
        return None
    return compiled(_nrt=False) or counted or compiled()


def _check(disp, var, probes, shape) -> bool:
    """True if ``var`` agrees with ``disp`` at the probes (at least one where ``disp`` does not raise)."""
    checked = 0
    for args in probes:
        try:
            ref = disp(*[np.copy(x) if isinstance(x, np.ndarray) else x for x in args])
        except Exception:
            continue
        buf = np.full(int(np.prod(shape)), np.nan)
        try:
            var(*[np.copy(x) if isinstance(x, np.ndarray) else x for x in args], buf)
        except Exception:
            return False
        if np.shape(ref) != shape or not _same(np.ravel(ref), buf):
            return False
        checked += 1
    return checked > 0
