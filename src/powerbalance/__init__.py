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

from .consistency import PowerBalanceMismatchWarning, check_power_balance
from .control import CertaintyEquivalentController
from .estimators import AbstractEstimator, GDEstimator, GradientEstimator
from .filters import LTIFilter, first_order
from .linalg import adjugate
from .model import Plant, PowerBalance
from .regression import PBEP, SampledRegression, StandardLRE
from .results import SimulationResult
from .simulate import ClosedLoop, simulate
from .warmup import warmup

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
              "default_filter": "identification", "filter_bank": "filterbank",
              # studies at scale (issue 12): xarray, dask and tqdm imported on first use
              "sweep": "sweeps", "load_sweep": "sweeps", "sweep_figures": "sweeps", "SweepSpec": "sweeps",
              "SweepError": "sweeps", "SpecError": "sweeps",
              # real robots (issue 13): Pinocchio imported on first use
              "robot_model": "robots",
              # dynamic certainty-equivalent controllers (remark P1) and QSR supply rates (remark P2), issue 13
              "DynamicController": "control",
              "qsr_supply": "model",
              "QSRSupply": "model"}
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
from .diagnostics import (StallCriterion, StalledEstimatorWarning, StallReport, check_stall,  # noqa: E402
                          detect_stall, excitation)
from .estimators import (Box, ConvexSet, DREMEstimator, IVLSDEstimator, LSDEstimator,  # noqa: E402
                         MixingEstimator, NormalizedGDEstimator)
from .noise import BandLimitedNoise  # noqa: E402

__all__ += ["BandLimitedNoise", "Box", "ConvexSet", "DREMEstimator", "IVLSDEstimator", "LSDEstimator", "MixingEstimator",
            "NormalizedGDEstimator", "StallCriterion", "StallReport", "StalledEstimatorWarning", "check_stall",
            "detect_stall", "excitation"]

# Open-loop identification experiments (issue 9): a prescribed input in place of the controller.
from .inputs import OpenLoop, multisine  # noqa: E402

__all__ += ["OpenLoop", "multisine"]
