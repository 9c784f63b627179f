"""Symbolic front-end (issue 3): physics in sympy -> checked A3 separation, compiled core objects.

* :mod:`.model`       :class:`DissipativeModel` (A2, A3, eq. (calg), P9, P10; Plant, PBEP, A6 standard LRE)
* :mod:`.forms`       its derived forms: :class:`Separation` (A3), :class:`CombinedSeparation` (P10),
  :class:`StandardParameterisation` (A6); :mod:`.errors` its errors
* :mod:`.declarations`, :mod:`.checks`, :mod:`.terms`, :mod:`.standard`   what the model delegates: the checks
  of its input and of A2 (eq. (powbal)), the separation of its terms, the derivation of A6
* :mod:`.separation`  automatic separation ``phi^T G(theta) + b`` with minimal ``p``
* :mod:`.frontends`   port-Hamiltonian (remark P7) and Euler-Lagrange models
* :mod:`.monotone`    assumption A4: search for ``T``, ``P`` and a certificate (:mod:`.certify`, on the
  interval arithmetic of :mod:`.intervals`)
* :mod:`.codegen`     CSE + numba compilation of the derived functions

Importing this package imports sympy; ``import powerbalance`` does not (the
names are re-exported lazily).
"""

from .codegen import CompileInfo, compile_function, count_ops_cse
from .frontends import EulerLagrangeModel, PortHamiltonianModel, euler_lagrange, port_hamiltonian
from .model import (AssumptionA6Error, CombinedSeparation, DissipativeModel, DissipativityWarning,
                    ModelDefinitionError, PowerBalanceError, Separation, StandardParameterisation)
from .monotone import MonotoneResult, MonotonicityError, check_monotone
from .separation import SeparationError

__all__ = [
    "AssumptionA6Error", "CombinedSeparation", "CompileInfo", "DissipativeModel", "DissipativityWarning",
    "EulerLagrangeModel", "ModelDefinitionError", "MonotoneResult", "MonotonicityError", "PortHamiltonianModel",
    "PowerBalanceError", "Separation", "SeparationError", "StandardParameterisation", "check_monotone",
    "compile_function", "count_ops_cse", "euler_lagrange", "port_hamiltonian",
]
