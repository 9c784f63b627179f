"""Identification from measured logs: PBEP least squares, instrumental variables, output error.

* :mod:`.data`        reading and checking a log (columns, rows, stamps)
* :mod:`.problem`     what a model provides for identification (vectorised regressors, ``G``, kernels)
* :mod:`.simulation`  compiled simulation with forward sensitivities
* :mod:`.methods`     the estimators (LS, IV, second stage, output error)
* :mod:`.core`        :func:`identify`, the pipeline
* :mod:`.result`      :class:`Identification`
"""

from .core import default_filter, identify
from .data import LogData, LogError, read_log
from .methods import IdentificationError, ModelMismatchWarning
from .result import Identification

__all__ = ["Identification", "IdentificationError", "LogData", "LogError", "ModelMismatchWarning", "default_filter", "identify",
           "read_log"]
