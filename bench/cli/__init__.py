"""The compass-bench command line as a package: context (shared), command modules, app (the parser).

`bench.cli:main` is the installed entry point; `python -m bench`, `python -m bench.cli` and
`compass-bench` are one program. Imports run one way: app -> command modules -> context.
"""

from __future__ import annotations

from .app import build_parser, main
from .context import (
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
