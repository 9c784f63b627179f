"""The package's layering: no import cycles, lower layers never import upper ones, matplotlib only in plotting/cli.

The graph counts every import statement, at module level or inside a function
(a lazy import is still a dependency). Layers, bottom up::

    _validation, _stack, io, linalg  <  filters, filterbank, model, estimators, control, inputs, noise, diagnostics
    <  regression  <  simulate, results  <  fast, identification, symbolic, modelfile, examples, robustness
    <  plotting  <  cli
"""

from __future__ import annotations

import ast
import pathlib

import powerbalance as pb

ROOT = pathlib.Path(pb.__file__).parent


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["powerbalance", *parts])


def _imports(path: pathlib.Path, name: str, package: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    base = name.split(".") if package else name.split(".")[:-1]
    out = set()
    for node in ast.walk(tree):       # drop `if TYPE_CHECKING:` blocks (annotations only)
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            node.body = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("powerbalance"):
                out.add(mod)
                for a in node.names:          # "from . import x" may name a submodule
                    out.add(f"{mod}.{a.name}")
            elif mod.split(".")[0] == "matplotlib":
                out.add("matplotlib")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("powerbalance"):
                    out.add(a.name)
                elif a.name.split(".")[0] == "matplotlib":
                    out.add("matplotlib")
    return out


def _graph():
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        raw = _imports(path, name, path.name == "__init__.py")
        graph[name] = {m for m in raw if m in files or m == "matplotlib"} - {name}
    return graph


def _top(name: str) -> str:
    """The layer unit: powerbalance.<first part> (a subpackage counts as one unit)."""
    parts = name.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else name


LAYER = {}
for rank, units in enumerate([
        ["_validation", "_stack", "io", "linalg", "_numba_compat", "_gencache"],
        ["filters", "filterbank", "model", "qsr", "estimators", "control", "inputs", "noise", "diagnostics", "_into",
         "consistency"],
        ["regression"],
        ["loop", "simulate", "solvers", "results", "fast", "compiled"],
        ["identification", "symbolic", "modelfile", "examples", "robustness", "sweeps", "robots",
         "pycontrol", "warmup"],
        ["plotting"],
        ["cli", "__main__"]]):
    for u in units:
        LAYER[f"powerbalance.{u}"] = rank


#: Upward imports allowed, each lazy (inside a method) and with its reason.
LAZY_CONVENIENCE = {
    ("powerbalance.results", "powerbalance.plotting"): "SimulationResult.plot() delegates to plotting",
    ("powerbalance.identification.result", "powerbalance.plotting"): "Identification.plot() delegates to plotting",
    ("powerbalance.results", "powerbalance.pycontrol"): "SimulationResult.to_control() delegates to pycontrol",
}


def test_no_cycles_between_units():
    graph = _graph()
    units = {}
    for a, deps in graph.items():
        ua = _top(a)
        if ua == "powerbalance":
            continue
        units.setdefault(ua, set()).update(_top(b) for b in deps if _top(b) not in (ua, "powerbalance"))
    cycles = []

    def visit(u, stack, seen):
        for v in units.get(u, ()):
            if v in stack:
                cycles.append(" -> ".join(stack[stack.index(v):] + [v]))
            elif v not in seen:
                seen.add(v)
                visit(v, stack + [v], seen)

    for u in units:
        visit(u, [u], {u})
    assert not cycles, "import cycles:\n" + "\n".join(sorted(set(cycles)))


def test_lower_layers_never_import_upper_ones():
    bad = []
    for a, deps in _graph().items():
        ua = _top(a)
        if ua not in LAYER:
            continue
        for b in deps:
            ub = _top(b)
            if ub in LAYER and LAYER[ub] > LAYER[ua] and (a, ub) not in LAZY_CONVENIENCE:
                bad.append(f"{a} imports {b}")
    assert not bad, "layering violations:\n" + "\n".join(sorted(bad))


def test_every_unit_has_a_layer():
    units = {_top(a) for a in _graph()} - {"powerbalance", "matplotlib"}
    assert units <= set(LAYER), f"modules without a layer: {sorted(units - set(LAYER))}"


def test_only_plotting_and_cli_import_matplotlib():
    users = sorted(a for a, deps in _graph().items() if "matplotlib" in deps)
    # powerbalance.sweeps.figures: the sweep report's figures, matplotlib imported inside sweep_figures only
    allowed = ("powerbalance.plotting", "powerbalance.cli")
    assert all(_top(a) in allowed or a == "powerbalance.sweeps.figures" for a in users), users


def test_estimators_see_only_the_bottom_layer():
    bad = [f"{a} imports {b}" for a, deps in _graph().items() if _top(a) == "powerbalance.estimators"
           for b in deps if _top(b) not in ("powerbalance.estimators", "powerbalance._validation",
                                            "powerbalance.linalg", "powerbalance.io",
                                            "powerbalance._numba_compat")]
    assert not bad, "\n".join(bad)


def test_nothing_simulate_builds_on_imports_it():
    """simulate assembles the layers and hands them to a solver: the solvers, the compiled engine and the loop
    sit below it and never import it."""
    graph = _graph()
    below = [a for a in graph if _top(a) in ("powerbalance.solvers", "powerbalance.compiled", "powerbalance.loop",
                                             "powerbalance.results")]
    assert below, "no module found below simulate"
    bad = sorted(a for a in below if "powerbalance.simulate" in graph[a])
    assert not bad, f"import simulate from below it: {bad}"
