"""SIGKILL at random progress events (issue 18): every output is absent, the old file, or whole.

The kill harness is bench/common/progress.py's: COMPASS_PROGRESS_TRACE=1 lists a command's progress
events (the output writer counts one just before each rename), COMPASS_KILL_AT_EVENT=N with
COMPASS_KILL_SIGNAL=KILL kills the process at its N-th. Each command is run once to count its
events, then killed 5 times at events drawn at random (a fixed seed, printed on failure), half of
the time over old files that must survive whole. Temporary files (``.NAME.*.tmp``) a kill leaves
in a folder are not outputs and are not looked at.
"""

from __future__ import annotations

import json
import random
import sqlite3
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.bad_input_cases import capture_file
from tests.killharness import count_events, run_forked

KILLS_PER_COMMAND = 5
OLD = b"old content, not to be lost\n"
SEED = 18
# capture and calibrate run on simulated time (host and board on one clock in the child): the kill points are
# progress events, so the runs are the same, and the turns cost no real time. The stream keeps real time: its
# .partial is flushed by the wall clock, which is what a kill of it tests.
SIMULATED_TIME = "simulated_time=true"


def _run(argv: list[str], cwd: Path, env_extra: dict[str, str]) -> subprocess.CompletedProcess:
    """The command in a child process, a fork of this one (the command line imported already: no interpreter
    start per kill), in ``cwd``, killed by the real signal at its event."""
    return run_forked(argv, env_extra, timeout_s=300, cwd=cwd)


def _count_events(argv: list[str], cwd: Path) -> int:
    """The events of one whole run, in process (so the forks find its imports done); it must succeed."""
    return count_events(argv, forked=True, cwd=cwd)


def _csv_whole(data: bytes, rows: int | None = None) -> bool:
    text = data.decode("utf-8")
    lines = [line for line in text.splitlines() if not line.startswith("#")]  # "# key: value" metadata first
    return (text.endswith("\n") and len(lines) >= 2 and len({line.count(",") for line in lines}) == 1
            and (rows is None or len(lines) == rows + 1))


def _png_whole(data: bytes) -> bool:
    return data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82")


def _json_whole(data: bytes) -> bool:
    try:
        return isinstance(json.loads(data), dict)
    except ValueError:
        return False


def _html_whole(data: bytes) -> bool:
    return data.startswith(b"<!doctype html>") and data.rstrip().endswith(b"</html>")


def _judge(path: Path, whole: Callable[[bytes], bool], old: bool) -> str:
    """'absent', 'old' or 'whole'; anything else fails the test."""
    if not path.exists():
        return "absent"
    data = path.read_bytes()
    if old and data == OLD:
        return "old"
    assert whole(data), f"{path} is neither absent, the old file, nor whole: {data[:80]!r} ... {data[-80:]!r}"
    return "whole"


def _kills(events: int, rng: random.Random, kills: int = KILLS_PER_COMMAND) -> list[int]:
    """``kills`` events drawn at random (with replacement: a command with few events is still killed that
    often)."""
    return sorted(rng.randint(1, events) for _ in range(kills))


