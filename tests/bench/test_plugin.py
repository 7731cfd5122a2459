"""The board-level suite through the pytest plugin against a separate process on a pty, as on a bench."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.bench.cli.test_cli import mock_process

ROOT = Path(__file__).resolve().parents[2]


def test_board_suite_against_a_board_on_a_serial_device() -> None:
    with mock_process("--pty", "mock://?profile=typical&seed=4") as lines:
        port = lines[0]
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "tests/board", "--compass-port", port,
                                 "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "passed" in result.stdout
    # the one test that needs the simulator's truth skips, with its reason, on a device
    assert "needs the simulator's truth" in result.stdout
