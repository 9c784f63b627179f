"""The errors and the warning of the symbolic model: a bad definition, eq. (powbal) or A6 failing, S or d negative."""

from __future__ import annotations

__all__ = ["ModelDefinitionError", "PowerBalanceError", "AssumptionA6Error", "DissipativityWarning"]


class ModelDefinitionError(ValueError):
    """The symbols or expressions given to a symbolic model are inconsistent."""


class PowerBalanceError(ValueError):
    """``dS/dt = -d + s`` (eq. (powbal)) does not hold along the given dynamics."""


class AssumptionA6Error(ValueError):
    """The dynamics do not admit the linear parameterisation of assumption A6 (eq. (linparsys))."""


class DissipativityWarning(UserWarning):
    """A storage or dissipation function took a negative value on the sample (A2 needs S, d >= 0)."""
