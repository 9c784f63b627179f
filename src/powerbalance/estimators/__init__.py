"""Parameter estimators: G+D (Lemma 1) and the gradient estimator (eq. (graest))."""

from .base import AbstractEstimator, BatchResult
from .gd import GDEstimator
from .gradient import GradientEstimator

__all__ = ["AbstractEstimator", "BatchResult", "GDEstimator", "GradientEstimator"]
