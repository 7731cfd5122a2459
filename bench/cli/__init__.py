"""The compass-bench command line as a package: context (shared), command modules, app (the parser).

`bench.cli.launch:main` is the installed entry point (it loads `bench.cli.app.main`, so that a Ctrl-C
while loading is an interrupt, not a traceback); `python -m bench`, `python -m bench.cli` and
`compass-bench` are one program. Imports run one way: app -> command modules -> context.
The names below load on first use, so that `bench.cli.launch` stays light.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

# The command line's numerics are small matrices (12,000 x 9 at most): BLAS worker threads only contend
# for the cores, and on a busy 2-core machine they made a 12,000-row fit three times slower
# (benchmarks/robustness.py). Set before numpy loads; a user's own setting wins.
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

if TYPE_CHECKING:  # what the names below are, for the type checker; at run time they load on first use
    from bench.cli.app import build_parser, main
    from bench.cli.context import (
        EXIT_DEVICE,
        EXIT_INTERNAL,
        EXIT_LINK,
        EXIT_OK,
        EXIT_PROTOCOL,
        EXIT_TIMEOUT,
        EXIT_USAGE,
        UsageError,
        open_port,
    )

_NAMES = {
    "build_parser": "bench.cli.app", "main": "bench.cli.app",
    "EXIT_DEVICE": "bench.cli.context", "EXIT_INTERNAL": "bench.cli.context", "EXIT_LINK": "bench.cli.context",
    "EXIT_OK": "bench.cli.context", "EXIT_PROTOCOL": "bench.cli.context", "EXIT_TIMEOUT": "bench.cli.context",
    "EXIT_USAGE": "bench.cli.context", "UsageError": "bench.cli.context", "open_port": "bench.cli.context",
}
__all__ = ["EXIT_DEVICE", "EXIT_INTERNAL", "EXIT_LINK", "EXIT_OK", "EXIT_PROTOCOL", "EXIT_TIMEOUT", "EXIT_USAGE",
           "UsageError", "build_parser", "main", "open_port"]


def __getattr__(name: str) -> object:
    """Load the command line's public names on first use (PEP 562)."""
    if name not in _NAMES:
        raise AttributeError(f"module 'bench.cli' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_NAMES[name]), name)
