"""``python -m powerbalance ...``: the command-line tool (same as the ``powerbalance`` script)."""

import sys

from .cli import main

sys.exit(main())
