"""The compiled closed-loop engine (``engine="fast"``): see :mod:`powerbalance.compiled`."""

from __future__ import annotations

from .compiled import RODAS4, RODAS5P, ROS34PW2, FastCompileError, simulate_fast

__all__ = ["FastCompileError", "simulate_fast", "ROS34PW2", "RODAS4", "RODAS5P"]
