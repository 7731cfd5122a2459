"""The board suite pointed at a board that is not there (issue 32): one line saying so and exit 4
(pytest's usage error), not one traceback per test."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _suite(port: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "tests/board", "--compass-port", port, "-q",
                           "-p", "no:cacheprovider"], cwd=REPO, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("kind", ["no such device", "nothing answers"])
def test_the_board_suite_without_a_board_says_so_in_one_line(kind: str) -> None:
    if kind == "no such device":
        port, keep = "/dev/ttyNOPE-32", None
    else:  # a pseudo-terminal with nobody on the other side: opens, but no board answers
        keep, slave = os.openpty()
        port = os.ttyname(slave)
    try:
        done = _suite(port)
    finally:
        if keep is not None:
            os.close(keep)
            os.close(slave)
    out = done.stdout + done.stderr
    assert done.returncode == pytest.ExitCode.USAGE_ERROR, out
    lines = [line for line in out.splitlines() if "cannot be opened" in line]
    assert len(lines) == 1 and port in lines[0], out
    assert "Traceback" not in out and "ERROR at setup" not in out, out
    assert "passed" not in out and "failed" not in out, out
