"""Leave a board the way real use leaves it, then run the shipped board suite (tests/board) against it.

Issue 30: the suite (and the conformance checker) must start from PROTOCOL.md §9.2's starting state
without a RESET, however the board was left: after ``heading --count N`` (the feedback loop's
compensation currents stay set), a ``stream`` whose host was interrupted (SIGINT) or killed
(SIGKILL: the board keeps streaming, its currents set), a station run.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def compass_bench(*argv: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """compass-bench in a child process, as a user runs it; fails loudly when it fails."""
    done = subprocess.run([sys.executable, "-m", "bench.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)
    assert done.returncode == 0, f"compass-bench {' '.join(argv)}: {done.stdout}{done.stderr}"
    return done


def heading_run(port: str, count: int = 2) -> None:
    """``heading --count N``: the feedback loop leaves its compensation currents on the board, as it should."""
    compass_bench("heading", "--port", port, "--count", str(count))


def stream_stopped_by(port: str, sig: signal.Signals) -> None:
    """A ``stream`` host sent ``sig`` at its 2nd progress event, mid-stream (SIGKILL: no clean-up at all)."""
    from tests.killharness import run_killed
    with tempfile.TemporaryDirectory(prefix="compass-stream-") as work:
        done = run_killed(["stream", "--port", port, "--seconds", "120", "--csv", str(Path(work) / "s.csv")], 2,
                          sig.name.removeprefix("SIG"))
    assert done.returncode == -sig or done.returncode in (128 + sig, 130), (done.returncode, done.stderr)


def board_suite(port: str, *pytest_args: str) -> subprocess.CompletedProcess[str]:
    """The shipped board suite against ``port`` (in a child pytest, as a user runs it)."""
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "tests/board", "--compass-port", port,
                           "-p", "no:cacheprovider", *pytest_args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def assert_suite_passes(port: str, *pytest_args: str) -> str:
    """The suite's output; fails with it unless the suite passed and ran tests."""
    result = board_suite(port, *pytest_args)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "failed" not in result.stdout and " passed" in result.stdout, result.stdout
    return result.stdout


STATE_TESTS = "not conformance"
"""The suite's tests that read levels and so depend on the state they start from (the transcripts have their own)."""
