"""Leave a board the way real use leaves it, then run the shipped board suite (tests/board) against it.

Issue 30: the suite (and the conformance checker) must start from PROTOCOL.md §9.2's starting state
without a RESET, however the board was left: after ``heading --count N`` (the feedback loop's
compensation currents stay set), a ``stream`` whose host was interrupted (SIGINT) or killed
(SIGKILL: the board keeps streaming, its currents set), a station run.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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


class HeadingControl:
    """A control endpoint of PROTOCOL.md §8's lines (``ping``, ``set heading_deg DEG``, ``get heading_deg``) for a
    board that is turned another way (the C host build's stdin, the Cortex-M3's console), so that
    ``compass-bench mock --grbl-for`` turns it as it turns a simulator: a station can run on it."""

    def __init__(self, turn: Callable[[float], None], heading_deg: float = 0.0) -> None:
        self._turn = turn
        self.heading_deg = heading_deg
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return  # closed
            with client, client.makefile("rw", encoding="utf-8", newline="\n") as lines:
                for line in lines:
                    lines.write(self._answer(line.split()) + "\n")
                    lines.flush()

    def _answer(self, words: list[str]) -> str:
        if words == ["ping"]:
            return "ok pong"
        if words == ["get", "heading_deg"]:
            return f"ok {self.heading_deg!r}"
        if len(words) == 3 and words[:2] == ["set", "heading_deg"]:
            self.heading_deg = float(words[2])
            self._turn(self.heading_deg)
            return "ok"
        return f"error unknown command {' '.join(words)!r}"

    def close(self) -> None:
        self._listener.close()


def station_run(port: str, control: str, out: Path, *, steps: int) -> None:
    """A station run (:func:`station_calibrate`) on the board at ``port``, turned by ``mock --grbl-for control`` (a
    fast table: 3600 deg/s)."""
    from tests.bench.cli.test_cli import mock_process
    with mock_process("--grbl-for", control, "--grbl-speed", "3600", "--grbl-accel", "36000") as lines:
        station_calibrate(port, lines[0], out, steps=steps)


def station_calibrate(port: str, grbl: str, out: Path, *, steps: int) -> None:
    """``calibrate`` to PASS on the board at ``port`` and the GRBL table at ``grbl`` (a continuous capture of
    ``steps``; reports and results database in ``out``): the board is left as a station leaves it (its
    calibration written, compensation currents and polarity as the last measurement set them)."""
    done = compass_bench("calibrate", "--port", port, "--stage", f"grbl:{grbl}", "--out", str(out), "--db",
                         f"sqlite:///{out / 'results.sqlite'}", "--steps", str(steps), "--capture", "continuous",
                         "--json", timeout_s=300)
    verdict = json.loads(done.stdout[done.stdout.index("{"):])["verdict"]
    assert verdict == "PASS", done.stdout[-2000:]


@contextmanager
def turned_by(turn: Callable[[float], None]) -> Iterator[str]:
    """A :class:`HeadingControl` for ``turn``; yields its address (HOST:PORT) for ``mock --grbl-for``."""
    control = HeadingControl(turn)
    try:
        yield control.address
    finally:
        control.close()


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
