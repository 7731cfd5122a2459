"""The compass-bench command line as a package: context (shared), command modules, app (the parser).

`bench.launch:main` is the installed entry point (it loads `bench.cli.app.main`, so that a Ctrl-C
while loading is an interrupt, not a traceback); `python -m bench`, `python -m bench.cli` and
`compass-bench` are one program. Imports run one way: app -> command modules -> context.
"""

from __future__ import annotations

import os

# The command line's numerics are small matrices (12,000 x 9 at most): BLAS worker threads only contend
# for the cores, and on a busy 2-core machine they made a 12,000-row fit three times slower
# (benchmarks/robustness.py). Set before numpy loads; a user's own setting wins.
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

from .app import build_parser, main  # noqa: E402
from .context import (  # noqa: E402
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

__all__ = ["EXIT_DEVICE", "EXIT_INTERNAL", "EXIT_LINK", "EXIT_OK", "EXIT_PROTOCOL", "EXIT_TIMEOUT", "EXIT_USAGE",
           "UsageError", "build_parser", "main", "open_port"]
