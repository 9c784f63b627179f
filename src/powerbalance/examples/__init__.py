"""The paper's examples as library modules: §5.1 (:mod:`.ph_lti`) and §5.2 (:mod:`.circuit`).

Each example module is imported on first use (``from powerbalance.examples import circuit`` imports the
circuit alone): building an example's plant checks its numba-compiled maps, which loads them from numba's
cache (measured ~50 ms for §5.1's six maps, issue 11). :data:`EXAMPLES` maps the names to the modules and
imports a module when it is looked up.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import import_module

__all__ = ["circuit", "ph_lti", "EXAMPLES"]

_MODULES = {"circuit": "circuit", "ph": "ph_lti"}


class _Examples(Mapping):
    """``{"circuit": circuit, "ph": ph_lti}``, each module imported when it is looked up."""

    def __getitem__(self, name):
        return import_module(f".{_MODULES[name]}", __name__)

    def __contains__(self, name):           # a membership test imports nothing
        return name in _MODULES

    def __iter__(self):
        return iter(_MODULES)

    def __len__(self):
        return len(_MODULES)

    def __repr__(self):
        return f"EXAMPLES({', '.join(f'{k!r}: {__name__}.{v}' for k, v in _MODULES.items())})"


EXAMPLES = _Examples()


def __getattr__(name):
    if name in ("circuit", "ph_lti"):
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | {"circuit", "ph_lti"})