def _killed(argv: list[str], cwd: Path, at: int) -> int:
    """Run until killed at event ``at``; a run with fewer events this time (a stream's events follow the
    clock) finishes, and is run again to be killed at an earlier event. Returns the event killed at."""
    while True:
        proc = _run(argv, cwd, {"COMPASS_KILL_AT_EVENT": str(at), "COMPASS_KILL_SIGNAL": "KILL"})
        if proc.returncode == -9:
            return at
        assert proc.returncode == 0 and at > 1, (at, proc.returncode, proc.stderr[-500:])
        at = max(1, at // 2)


def _prepare(folder: Path, names: list[str], old: bool) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if old:
        for name in names:
            (folder / name).write_bytes(OLD)


def test_capture_killed_anywhere(tmp_path) -> None:
    rng = random.Random(SEED)
    argv = ["capture", "--port", f"mock://?profile=typical&seed=4&{SIMULATED_TIME}", "--stage", "mock", "--csv",
            "c.csv", "--steps", "24"]
    (tmp_path / "count").mkdir()
    events = _count_events(argv, tmp_path / "count")
    seen = set()
    for i, at in enumerate(_kills(events, rng)):
        here = tmp_path / f"k{i}"
        _prepare(here, ["c.csv", "c.png"], old=i % 2 == 0)
        _killed(argv, here, at)
        seen.add((_judge(here / "c.csv", lambda d: _csv_whole(d, 24), i % 2 == 0),
                  _judge(here / "c.png", _png_whole, i % 2 == 0)))
    assert seen, f"events {events}"


@pytest.mark.parametrize("kills", [3, pytest.param(KILLS_PER_COMMAND, marks=pytest.mark.slow)])
def test_stream_killed_anywhere(tmp_path, kills: int) -> None:
    """Three kills of a 3 s stream in the default run, five in the slow tier."""
    rng = random.Random(SEED + 1)
    argv = ["stream", "--port", "mock://?profile=typical", "--seconds", "3", "--csv", "k.csv"]
    (tmp_path / "count").mkdir()
    events = _count_events(argv, tmp_path / "count")
    partial_lines = 0
    for i, at in enumerate(_kills(events, rng, kills)):
        here = tmp_path / f"k{i}"
        _prepare(here, ["k.csv"], old=i % 2 == 0)
        _killed(argv, here, at)
        _judge(here / "k.csv", _csv_whole, i % 2 == 0)
        partial = here / "k.csv.partial"
        if partial.exists() and partial.stat().st_size:
            data = partial.read_bytes()
            lines = [line for line in data.decode("utf-8").splitlines() if not line.startswith("#")]  # metadata
            assert data.endswith(b"\n") and lines[0].startswith("counter,"), data[-200:]
            assert len({line.count(",") for line in lines}) == 1, "a torn line in the .partial"
            partial_lines += len(lines) - 1
    assert partial_lines > 0, "no kill left samples in the .partial: the stream never flushed while running"


def test_fit_killed_anywhere(tmp_path) -> None:
    rng = random.Random(SEED + 2)
    capture_file(tmp_path)
    argv = ["fit", str(tmp_path / "capture.csv"), "--out", "cal.json"]
    (tmp_path / "count").mkdir()
    events = _count_events(argv, tmp_path / "count")
    assert events >= 3
    for i, at in enumerate(_kills(events, rng)):
        here = tmp_path / f"k{i}"
        _prepare(here, ["cal.json"], old=i % 2 == 0)
        _killed(argv, here, at)
        _judge(here / "cal.json", _json_whole, i % 2 == 0)


@pytest.mark.parametrize("boards, kills", [(1, 3), pytest.param(2, KILLS_PER_COMMAND, marks=pytest.mark.slow)])
def test_calibrate_killed_anywhere(tmp_path, boards: int, kills: int) -> None:
    """One board killed three times in the default run; two boards (the second's records over the first's)
    killed five times in the slow tier."""
    rng = random.Random(SEED + 3)
    argv = ["calibrate", "--port", f"mock://?profile=typical&{SIMULATED_TIME}", "--stage", "mock", "--boards",
            str(boards), "--db", "sqlite:///r.sqlite", "--out", "reports"]
    count = tmp_path / "count"
    count.mkdir()
    events = _count_events(argv, count)
    for i, at in enumerate(_kills(events, rng, kills)):
        here = tmp_path / f"k{i}"
        here.mkdir()
        old_runs = 0
        if i % 2 == 0:  # over an earlier station's database and reports
            (here / "r.sqlite").write_bytes((count / "r.sqlite").read_bytes())
            (here / "reports").mkdir()
            for report in (count / "reports").iterdir():
                (here / "reports" / report.name).write_bytes(report.read_bytes())
            old_runs = boards
        _killed(argv, here, at)
        reports = here / "reports"
        for path in sorted(reports.iterdir()) if reports.exists() else []:
            if path.name.startswith("."):
                continue  # a temporary file the kill left
            _judge(path, _json_whole if path.suffix == ".json" else _html_whole, False)
        if (here / "r.sqlite").exists():
            with sqlite3.connect(here / "r.sqlite") as conn:
                assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
                tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
                runs = (conn.execute("SELECT board_serial, run_uuid FROM runs WHERE complete = 1").fetchall()
                        if "runs" in tables else [])
            assert len(runs) >= old_runs
            for serial, run_uuid in runs:  # a committed run always has its report
                assert (reports / f"{serial}-{run_uuid[:8]}.html").exists(), (at, run_uuid)

