"""The kill harness: run a compass-bench command in a child process and stop it at its N-th progress
event (bench/common/progress.py: COMPASS_KILL_AT_EVENT, COMPASS_KILL_SIGNAL, COMPASS_PROGRESS_TRACE)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence


def run_command(argv: Sequence[str], env: dict[str, str] | None = None, timeout_s: float = 300.0
                ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *argv], capture_output=True, text=True,
                          timeout=timeout_s, env={**os.environ, **(env or {})})


def count_events(argv: Sequence[str]) -> int:
    """How many progress events the command has when it runs to the end (it does run: side effects)."""
    done = run_command(argv, {"COMPASS_PROGRESS_TRACE": "1"})
    return sum(1 for line in done.stderr.splitlines() if line.startswith("progress-event "))


def run_killed(argv: Sequence[str], event: int, signal_name: str = "INT") -> subprocess.CompletedProcess[str]:
    """The command, sent SIG<signal_name> (Ctrl-C by default) at its ``event``-th progress event."""
    return run_command(argv, {"COMPASS_KILL_AT_EVENT": str(event), "COMPASS_KILL_SIGNAL": signal_name})
