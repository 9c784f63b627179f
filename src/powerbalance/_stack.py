"""Where a warning about a user's call points: the first frame outside the package."""

from __future__ import annotations

import os
import sys

_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep


def user_stacklevel() -> int:
    """The ``stacklevel`` that makes a ``warnings.warn`` in the caller of this function name the first frame
    outside the package: the user's line, through any number of the package's layers (``circuit.simulate`` ->
    the example -> ``simulate`` -> a check); the frame just above the caller if the whole stack is the package's.

    Python 3.12's ``skip_file_prefixes`` does this in ``warnings.warn``; this works from 3.11.
    """
    frame = sys._getframe(1)
    level = 1
    while frame.f_back is not None and os.path.abspath(frame.f_code.co_filename).startswith(_PACKAGE):
        frame = frame.f_back
        level += 1
    return level
