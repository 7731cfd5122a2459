"""The results database rule (issue 29): only a new file or this tool's schema is opened; the read-only
``results`` never creates, migrates or changes a file; ten stations starting at once on an empty database
all record their runs; a locked database is waited for, boundedly, then refused with exit 3."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from bench.cli import main
from bench.station import results
from bench.station.outcome import Verdict
from bench.station.results import MIGRATIONS, SCHEMA_VERSION, ResultsBusy, ResultsError, ResultsStore, RunRecord


def _run(serial: str) -> RunRecord:
    return RunRecord(serial, "1.0", "test", "line-1", "op", "1", "mock://", "2026-01-01T00:00:00Z",
                     "2026-01-01T00:01:00Z", "v1", Verdict.PASS, [])


def test_ten_stations_starting_at_once_on_an_empty_database_all_record(db_url: str) -> None:
    start = threading.Barrier(10)
    failures: list[BaseException] = []

    def station(k: int) -> None:
        try:
            start.wait(timeout=30)
            store = ResultsStore(db_url)  # each its own connection, all migrating the empty database at once
            store.record(_run(f"SN{k:02d}"))
            store.close()
        except BaseException as exc:  # noqa: BLE001 - every station's failure is reported below
            failures.append(exc)

    threads = [threading.Thread(target=station, args=(k,)) for k in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not failures, failures
    reader = ResultsStore(db_url, read_only=True)
    assert sorted(r["board_serial"] for r in reader.runs()) == [f"SN{k:02d}" for k in range(10)]
    assert reader.schema_version == SCHEMA_VERSION


def _older_database(path: Path, version: int) -> None:
    """A database as an earlier compass-bench left it: the migrations up to ``version``, by their own text."""
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    for number, _, statements in MIGRATIONS:
        if number <= version:
            for statement in statements:
                conn.execute(statement.format(serial="INTEGER"))
    conn.execute("INSERT INTO schema_version VALUES (?)", (version,))
    conn.commit()
    conn.close()


def test_results_never_migrates_an_earlier_database_and_calibrate_upgrades_it(tmp_path, capsys) -> None:
    path = tmp_path / "old.sqlite"
    _older_database(path, 2)
    before = path.read_bytes()
    assert main(["results", "--db", f"sqlite:///{path}"]) == 2
    assert "earlier compass-bench (schema 2" in capsys.readouterr().err
    assert path.read_bytes() == before and not (tmp_path / "old.sqlite-wal").exists()
    ResultsStore(f"sqlite:///{path}").close()  # a writer recognises it by its tables and brings it forward
    assert ResultsStore(f"sqlite:///{path}", read_only=True).schema_version == SCHEMA_VERSION


def test_a_store_on_another_programs_database_changes_nothing(tmp_path) -> None:
    path = tmp_path / "app.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE runs (id INTEGER)")  # a table of our name is not our schema
    conn.commit()
    conn.close()
    before = path.read_bytes()
    for read_only in (False, True):
        with pytest.raises(ResultsError, match="not a compass-bench results database"):
            ResultsStore(f"sqlite:///{path}", read_only=read_only)
    assert path.read_bytes() == before


def test_a_locked_database_is_waited_for_boundedly_then_refused(tmp_path, monkeypatch, capsys) -> None:
    path = tmp_path / "r.sqlite"
    ResultsStore(f"sqlite:///{path}").close()
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")  # another process in the middle of a long write
    said: list[str] = []
    try:
        with pytest.raises(ResultsBusy, match="locked by another process"):
            ResultsStore(f"sqlite:///{path}", say=said.append, lock_wait_s=0.6)
        assert len(said) == 1 and "waiting up to 0.6 s" in said[0]
        monkeypatch.setattr(results, "LOCK_WAIT_S", 0.6)
        code = main(["calibrate", "--port", "mock://", "--stage", "mock", "--db", f"sqlite:///{path}", "--out",
                     str(tmp_path / "rep")])
        err = capsys.readouterr().err
        assert code == 3, err
        assert [line for line in err.splitlines() if "error" in line] == [
            line for line in err.splitlines() if "locked by another process" in line and "error" in line]
        assert not (tmp_path / "rep").exists()  # refused before any board work
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_a_run_in_progress_is_stale_when_its_process_is_gone_or_silent() -> None:
    """Stations sharing one database tell a live run from a dead one: on this host by its PID, on another by
    its heartbeat (older than STALE_AFTER_S)."""
    import datetime as dt
    import os
    import subprocess
    import sys

    from bench.station.results import STALE_AFTER_S, run_is_stale, this_host
    now = dt.datetime(2026, 12, 25, 4, 0, tzinfo=dt.UTC)
    fresh = (now - dt.timedelta(seconds=STALE_AFTER_S / 4)).isoformat()
    old = (now - dt.timedelta(seconds=STALE_AFTER_S * 2)).isoformat()
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(gone.stdout)  # a process that has ended
    here = this_host()
    assert not run_is_stale({"host": here, "pid": os.getpid(), "heartbeat_utc": fresh}, now.isoformat())
    assert run_is_stale({"host": here, "pid": dead_pid, "heartbeat_utc": fresh}, now.isoformat())
    assert not run_is_stale({"host": "another-station", "pid": dead_pid, "heartbeat_utc": fresh}, now.isoformat())
    assert run_is_stale({"host": "another-station", "pid": os.getpid(), "heartbeat_utc": old}, now.isoformat())
