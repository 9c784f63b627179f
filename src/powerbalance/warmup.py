"""Compile the compiled engine's driver now (``powerbalance warmup``, ``python -m powerbalance.warmup``).

The driver is compiled once per machine and installation and then loaded
from numba's disk cache (:mod:`powerbalance.compiled.warm`). This runs a
short compiled closed loop of the paper's circuit (§5.2) so that it is
compiled; ``simulate(engine="auto")`` starts it in the background on its
own when it finds the driver missing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

__all__ = ["warmup"]


def warmup(verbose: bool = False) -> float:
    """Compile (or load) the compiled engine's driver; returns the seconds it took.

    Runs 0.1 s of the §5.2 loop with G+D on ``engine="fast"``, which compiles
    the driver into numba's disk cache and marks it ready for
    ``simulate(engine="auto")``.
    """
    from .compiled import warm
    from .examples import circuit

    t0 = time.perf_counter()
    if verbose:
        ready = warm.driver_ready()
        print("compiled driver: " + ("cached, loading" if ready else "compiling (40-60 s, once per installation)"),
              file=sys.stderr, flush=True)
    circuit.simulate("gd", engine="fast", t_final=0.1)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="powerbalance warmup", description=__doc__.splitlines()[0])
    parser.add_argument("--quiet", action="store_true", help="no messages (the background warm-up)")
    parser.add_argument("--lock", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quiet and hasattr(os, "nice"):
        os.nice(10)
    try:
        seconds = warmup(verbose=not args.quiet)
    finally:
        if args.lock:
            try:
                os.unlink(args.lock)
            except OSError:
                pass
    if not args.quiet:
        print(f"compiled driver ready ({seconds:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
