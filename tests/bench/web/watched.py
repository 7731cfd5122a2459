"""A command in its own process whose every printed line is kept with when it arrived: the tests that
run a page's server or a station as an operator would (a real SIGINT, a real terminal)."""

from __future__ import annotations

import re
import subprocess
import threading
import time
from typing import Any

import pytest

WAIT_S = 120.0  # a ceiling for a loaded machine, never a timing assertion


class Watched:
    def __init__(self, argv: list[str], **popen: Any) -> None:
        popen.setdefault("stdin", subprocess.DEVNULL)
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def wait_line(self, pattern: str, timeout_s: float = WAIT_S) -> tuple[float, re.Match[str]]:
        """The first line matching ``pattern``: when it arrived, and the match."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for at, line in list(self.lines):
                if m := re.search(pattern, line):
                    return at, m
            if self.proc.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.02)
        pytest.fail(f"{self.proc.args[1:4]} never printed /{pattern}/; it printed:\n{self.text()}")

    def wait_for(self, pattern: str) -> re.Match[str]:
        return self.wait_line(pattern)[1]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
