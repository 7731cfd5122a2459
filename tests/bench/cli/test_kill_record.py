"""The record is the truth (issue 29): calibrate killed at random moments, 50 times in all (SIGINT, SIGTERM,
SIGKILL), and each time what it printed, its exit code, the results database and the board agree; after a
SIGKILL, ``results`` shows the dead run "in progress (stale)" without writing, and the next calibrate at that
fixture closes it as ABORTED, saying what the board then holds.

Each run is a forked child of this test process (the command line already imported: no interpreter start),
killed by the kill harness at its N-th progress event (bench/common/progress.py). The board is a simulated one
whose memory is a file (nvm_file), so what it holds is read afterwards by a board of its own, independently of
the run. The report's figures are left out (matplotlib's drawing is a second per run and no part of the record).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import sqlite3
import sys
from pathlib import Path

import pytest

from firmware_protocol.calibration import CalibrationRecord

SEED = 29
KILLS = [("INT", 20), ("TERM", 20), ("KILL", 10)]  # 50 in all
# README, "Exit codes": the verdict of the run once it started
EXIT_OF_VERDICT = {"PASS": 0, "MARGINAL": 0, "FAIL": 1, "ERROR": 7, "ABORTED": 130}


def _port(here: Path) -> str:
    # simulated time: the kills are at progress events, so the runs are the same; the turns cost no real time
    return f"mock://?profile=typical&seed=4&simulated_time=true&nvm_file={here / 'board.nvm'}"


def _argv(here: Path) -> list[str]:
    return ["calibrate", "--port", _port(here), "--stage", "mock", "--steps", "20", "--db",
            f"sqlite:///{here / 'r.sqlite'}", "--out", str(here / "reports"), "--json", "--station-id", "line-29"]


def _spawn(here: Path, name: str, kill_at: int = 0, signal_name: str = "INT", trace: bool = False) -> int:
    """Fork a child that runs calibrate in ``here`` (stdout, stderr into NAME.out/.err); returns its PID."""
    pid = os.fork()
    if pid:
        return pid
    code = 70
    try:
        out = open(here / f"{name}.out", "w", encoding="utf-8")  # noqa: SIM115 - the child's own stdout
        err = open(here / f"{name}.err", "w", encoding="utf-8")  # noqa: SIM115
        sys.stdout, sys.stderr = out, err
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
        from bench.common import progress
        progress._events = 0
        os.environ.pop("COMPASS_KILL_AT_EVENT", None)
        if trace:
            os.environ["COMPASS_PROGRESS_TRACE"] = "1"
        if kill_at:
            os.environ["COMPASS_KILL_AT_EVENT"] = str(kill_at)
            os.environ["COMPASS_KILL_SIGNAL"] = signal_name
        from bench.cli import main
        code = main(_argv(here))
        out.flush()
        err.flush()
    finally:
        os._exit(code)


def _wait(pid: int) -> int:
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def _board_holds(here: Path) -> bytes | None:
    """What the board's memory holds, read by a simulated board of its own (not the run's)."""
    from bench.cli.context import open_port
    with open_port(_port(here)) as board:
        stored = board.cal_read()
    return None if stored is None else stored[1]


def _rows(here: Path) -> list[dict]:
    conn = sqlite3.connect(f"file:{here / 'r.sqlite'}?mode=ro", uri=True)  # the test reads, never writes
    try:
        conn.row_factory = sqlite3.Row
        return [dict(r) for r in conn.execute("SELECT * FROM runs ORDER BY id")]
    finally:
        conn.close()


def _files_digest(here: Path) -> dict[str, str]:
    return {name: hashlib.sha256((here / name).read_bytes()).hexdigest()[:12] if (here / name).exists() else "-"
            for name in ("r.sqlite", "r.sqlite-wal")}  # -shm is SQLite's shared-memory index of the WAL, not data


def _agrees(here: Path, code: int, before: bytes | None, old_rows: int) -> str:
    """Screen, exit code, database and board agree for a run that was stopped (SIGINT, SIGTERM); returns the verdict
    ("" when no run started)."""
    rows = _rows(here)
    assert not [r for r in rows if not r["complete"]], "a run left in progress by a clean stop"
    new = rows[old_rows:]
    printed = [json.loads(line) for line in (here / "run.out").read_text().splitlines() if line.startswith("{")]
    err = (here / "run.err").read_text()
    assert "Traceback" not in err and "internal error" not in err, err[-2000:]
    if not new:
        assert code == 130 and not printed, (code, printed, err[-800:])
        assert _board_holds(here) == before
        return ""
    (row,) = new
    assert [p["verdict"] for p in printed] == [row["verdict"]], (printed, row["verdict"], err[-800:])
    assert printed[0]["run_uuid"] == row["run_uuid"] and printed[0]["calibration_state"] == row["calibration_state"]
    assert code == EXIT_OF_VERDICT[row["verdict"]], (code, row["verdict"], err[-800:])
    holds = _board_holds(here)
    state = row["calibration_state"]
    if state == "new":
        assert holds == CalibrationRecord.from_json_dict(json.loads(row["calibration_json"])).pack()
    elif state in ("old", "restored"):
        assert holds == before
    else:
        assert state == "none" and holds is None, state
    return str(row["verdict"])


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A station that has calibrated its board once: a database with one run, a board that holds a calibration."""
    from bench.reports import report
    here = tmp_path_factory.mktemp("template")
    saved = report._figures
    report._figures = lambda outcome: []  # forked children inherit it
    try:
        assert _wait(_spawn(here, "run", trace=True)) == 0, (here / "run.err").read_text()[-2000:]
    finally:
        report._figures = saved
    return here


