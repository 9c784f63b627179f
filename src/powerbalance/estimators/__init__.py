"""Parameter estimators.

* :class:`GDEstimator` -- G+D of Lemma 1 (the paper's);
* :class:`LSDEstimator` -- least-squares first stage + the same mixing and second stage;
* :class:`IVLSDEstimator` -- LS+D with instruments from an auxiliary model of the loop (noise-aware);
* :class:`DREMEstimator` -- DREM with the Kreisselmeier extension + the same second stage;
* :class:`NormalizedGDEstimator` -- G+D with a normalised-gradient first stage;
* :class:`GradientEstimator` -- gradient on a linear regression, eq. (graest).

The mixing estimators share :class:`MixingEstimator` (second stage, projection
onto a :class:`Box` or any :class:`ConvexSet`); every estimator offers the
compiled-step protocol of :mod:`.base`.
"""

from .base import AbstractEstimator, BatchResult
from .drem import DREMEstimator
from .gd import GDEstimator, NormalizedGDEstimator
from .gradient import GradientEstimator
from .ivlsd import IVLSDEstimator
from .lsd import LSDEstimator
from .mixing import CompileFallbackWarning, MixingEstimator
from .projection import Box, ConvexSet

__all__ = ["AbstractEstimator", "BatchResult", "Box", "CompileFallbackWarning", "ConvexSet", "DREMEstimator",
           "GDEstimator", "GradientEstimator", "IVLSDEstimator", "LSDEstimator", "MixingEstimator",
           "NormalizedGDEstimator"]
