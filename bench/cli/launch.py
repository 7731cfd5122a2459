"""The installed `compass-bench` entry point, kept free of heavy imports.

Loading the command line (numpy, the drivers, the simulator's registration) takes a second or
two on a busy machine. A Ctrl-C in that time used to end in a traceback from the import; here it
ends as any other interrupt does: one line and exit 130, with nothing opened and nothing done.
"""

from __future__ import annotations

import sys

from bench.station.outcome import EXIT_ABORTED  # light: the standard library only


def main() -> int:
    """Load the command line, then run it; an interrupt while loading is an interrupt, not a crash."""
    try:
        from bench.cli.app import main as run
    except KeyboardInterrupt:
        print("\ncompass-bench: interrupted while starting; no board was opened", file=sys.stderr)
        return EXIT_ABORTED
    return run()
