"""powerbalance: indirect adaptive control of nonlinearly parameterised dissipative systems.

Layers, in the order data flows:

* :mod:`.model`       plant (eq. (sys)) and separable power balance (A3, eq. (calg))
* :mod:`.filters`     strictly proper stable filters F(p) (eq. (f), remark P8)
* :mod:`.regression`  PBEP (Proposition 1) and standard LRE (Proposition 2)
* :mod:`.estimators`  G+D (Lemma 1), gradient (eq. (graest)), LS+D, DREM, normalised G+D, projection
* :mod:`.diagnostics` excitation (A7) and stall detection; :mod:`.robustness` convergence/noise study
* :mod:`.control`     certainty-equivalent control (Proposition 3)
* :mod:`.simulate`    closed loop in continuous time; :mod:`.fast` compiled loop
* :mod:`.plotting`    figures (the only module importing matplotlib)
"""

import atexit as _atexit
import os as _os

from ._numba_compat import distinct_function_ids, import_numba_lean, lock_cache_writes

import_numba_lean()   # numba's first compile or cache load would import all of scipy.linalg (0.19 s; issue 11)
lock_cache_writes()   # two processes compiling into one empty numba cache can pair an index entry with the wrong code
distinct_function_ids()   # two cache entries of one name, compiled in two processes, would run one body for both

#: environment variable: "1" (or true/yes/on) skips the garbage collector's full collections at interpreter exit
ENV_FAST_EXIT = "POWERBALANCE_FAST_EXIT"


def _freeze_at_exit():
    """At interpreter exit, move the objects alive then to the garbage collector's permanent generation.

    Opt-in (``POWERBALANCE_FAST_EXIT=1``), for short processes such as the cells of a study run as separate
    commands. Why: once numba has loaded compiled code, a process holds ~110 000 objects tracked by the
    collector (numba's typing and lowering registries), and the full collections of the interpreter's
    teardown took 0.1-0.2 s of a ~1 s cold ``circuit.simulate("gd")`` (perf: ``gc_collect_main``; issue 11).
    Not the default because it changes what exit does for the user's objects too: an object that is freed
    only by those collections is then never finalized -- measured: a file written through an object in a
    reference cycle held by a module global loses its buffered data (Python flushes it without this).
    """
    import gc

    gc.freeze()


if _os.environ.get(ENV_FAST_EXIT, "").strip().lower() in ("1", "true", "yes", "on"):
    _atexit.register(_freeze_at_exit)

from .consistency import PowerBalanceMismatchWarning, check_power_balance  # noqa: E402
from .control import CertaintyEquivalentController  # noqa: E402
from .estimators import AbstractEstimator, GDEstimator, GradientEstimator  # noqa: E402
from .filters import LTIFilter, first_order  # noqa: E402
from .linalg import adjugate  # noqa: E402
from .model import Plant, PowerBalance  # noqa: E402
from .regression import PBEP, SampledRegression, StandardLRE  # noqa: E402
from .results import SimulationResult  # noqa: E402
from .simulate import ClosedLoop, simulate  # noqa: E402
from .warmup import warmup  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "AbstractEstimator", "CertaintyEquivalentController", "ClosedLoop", "GDEstimator", "GradientEstimator",
    "LTIFilter", "PBEP", "Plant", "PowerBalance", "SampledRegression", "SimulationResult", "StandardLRE", "adjugate",
    "first_order", "simulate", "warmup", "check_power_balance", "PowerBalanceMismatchWarning",
]

# Symbolic front-end (issue 3, powerbalance.symbolic). sympy is imported on first use of these names.
_SYMBOLIC = ("DissipativeModel", "check_monotone", "euler_lagrange", "port_hamiltonian", "MonotoneResult",
             "Separation", "CombinedSeparation")


# Model files (issue 9): TOML -> DissipativeModel, expressions parsed without eval; sympy imported on first use.
_MODELFILE = {"load_model": "modelfile", "ModelFileError": "modelfile", "parse_expression": "symbolic.parse",
              "ExpressionError": "symbolic.parse",
              # identification from logs (issue 9), imported on first use
              "identify": "identification", "Identification": "identification",
              "IdentificationError": "identification", "LogError": "identification",
              "ModelMismatchWarning": "identification",
              "default_filter": "identification", "filter_bank": "filterbank",
              # studies at scale (issue 12): xarray, dask and tqdm imported on first use
              "sweep": "sweeps", "load_sweep": "sweeps", "sweep_figures": "sweeps", "SweepSpec": "sweeps",
              "SweepError": "sweeps", "SpecError": "sweeps",
              # real robots (issue 13): Pinocchio imported on first use
              "robot_model": "robots",
              # dynamic certainty-equivalent controllers (remark P1) and QSR supply rates (remark P2), issue 13
              "DynamicController": "control",
              "qsr_supply": "qsr",
              "QSRSupply": "qsr"}
__all__ += list(_MODELFILE)


def __getattr__(name):
    if name in _SYMBOLIC:
        from . import symbolic

        return getattr(symbolic, name)
    if name in _MODELFILE:
        from importlib import import_module

        return getattr(import_module(f".{_MODELFILE[name]}", __name__), name)
    raise AttributeError(f"module 'powerbalance' has no attribute {name!r}")


__all__ += list(_SYMBOLIC)

# Estimators beyond G+D, parameter projection, excitation diagnostics and measurement noise (issue 4).
from .diagnostics import (DivergingEstimateWarning, StallCriterion, StalledEstimatorWarning,  # noqa: E402
                          StallReport, check_divergence, check_stall, detect_stall, excitation, regression_misfit)
from .estimators import (Box, ConvexSet, DREMEstimator, IVLSDEstimator, LSDEstimator,  # noqa: E402
                         MixingEstimator, NormalizedGDEstimator)
from .noise import BandLimitedNoise  # noqa: E402

__all__ += ["BandLimitedNoise", "Box", "ConvexSet", "DREMEstimator", "IVLSDEstimator", "LSDEstimator", "MixingEstimator",
            "NormalizedGDEstimator", "StallCriterion", "StallReport", "StalledEstimatorWarning", "check_stall",
            "detect_stall", "excitation", "DivergingEstimateWarning", "check_divergence", "regression_misfit"]

# Open-loop identification experiments (issue 9): a prescribed input in place of the controller.
from .inputs import OpenLoop, multisine  # noqa: E402

__all__ += ["OpenLoop", "multisine"]

# Solvers of the closed loop behind one interface (issue 11): simulate(..., solver=...).
from . import solvers  # noqa: E402
from .solvers import AutoSolver, CompiledSolver, ScipySolver, Solver  # noqa: E402

__all__ += ["AutoSolver", "CompiledSolver", "ScipySolver", "Solver", "solvers"]