def _copy(template: Path, here: Path) -> None:
    here.mkdir()
    for name in ("r.sqlite", "board.nvm"):
        shutil.copy(template / name, here / name)


def test_calibrate_killed_50_times_screen_exit_code_database_and_board_agree(template, tmp_path, monkeypatch,
                                                                              capsys) -> None:
    from bench.reports import report
    monkeypatch.setattr(report, "_figures", lambda outcome: [])
    events = sum(1 for line in (template / "run.err").read_text().splitlines() if line.startswith("progress-event"))
    assert events > 20
    rng = random.Random(SEED)
    cases = [(sig, rng.randint(1, max(events, 2) + 4)) for sig, n in KILLS for _ in range(n)]
    before = _board_holds(template)
    assert before is not None
    seen: dict[str, set[str]] = {"INT": set(), "TERM": set(), "KILL": set()}
    running: dict[int, tuple[str, int, Path]] = {}
    pending = list(enumerate(cases))
    while pending or running:
        while pending and len(running) < 2:
            i, (sig, at) = pending.pop(0)
            here = tmp_path / f"k{i:02d}-{sig}-{at}"
            _copy(template, here)
            running[_spawn(here, "run", at, sig)] = (sig, at, here)
        pid, status = os.wait()
        sig, at, here = running.pop(pid)
        code = os.waitstatus_to_exitcode(status)
        if sig != "KILL":
            seen[sig].add(_agrees(here, code, before, 1))
            continue
        if code != -signal.SIGKILL:  # the run had fewer events than drawn: it finished, and must agree as one
            seen[sig].add("finished " + _agrees(here, code, before, 1))
            continue
        seen[sig].add(_after_sigkill(here, before, capsys))
    assert all(seen.values()), seen


def _after_sigkill(here: Path, before: bytes | None, capsys: pytest.CaptureFixture[str]) -> str:
    """A SIGKILLed run: its row in progress; results reads it as stale without writing; the next start closes it."""
    from bench.cli import main
    rows = _rows(here)
    dead = [r for r in rows if not r["complete"]]
    assert len(rows) == 2 and len(dead) == 1, rows  # the earlier run, and this one's in-progress row
    holds = _board_holds(here)
    digest = _files_digest(here)
    capsys.readouterr()
    code = main(["results", "--db", f"sqlite:///{here / 'r.sqlite'}"])
    shown = capsys.readouterr().out
    assert code == 0 and _files_digest(here) == digest, "results changed the database"
    assert "in progress (stale)" in shown, shown
    code = _wait(_spawn(here, "next"))
    err = (here / "next.err").read_text()
    assert f"run {dead[0]['run_uuid'][:8]}" in err and "recorded as ABORTED now" in err, err[-1500:]
    closed = next(r for r in _rows(here) if r["run_uuid"] == dead[0]["run_uuid"])
    assert closed["complete"] == 1 and closed["verdict"] == "ABORTED"
    noted = json.loads(dead[0]["calibration_json"] or "{}")
    wrote_it = bool(noted) and holds == CalibrationRecord.from_json_dict(noted).pack()
    expected = "new" if wrote_it else ("none" if holds is None else "old")
    assert closed["calibration_state"] == expected, (closed["calibration_state"], expected, closed["error"])
    assert holds == before or wrote_it  # a dead run left the board with its old record or with the one it wrote
    assert code in EXIT_OF_VERDICT.values() and not [r for r in _rows(here) if not r["complete"]]
    return expected
