"""Status codes of the compiled loop, their messages, and the error raised for what cannot be compiled."""

from __future__ import annotations

from ..results import (
    STATUS_INTEGRATOR,
    STATUS_MAX_STEPS,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_REGRESSION_NONFINITE,
    STATUS_SINGULAR,
)

# status codes written by the compiled loop: the results' (one list for every solver)
_OK, _NONFINITE, _STEP_TOO_SMALL, _KERNEL_INPUT, _SINGULAR, _MAX_STEPS = (
    STATUS_OK, STATUS_NONFINITE, STATUS_INTEGRATOR, STATUS_REGRESSION_NONFINITE, STATUS_SINGULAR, STATUS_MAX_STEPS)
#: internal: a signal or the field at t = 0 is non-finite (``Opts.check_start``); never a result's status: the
#: caller names the signal with the Python check of ``ClosedLoop.start`` (or runs again without the check)
_START_NONFINITE = -6
_MESSAGES = {
    _OK: "The solver successfully reached the end of the integration interval.",
    _NONFINITE: "stopped: non-finite state or estimate (NaN or inf) at t = {t:.6g}; outputs end at the last finite point",
    _STEP_TOO_SMALL: "stopped: the step size fell below min_step = {hmin:.3g} at t = {t:.6g} (error control cannot be met)",
    _KERNEL_INPUT: "stopped: the regression signals (Y, Omega) became non-finite near t = {t:.6g}",
    _SINGULAR: "stopped: singular iteration matrix at t = {t:.6g}",
    _MAX_STEPS: "stopped: max_steps = {max_steps} steps taken before t_final (last t = {t:.6g})",
}


class FastCompileError(TypeError):
    """A user function (or object) cannot be compiled for ``engine="fast"``."""
