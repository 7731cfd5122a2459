"""A run's record while it runs (issue 29, "the record is the truth").

A run that reaches the board writes an "in progress" row first (host, PID, heartbeat), beats every
:data:`HEARTBEAT_S` while it runs, notes the calibration it is about to write, and is replaced by
its final record in one transaction at the end. A process killed at any moment (SIGKILL) leaves
that row; the next start at the same fixture closes it as ABORTED, saying what the board then
holds (:func:`reconcile`). A finished run whose record cannot be written (the database gone or
locked past the bounded wait) is kept in a journal file (:func:`journal_path`), written into the
database at the next start (:func:`replay_journal`), and said so.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.station.outcome import CalibrationState, Judgement, Verdict
from bench.station.results import MeasurementRow, ResultsStore, RunRecord, this_host

HEARTBEAT_S = 10.0

Say = Callable[[str], None]


class LiveRun:
    """The in-progress row of one run and its heartbeat thread (StationRun calls started and writing)."""

    def __init__(self, store: ResultsStore, say: Say | None = None) -> None:
        self.store = store
        self.say = say
        self.run_uuid = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def started(self, run: RunRecord) -> None:
        self.run_uuid = run.run_uuid
        self.store.begin(run, this_host(), os.getpid())
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{run.run_uuid[:8]}", daemon=True)
        self._thread.start()

    def writing(self, calibration: dict[str, Any]) -> None:
        """The record about to be written into the board: the next start compares the board with it."""
        if self.run_uuid:
            self.store.beat(self.run_uuid, calibration)

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                self.store.beat(self.run_uuid)
            except Exception:  # a missed heartbeat only makes the run look older; the record itself is checked
                pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


def _board_holds(board: Any, row: dict[str, Any]) -> tuple[CalibrationState, str]:
    """What the board at the fixture holds, against what the dead run was about to write."""
    from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
    serial = board.info.serial_number
    if row["board_serial"] and row["board_serial"] != serial:
        return CalibrationState.UNKNOWN, f"board {serial} is at the fixture now, not {row['board_serial']}"
    stored = board.cal_read()
    if stored is None:
        return CalibrationState.NONE, f"board {serial} holds no calibration"
    written = row.get("calibration") or {}
    if written:
        try:
            if CalibrationRecord.from_json_dict(written).pack() == stored[1]:
                return CalibrationState.NEW, f"board {serial} holds the calibration the run wrote"
        except CalibrationRecordError:
            pass
    return CalibrationState.OLD, f"board {serial} holds a calibration other than one this run wrote"


def reconcile(store: ResultsStore, station_id: str, fixture: str, board: Any, say: Say) -> list[dict[str, Any]]:
    """Close every dead run of this station's fixture as ABORTED, noting what ``board`` holds; returns the rows
    closed (each with its ``note``), so the caller can bring the run's report, if it was written, into line.
    A live run (another process beating) is left alone."""
    closed = []
    for row in store.in_progress(station=station_id, fixture=fixture):
        if not row["stale"]:
            continue
        state, note = _board_holds(board, row)
        store.close_stale(row, state, note)
        closed.append({**row, "note": note})
        say(f"compass-bench: notice: run {row['run_uuid'][:8]} of board {row['board_serial'] or '?'} at fixture "
            f"{fixture} (PID {row['pid']} on {row['host']}) never finished: recorded as ABORTED now; {note}")
    return closed


def journal_path(store: ResultsStore, out_dir: Path) -> Path:
    """Beside the database (a SQLite file's folder), else in the reports folder (a server database)."""
    from bench.station.results import parse_db_url
    kind, target = parse_db_url(store.url)
    if kind == "sqlite":
        return Path(target).with_name(Path(target).name + ".pending.jsonl")
    return out_dir / "results.pending.jsonl"


def write_journal(path: Path, run: RunRecord) -> None:
    """One run appended as a JSON line, fsynced: a record the database could not take."""
    data = run.as_dict()
    data["capture_csv"] = run.capture_csv
    line = json.dumps(data) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        os.write(fd, line.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)


def _run_from_dict(d: dict[str, Any]) -> RunRecord:
    measurements = [MeasurementRow(m["name"], float("nan") if m["value"] is None else float(m["value"]), m["unit"],
                                   m["low"], m["high"], Judgement(m["verdict"])) for m in d["measurements"]]
    return RunRecord(d["board_serial"], d["firmware_version"], d["software_version"], d["station_id"], d["operator"],
                     d["fixture"], d["port"], d["started_utc"], d["finished_utc"], d["limits_version"],
                     Verdict(d["verdict"]), measurements, failed_limits=list(d["failed_limits"]), error=d["error"],
                     fit=d["fit"], calibration=d["calibration"], capture_csv=d.get("capture_csv", ""),
                     run_uuid=d["run_uuid"], failed_step=d["failed_step"],
                     calibration_state=CalibrationState(d["calibration_state"]),
                     verify=[(p["angle_deg"], p["error_deg"]) for p in d["verify"]])


def replay_journal(store: ResultsStore, path: Path, say: Say) -> int:
    """Write the runs a journal holds into the database, then remove it; returns how many."""
    if not path.is_file():
        return 0
    known = {r["run_uuid"] for r in store.runs()}
    count = 0
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            run = _run_from_dict(json.loads(line))
        except (ValueError, KeyError, TypeError):
            continue  # a line torn by a kill while it was appended: the run it held was never printed as recorded
        if run.run_uuid not in known:
            store.record(run)
            count += 1
    os.unlink(path)
    say(f"compass-bench: notice: {count} run(s) kept in {path} while the database could not take them are now "
        f"recorded in it")
    return count
