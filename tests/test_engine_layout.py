"""The compiled engine's layout stays one a newcomer can change: small modules and functions, named fields.

Issue 11's limits: no module over ~600 lines, no function over ~100 lines or ~15 parameters in the
engine (``powerbalance.compiled``); the module limit holds for the whole package too. A function's length
counts its code, not its docstring; the public :func:`~powerbalance.compiled.simulate_fast` mirrors
``simulate``'s keyword options and is held to the length limit only.
"""

from __future__ import annotations

import ast
import pathlib

import numpy as np

import powerbalance.compiled as engine
from powerbalance.compiled import layout

ROOT = pathlib.Path(engine.__file__).parent
PUBLIC = {"simulate_fast"}


def _functions():
    for path in sorted(ROOT.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None),
                                                                        ast.Constant):
                    body = body[1:]
                lines = (body[-1].end_lineno - body[0].lineno + 1) if body else 0
                a = node.args
                params = (len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None)
                          + (a.kwarg is not None))
                yield f"{path.name}:{node.lineno} {node.name}", node.name, lines, params


def test_engine_modules_are_small():
    big = {p.name: n for p in ROOT.glob("*.py") if (n := len(p.read_text().splitlines())) > 600}
    assert not big, big


def test_package_modules_are_small():
    """Every module of the package, not only the engine's, stays under the ~600-line limit."""
    package = ROOT.parent
    big = {str(p.relative_to(package)): n for p in package.rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 600}
    assert not big, big


def test_engine_functions_are_short_and_take_few_parameters():
    long_ = [f"{where}: {lines} lines" for where, _, lines, _ in _functions() if lines > 100]
    wide = [f"{where}: {params} parameters" for where, name, _, params in _functions()
            if params > 15 and name not in PUBLIC]
    assert not long_ and not wide, long_ + wide


def test_work_arrays_follow_the_named_layout(small_layout):
    """The driver's work arrays are sized from the named fields alone (a field renamed or dropped fails here)."""
    dims, opts, tab = small_layout
    P = np.arange(40.0)
    ws, fw = layout.work_arrays(np.ones(10), np.ones(12), P, dims, opts, tab, np.array([0, 1, 2]))
    na = dims.n + dims.nz + dims.ne
    assert ws.blk.a.shape == (na,) and ws.blk.U.shape == (tab.m.size, na) and ws.lin.J.shape == (na, dims.n + dims.ne + 1)
    assert ws.lin.core.tolist() == [0, 1, 8, 9]
    assert fw.col.theta_g0.tolist() == P[dims.o_est + 2 + dims.q * dims.p:][:dims.p].tolist()
    assert fw.cpl.pts_all.shape == (opts.n_pred_max + 3,)
    assert fw.hist.hist_v.shape == (3, dims.my + dims.p * dims.my)
    assert fw.rw.K.shape == (3 * dims.my, 3 * dims.my) and fw.rw.Bc.shape == (3, dims.p, dims.p + 1)
    arrays = [arr for group in (*ws, *fw) for arr in group]
    assert all(arr.flags.c_contiguous for arr in arrays)


def test_no_kernel_receives_every_work_array():
    """numba's compile time grows with the arrays a function receives: only the loop and two pieces inlined into
    it (its trial step, the pinning of the kernels' arguments) take the whole work (``ws`` and ``fw``); every
    kernel takes the groups it uses."""
    whole = sorted(name for _, name, params in _parameters() if {"ws", "fw"} <= params)
    assert whole == ["_loop", "_pins", "_trial_step"], whole


def _parameters():
    for path in sorted(ROOT.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef):
                yield path.name, node.name, {a.arg for a in node.args.args}


def test_loop_argument_types_do_not_vary_between_models(monkeypatch):
    """The loop is called through its direct entry, which does not check types: every model must hand it exactly
    the types of its one signature. With the dispatcher's check on, a differing type raises here."""
    from powerbalance.compiled import driver
    from powerbalance.examples import circuit, integral, ph_lti

    monkeypatch.setenv(driver.ENV_CHECK_TYPES, "1")
    runs = [circuit.simulate("gd", engine="fast", t_final=0.05), circuit.simulate("lsd", engine="fast", t_final=0.05),
            circuit.simulate("gradient", engine="fast", t_final=0.05),
            circuit.simulate("gd", engine="fast", t_final=0.05, dt=0.01),
            ph_lti.simulate("gd", engine="fast", t_final=0.05), integral.simulate("pi", engine="fast", t_final=0.05)]
    assert [r.status for r in runs] == [0] * len(runs), [(r.status, r.message) for r in runs]
    assert len(driver._LOOP_DISPATCHER[0].signatures) == 1
