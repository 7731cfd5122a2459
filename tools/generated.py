"""The one way the tools write a generated file: regenerate it, or with --check say that it drifted."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path


def run(argv: list[str] | None, description: str, files: dict[Path, Callable[[], str]], command: str) -> int:
    """Write each file from its maker, or with ``--check`` return 1 naming the files that differ."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when a file is out of date")
    args = parser.parse_args(argv)
    stale = []
    for path, make in files.items():
        text = make()
        if args.check:
            if not path.exists() or path.read_text(encoding="utf-8") != text:
                stale.append(path.name)
        else:
            path.write_text(text, encoding="utf-8")
    if stale:
        print(f"out of date: {', '.join(stale)}: run python -m {command}", file=sys.stderr)
        return 1
    return 0
