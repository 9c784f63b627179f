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

    Runs 0.1 s of the §5.2 loop on ``engine="fast"`` with G+D, which compiles
    the driver into numba's disk cache and marks it ready for
    ``simulate(engine="auto")``, then with the gradient scheme and LS+D (the
    README's commands: ``powerbalance reproduce`` runs G+D and the gradient
    scheme, ``"default"`` is LS+D), whose models are then cached too.
    """
    from .compiled import warm
    from .examples import circuit

    t0 = time.perf_counter()
    if verbose:
        ready = warm.driver_ready()
        print("compiled driver: " + ("cached, loading" if ready else "compiling (45-70 s, once per installation)"),
              file=sys.stderr, flush=True)
    for kind in ("gd", "gradient", "default"):
        circuit.simulate(kind, engine="fast", t_final=0.1, stall=None)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="powerbalance warmup", description=__doc__.splitlines()[0])
    parser.add_argument("--quiet", action="store_true", help="no messages (the background warm-up)")
    parser.add_argument("--lock", help=argparse.SUPPRESS)
    parser.add_argument("--nice", action="store_true", help=argparse.SUPPRESS)    # the background child
    args = parser.parse_args(argv)
    from .compiled import warm

    if args.nice and hasattr(os, "nice"):
        os.nice(10)
    failed = warm.failure_path()
    if not args.lock and os.path.exists(failed):     # the foreground command retries
        os.unlink(failed)
    reason = None
    try:
        seconds = warmup(verbose=not args.quiet)
        if not warm.driver_ready() or not os.path.exists(warm.marker_path()):
            reason = ("the driver compiled but numba could not cache it on disk (no writable cache directory: "
                      "set NUMBA_CACHE_DIR); every process compiles it again")
    except Exception as exc:  # noqa: BLE001 -- the background child must leave the reason somewhere
        import traceback

        reason = "".join(traceback.format_exception(exc))
    finally:
        if args.lock:
            try:
                os.unlink(args.lock)
            except OSError:
                pass
    if reason is not None:
        if args.lock:        # the background child: leave the reason, so later calls do not start it again
            from .io import write_atomic

            try:
                write_atomic(failed, reason.encode())
            except OSError:
                pass
        print(f"powerbalance warmup: failed: {reason}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"compiled driver ready ({seconds:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
