"""Station results: SQLite by default, PostgreSQL through the same code, a versioned schema.

Each board's run is written in one transaction, run row and measurements together, with
``complete = 1``: a process killed at any moment leaves every earlier run whole and no
part of the one in flight. Migrations are numbered; the database records the version it
has reached and is brought forward on open.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import stat
import threading
import urllib.parse
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.station import DEFAULT_DB_URL as DEFAULT_DB_URL  # re-exported: its callers import it from here
from bench.station.outcome import CalibrationState, Judgement, Verdict
from drivers.errors import ExitCode


class ResultsError(ValueError):
    """A results database that cannot be opened or used: the URL or the server."""


MIGRATIONS: tuple[tuple[int, str, tuple[str, ...]], ...] = (
    (1, "runs and measurements", (
        """CREATE TABLE runs (
            id {serial} PRIMARY KEY,
            run_uuid TEXT NOT NULL UNIQUE,
            board_serial TEXT NOT NULL,
            firmware_version TEXT NOT NULL,
            software_version TEXT NOT NULL,
            station_id TEXT NOT NULL,
            operator TEXT NOT NULL,
            fixture TEXT NOT NULL,
            port TEXT NOT NULL,
            started_utc TEXT NOT NULL,
            finished_utc TEXT NOT NULL,
            limits_version TEXT NOT NULL,
            verdict TEXT NOT NULL,
            failed_limits TEXT NOT NULL,
            error TEXT NOT NULL,
            fit_json TEXT NOT NULL,
            calibration_json TEXT NOT NULL,
            capture_csv TEXT NOT NULL,
            complete INTEGER NOT NULL
        )""",
        """CREATE TABLE measurements (
            run_id INTEGER NOT NULL REFERENCES runs(id),
            name TEXT NOT NULL,
            value DOUBLE PRECISION,
            unit TEXT NOT NULL,
            low DOUBLE PRECISION,
            high DOUBLE PRECISION,
            verdict TEXT NOT NULL
        )""",
        "CREATE INDEX runs_serial ON runs(board_serial)",
        "CREATE INDEX measurements_run ON measurements(run_id)",
    )),
    (2, "a column for each run's measurement count, checked on read", (
        "ALTER TABLE runs ADD COLUMN measurement_count INTEGER NOT NULL DEFAULT 0",
    )),
    (3, "the outcome model: the step a run stopped in, what the board holds afterwards, the verification points", (
        "ALTER TABLE runs ADD COLUMN failed_step TEXT NOT NULL DEFAULT ''",
        "ALTER TABLE runs ADD COLUMN calibration_state TEXT NOT NULL DEFAULT ''",
        "ALTER TABLE runs ADD COLUMN verify_json TEXT NOT NULL DEFAULT '[]'",
    )),
    (4, "a run in progress (complete 0) names its process: host, PID and a heartbeat, so a dead one is told apart", (
        "ALTER TABLE runs ADD COLUMN host TEXT NOT NULL DEFAULT ''",
        "ALTER TABLE runs ADD COLUMN pid INTEGER NOT NULL DEFAULT 0",
        "ALTER TABLE runs ADD COLUMN heartbeat_utc TEXT NOT NULL DEFAULT ''",
    )),
)
IN_PROGRESS = "IN_PROGRESS"  # the verdict column of a run still in progress (complete 0): never a Verdict
STALE_AFTER_S = 120.0  # a run whose heartbeat is older than this (another host), or whose process is gone, is dead
SCHEMA_VERSION = MIGRATIONS[-1][0]


@dataclass(frozen=True)
class MeasurementRow:
    name: str
    value: float
    unit: str
    low: float | None
    high: float | None
    verdict: Judgement


@dataclass
class RunRecord:
    board_serial: str
    firmware_version: str
    software_version: str
    station_id: str
    operator: str
    fixture: str
    port: str
    started_utc: str
    finished_utc: str
    limits_version: str
    verdict: Verdict
    measurements: list[MeasurementRow]
    failed_limits: list[str] = field(default_factory=list)
    error: str = ""
    fit: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, Any] = field(default_factory=dict)
    capture_csv: str = ""
    run_uuid: str = field(default_factory=lambda: str(uuid.uuid4()))
    failed_step: str = ""  # the step the run stopped in ("" when it ran to the end)
    calibration_state: CalibrationState = CalibrationState.OLD
    verify: list[tuple[float, float]] = field(default_factory=list)  # (reference angle, heading error), deg

    def as_dict(self) -> dict[str, Any]:
        return {
            "run_uuid": self.run_uuid, "board_serial": self.board_serial, "firmware_version": self.firmware_version,
            "software_version": self.software_version, "station_id": self.station_id, "operator": self.operator,
            "fixture": self.fixture, "port": self.port, "started_utc": self.started_utc,
            "finished_utc": self.finished_utc, "limits_version": self.limits_version, "verdict": self.verdict.value,
            "failed_limits": self.failed_limits, "failed_step": self.failed_step,
            "calibration_state": self.calibration_state.value, "error": self.error,
            "measurements": [{"name": m.name, "value": m.value if math.isfinite(m.value) else None, "unit": m.unit,
                              "low": m.low, "high": m.high,
                              "verdict": m.verdict.value} for m in self.measurements],
            "fit": self.fit, "calibration": self.calibration,
            "verify": [{"angle_deg": a, "error_deg": e} for a, e in self.verify],
        }


def parse_db_url(url: str) -> tuple[str, str]:
    """('sqlite', path) or ('postgresql', url); ResultsError naming what would be right."""
    try:
        parts = urllib.parse.urlsplit(url)
    except ValueError as exc:
        raise ResultsError(f"--db {redact_url(url)!r}: not a valid URL: {redact_text(str(exc), url)}") from None
    if parts.scheme == "sqlite":
        if parts.netloc or not parts.path.startswith("/") or len(parts.path) < 2:
            raise ResultsError(f"--db {redact_url(url)!r}: a SQLite URL is sqlite:///relative/file or sqlite:////absolute/file")
        return "sqlite", parts.path[1:]
    if parts.scheme in ("postgresql", "postgres"):
        if not parts.netloc and not parts.query:
            raise ResultsError(f"--db {redact_url(url)!r}: a PostgreSQL URL is postgresql://user@host:port/database")
        return "postgresql", url
    raise ResultsError(f"--db {redact_url(url)!r}: use sqlite:///FILE (the default, {DEFAULT_DB_URL}) or "
                       f"postgresql://user@host:port/database")


class ResultsBusy(ResultsError):
    """The results database stayed locked by another process past the bounded wait: exit 3 (link/IO)."""

    exit_code = ExitCode.LINK


OUR_TABLES = frozenset({"schema_version", "runs", "measurements"})
LOCK_WAIT_S = 10.0  # how long a locked database is waited for, with a progress line, before giving up
_BUSY_SLICE_S = 0.5  # one try's own wait (SQLite's busy timeout) inside that bound
PG_MIGRATION_LOCK = 0x6B6D7A35  # "kmz5": the advisory lock every station takes to migrate the schema


def _is_locked(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "database is locked" in text or "database table is locked" in text or "busy" in text


class ResultsStore:
    """One results database; safe to share between fixture threads (one lock per store).

    The database rule (issue 29): a file is opened only when it is new (absent or 0 bytes, and then
    only by a writer) or holds this tool's schema (its tables, any version: a writer upgrades an
    earlier one); anything else is refused before a byte of it changes. ``read_only`` (the
    ``results`` command) never creates, migrates or changes a file. A locked database is waited
    for at most :data:`LOCK_WAIT_S`, with a progress line, then :class:`ResultsBusy`.
    """

    def __init__(self, url: str = DEFAULT_DB_URL, *, must_exist: bool = False, read_only: bool | None = None,
                 say: Any = None, lock_wait_s: float | None = None) -> None:
        self.url = url
        self.kind, target = parse_db_url(url)
        self.read_only = must_exist if read_only is None else read_only
        self._lock = threading.Lock()
        self._say = say
        self.lock_wait_s = LOCK_WAIT_S if lock_wait_s is None else lock_wait_s
        if self.kind == "sqlite":
            self.conn: Any = self._open_sqlite(target)
            self._param = "?"
            self._serial = "INTEGER"
        else:
            self.conn = self._open_postgresql(target)
            self._param = "%s"
            self._serial = "BIGSERIAL"
        if self.read_only:
            self._check_readable()
        else:
            self._migrate()

    # --- opening ---------------------------------------------------------------------------------
    def _open_sqlite(self, target: str) -> Any:
        import sqlite3
        self._errors: tuple[type[BaseException], ...] = (sqlite3.Error,)
        label = f"--db {redact_url(self.url)!r}"
        path = Path(target)
        try:
            st = os.stat(path)
        except FileNotFoundError:
            st = None
        except OSError as exc:
            raise ResultsError(f"{label}: cannot open {target}: {exc.strerror or exc}") from None
        if st is None:
            if self.read_only:
                raise ResultsError(f"{label}: no such database file {target} (calibrate creates one; check the "
                                   f"name)")
            if path.parent and not path.parent.is_dir():
                raise ResultsError(f"{label}: the folder {path.parent} does not exist")
        elif stat.S_ISDIR(st.st_mode):
            raise ResultsError(f"{label}: {target} is a folder, not a database file: give a file, e.g. "
                               f"sqlite:///{Path(target) / 'compass-results.sqlite'}")
        elif not stat.S_ISREG(st.st_mode):
            raise ResultsError(f"{label}: {target} is not a regular file (a device, FIFO or socket): give a "
                               f"database file")
        elif st.st_size == 0 and self.read_only:
            raise ResultsError(f"{label}: {target} is empty: no results recorded in it (calibrate records them)")
        try:
            if self.read_only:
                uri = "file:" + urllib.parse.quote(str(path.resolve())) + "?mode=ro"
                conn = sqlite3.connect(uri, uri=True, timeout=_BUSY_SLICE_S, check_same_thread=False,
                                       isolation_level=None)
            else:
                conn = sqlite3.connect(target, timeout=_BUSY_SLICE_S, check_same_thread=False, isolation_level=None)
            self.conn = conn
            self._check_ours(conn.cursor())  # before a pragma writes a byte of another program's file
            if not self.read_only:
                self._retry(lambda: conn.execute("PRAGMA journal_mode=WAL"), "open")
                conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
        except sqlite3.Error as exc:
            raise ResultsError(f"{label}: cannot open: {exc}") from None
        return conn

    def _open_postgresql(self, target: str) -> Any:
        try:
            import psycopg
        except ImportError:
            raise ResultsError("PostgreSQL results need psycopg: pip install 'psycopg[binary]'") from None
        self._errors = (psycopg.Error,)
        try:
            return psycopg.connect(target, autocommit=True, connect_timeout=10)
        except psycopg.Error as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ResultsError(f"--db {_redact(self.url)}: cannot connect: {redact_text(first, self.url)}") from None

    def _tables(self, cur: Any) -> set[str]:
        if self.kind == "sqlite":
            cur.execute("SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'")
        else:
            cur.execute("SELECT table_name FROM information_schema.tables WHERE table_schema = current_schema()")
        return {str(r[0]) for r in cur.fetchall()}

    def _check_ours(self, cur: Any) -> set[str]:
        """The tables of a database this tool may use: none (new) or this tool's own; else ResultsError."""
        try:
            tables = self._tables(cur)
        except self._errors as exc:
            if self.kind == "sqlite" and not _is_locked(exc):
                raise ResultsError(f"--db {_redact(self.url)}: not a SQLite database ({exc}): give a results "
                                   f"database file, or a new file name") from None
            raise
        foreign = sorted(tables - OUR_TABLES)
        if foreign or (tables and "schema_version" not in tables):
            shown = ", ".join(foreign[:4] or sorted(tables)) + (", ..." if len(foreign) > 4 else "")
            raise ResultsError(f"--db {_redact(self.url)}: not a compass-bench results database (it holds the "
                               f"tables {shown}): nothing changed; give this tool's database or a new file")
        return tables

    def _check_readable(self) -> None:
        """A read-only store: this tool's schema, at this tool's version (an older one is upgraded by a writer)."""
        cur = self.conn.cursor()
        try:
            tables = self._check_ours(cur)
            if "schema_version" not in tables:
                raise ResultsError(f"--db {_redact(self.url)}: holds no results (an empty database): calibrate "
                                   f"records them")
            cur.execute("SELECT version FROM schema_version")
            row = cur.fetchone()
        except self._errors as exc:
            raise ResultsError(f"--db {_redact(self.url)}: cannot read: {redact_text(str(exc), self.url)}") from None
        current = int(row[0]) if row else 0
        if current > SCHEMA_VERSION:
            raise ResultsError(f"--db {_redact(self.url)}: schema version {current} is newer than this tool's "
                               f"{SCHEMA_VERSION}: upgrade compass-bench")
        if current < SCHEMA_VERSION:
            raise ResultsError(f"--db {_redact(self.url)}: written by an earlier compass-bench (schema {current}, "
                               f"this tool reads {SCHEMA_VERSION}); results never changes a database: the next "
                               f"calibrate on it upgrades it")

    # --- plumbing -------------------------------------------------------------------------------
    def _sql(self, text: str) -> str:
        return text.replace("?", self._param)

    def _execute(self, cur: Any, text: str, params: Sequence[Any] = ()) -> Any:
        cur.execute(self._sql(text), tuple(params))
        return cur

    def _begin(self, cur: Any) -> None:
        cur.execute("BEGIN IMMEDIATE" if self.kind == "sqlite" else "BEGIN")

    def _retry(self, action: Any, what: str) -> Any:
        """``action()``, tried again while another process holds the database locked, for at most
        ``lock_wait_s`` (one progress line when the wait begins); then ResultsBusy (exit 3)."""
        import sys
        import time
        start = time.monotonic()
        told = False
        while True:
            try:
                return action()
            except self._errors as exc:
                if not _is_locked(exc):
                    raise
                waited = time.monotonic() - start
                if waited >= self.lock_wait_s:
                    raise ResultsBusy(f"--db {_redact(self.url)}: the results database is locked by another "
                                      f"process (waited {waited:.0f} s to {what}): nothing was done; close the "
                                      f"other program or give another --db") from None
                if not told:
                    message = (f"compass-bench: the results database is locked by another process: waiting up to "
                               f"{self.lock_wait_s:g} s")
                    (self._say or (lambda text: print(text, file=sys.stderr, flush=True)))(message)
                    told = True
                time.sleep(0.1)

    def _migrate(self) -> None:
        with self._lock:
            self._retry(self._migrate_once, "bring its schema up to date")

    def _migrate_once(self) -> None:
        cur = self.conn.cursor()
        self._begin(cur)
        try:
            if self.kind == "postgresql":  # every station starting at once: one migrates, the others wait, then see it
                cur.execute(f"SELECT pg_advisory_xact_lock({PG_MIGRATION_LOCK})")
            tables = self._check_ours(cur)
            current = 0
            if "schema_version" in tables:
                cur.execute("SELECT version FROM schema_version")
                row = cur.fetchone()
                current = int(row[0]) if row else 0
            if current > SCHEMA_VERSION:
                raise ResultsError(f"--db {_redact(self.url)}: schema version {current} is newer than this tool's "
                                   f"{SCHEMA_VERSION}: upgrade compass-bench")
            if current < SCHEMA_VERSION:
                if "schema_version" not in tables:
                    cur.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
                for version, _, statements in MIGRATIONS:
                    if version > current:
                        for statement in statements:
                            cur.execute(statement.format(serial=self._serial))
                cur.execute("DELETE FROM schema_version")
                cur.execute(self._sql("INSERT INTO schema_version (version) VALUES (?)"), (SCHEMA_VERSION,))
            cur.execute("COMMIT")
        except BaseException as exc:
            try:
                cur.execute("ROLLBACK")
            except self._errors:
                pass
            if isinstance(exc, self._errors) and not _is_locked(exc):
                raise ResultsError(f"--db {_redact(self.url)}: schema migration failed: "
                                   f"{redact_text(str(exc), self.url)}") from None
            raise

    @property
    def schema_version(self) -> int:
        cur = self.conn.cursor()
        cur.execute("SELECT version FROM schema_version")
        return int(cur.fetchone()[0])

    # --- writing ---------------------------------------------------------------------------------
    def record(self, run: RunRecord) -> int:
        """Store one board's run in a single transaction (its in-progress row, if any, replaced); returns its id.
        A locked database is waited for (bounded); ResultsBusy past that."""
        with self._lock:
            return int(self._retry(lambda: self._record_once(run), "record the run"))

    def _record_once(self, run: RunRecord) -> int:
        cur = self.conn.cursor()
        self._begin(cur)
        try:
            self._execute(cur, "DELETE FROM runs WHERE run_uuid = ? AND complete = 0", (run.run_uuid,))
            values = (run.run_uuid, run.board_serial, run.firmware_version, run.software_version, run.station_id,
                      run.operator, run.fixture, run.port, run.started_utc, run.finished_utc, run.limits_version,
                      run.verdict.value, json.dumps(run.failed_limits), run.error, json.dumps(run.fit),
                      json.dumps(run.calibration), run.capture_csv, 0, len(run.measurements), run.failed_step,
                      run.calibration_state.value, json.dumps([list(p) for p in run.verify]))
            run_id = self._insert_run(cur, values)
            for m in run.measurements:
                self._execute(cur, "INSERT INTO measurements (run_id, name, value, unit, low, high, verdict) "
                                   "VALUES (?, ?, ?, ?, ?, ?, ?)",
                              (run_id, m.name, m.value if math.isfinite(m.value) else None, m.unit, m.low, m.high,
                               m.verdict.value))
            self._execute(cur, "UPDATE runs SET complete = 1 WHERE id = ?", (run_id,))
            cur.execute("COMMIT")
            return run_id
        except BaseException:
            try:
                cur.execute("ROLLBACK")
            except self._errors:
                pass
            raise

    _RUN_COLUMNS = ("run_uuid, board_serial, firmware_version, software_version, station_id, operator, fixture, port, "
                    "started_utc, finished_utc, limits_version, verdict, failed_limits, error, fit_json, "
                    "calibration_json, capture_csv, complete, measurement_count, failed_step, calibration_state, "
                    "verify_json")

    def _insert_run(self, cur: Any, values: Sequence[Any], extra: dict[str, Any] | None = None) -> int:
        names = self._RUN_COLUMNS + "".join(f", {k}" for k in (extra or {}))
        values = tuple(values) + tuple((extra or {}).values())
        text = f"INSERT INTO runs ({names}) VALUES ({', '.join('?' * len(values))})"
        if self.kind == "postgresql":
            self._execute(cur, text + " RETURNING id", values)
            return int(cur.fetchone()[0])
        self._execute(cur, text, values)
        return int(cur.lastrowid or 0)

    # --- runs in progress ---------------------------------------------------------------------------
    def begin(self, run: RunRecord, host: str, pid: int) -> None:
        """The "in progress" row of a run that has reached the board (complete 0): a SIGKILL leaves it."""
        values = (run.run_uuid, run.board_serial, run.firmware_version, run.software_version, run.station_id,
                  run.operator, run.fixture, run.port, run.started_utc, "", run.limits_version, IN_PROGRESS, "[]",
                  "", "{}", "{}", "", 0, 0, "", CalibrationState.UNKNOWN.value, "[]")

        def once() -> None:
            cur = self.conn.cursor()
            self._begin(cur)
            try:
                self._insert_run(cur, values, {"host": host, "pid": int(pid), "heartbeat_utc": _now_utc()})
                cur.execute("COMMIT")
            except BaseException:
                cur.execute("ROLLBACK")
                raise
        with self._lock:
            self._retry(once, "note the run as in progress")

    def beat(self, run_uuid: str, calibration: dict[str, Any] | None = None) -> None:
        """The run is alive (its heartbeat now); with ``calibration``, the record it is about to write."""
        sets, params = ["heartbeat_utc = ?"], [_now_utc()]
        if calibration is not None:
            sets.append("calibration_json = ?")
            params.append(json.dumps(calibration))
        with self._lock:
            self._retry(lambda: self._execute(self.conn.cursor(), f"UPDATE runs SET {', '.join(sets)} WHERE "
                                              f"run_uuid = ? AND complete = 0", (*params, run_uuid)), "heartbeat")

    def in_progress(self, station: str | None = None, fixture: str | None = None) -> list[dict[str, Any]]:
        """Runs not finished (complete 0), each with ``stale``: its process is gone (this host) or its heartbeat
        is older than STALE_AFTER_S (any host)."""
        where, params = ["complete = 0"], []
        for column, value in (("station_id", station), ("fixture", fixture)):
            if value is not None:
                where.append(f"{column} = ?")
                params.append(value)
        text = ("SELECT id, run_uuid, board_serial, station_id, fixture, port, started_utc, host, pid, heartbeat_utc, "
                "calibration_json FROM runs WHERE " + " AND ".join(where) + " ORDER BY id")
        with self._lock:
            rows = self._execute(self.conn.cursor(), text, params).fetchall()
        out = []
        for r in rows:
            row = {"id": r[0], "run_uuid": r[1], "board_serial": r[2], "station_id": r[3], "fixture": r[4],
                   "port": r[5], "started_utc": r[6], "host": r[7], "pid": r[8], "heartbeat_utc": r[9],
                   "calibration": json.loads(r[10] or "{}")}
            row["stale"] = run_is_stale(row)
            out.append(row)
        return out

    def close_stale(self, row: dict[str, Any], calibration_state: CalibrationState, note: str) -> None:
        """A dead run's in-progress row closed as ABORTED (complete 1), saying what the board then holds."""
        error = (f"the run's process (PID {row['pid']} on {row['host'] or 'an unknown host'}, last heartbeat "
                 f"{row['heartbeat_utc'] or 'never'}) ended without recording it (killed?): closed as ABORTED by the "
                 f"next start; {note}")

        def once() -> None:
            self._execute(self.conn.cursor(), "UPDATE runs SET verdict = ?, error = ?, calibration_state = ?, "
                                              "finished_utc = ?, failed_step = ?, complete = 1 WHERE id = ? AND "
                                              "complete = 0",
                          (Verdict.ABORTED.value, error, calibration_state.value, _now_utc(), "unknown", row["id"]))
        with self._lock:
            self._retry(once, "close a dead run")

    # --- reading ---------------------------------------------------------------------------------
    def runs(self, *, serial: str | None = None, verdict: str | None = None, station: str | None = None,
             limit: int | None = None) -> list[dict[str, Any]]:
        """The complete runs that match, oldest first; with ``limit``, the latest ``limit`` of them, newest first."""
        where, params = ["complete = 1"], []
        if serial:
            where.append("board_serial = ?")
            params.append(serial)
        if verdict:
            where.append("verdict = ?")
            params.append(verdict)
        if station:
            where.append("station_id = ?")
            params.append(station)
        text = ("SELECT id, run_uuid, board_serial, firmware_version, software_version, station_id, operator, fixture, "
                "port, started_utc, finished_utc, limits_version, verdict, failed_limits, error, fit_json, "
                "calibration_json, measurement_count, failed_step, calibration_state, verify_json FROM runs WHERE "
                + " AND ".join(where) + (f" ORDER BY id DESC LIMIT {int(limit)}" if limit else " ORDER BY id"))
        with self._lock:
            cur = self.conn.cursor()
            rows = self._execute(cur, text, params).fetchall()
            out = []
            for r in rows:
                ms = self._execute(cur, "SELECT name, value, unit, low, high, verdict FROM measurements "
                                        "WHERE run_id = ? ORDER BY name", (r[0],)).fetchall()
                out.append({
                    "id": r[0], "run_uuid": r[1], "board_serial": r[2], "firmware_version": r[3],
                    "software_version": r[4], "station_id": r[5], "operator": r[6], "fixture": r[7], "port": r[8],
                    "started_utc": r[9], "finished_utc": r[10], "limits_version": r[11], "verdict": r[12],
                    "failed_limits": json.loads(r[13]), "error": r[14], "fit": json.loads(r[15]),
                    "calibration": json.loads(r[16]), "measurement_count": r[17], "failed_step": r[18],
                    "calibration_state": r[19],
                    "verify": [{"angle_deg": a, "error_deg": e} for a, e in json.loads(r[20])],
                    "measurements": {m[0]: {"value": m[1], "unit": m[2], "low": m[3], "high": m[4], "verdict": m[5]}
                                     for m in ms},
                })
            return out

    def capture_csv(self, run_id: int) -> str:
        with self._lock:
            cur = self.conn.cursor()
            row = self._execute(cur, "SELECT capture_csv FROM runs WHERE id = ?", (run_id,)).fetchone()
        return row[0] if row else ""

    def close(self) -> None:
        try:
            self.conn.close()
        except self._errors:
            pass


def _now_utc() -> str:
    import datetime as _dt
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def this_host() -> str:
    import socket
    return socket.gethostname()


def run_is_stale(row: dict[str, Any], now_utc: str | None = None) -> bool:
    """A run in progress whose process is dead: gone from this host, or silent past STALE_AFTER_S."""
    import datetime as _dt

    from drivers.portlock import pid_alive
    if row.get("host") == this_host() and not pid_alive(int(row.get("pid") or 0)):
        return True
    try:
        beat = _dt.datetime.fromisoformat(row.get("heartbeat_utc") or "")
    except ValueError:
        return True
    now = _dt.datetime.fromisoformat(now_utc) if now_utc else _dt.datetime.now(_dt.UTC)
    return (now - beat).total_seconds() > STALE_AFTER_S


# names of URL parts that can carry a secret: a password in any spelling, a token, a key, libpq's options (which
# can set a password: options=-c password=...), credentials, auth
_SECRET_NAME = r"(?:ssl)?pass(?:word|wd|phrase)?|pwd|secret\w*|\w*token|\w*key|options|credentials?|auth\w*"
_SECRET_KEYS = re.compile(rf"(?i)\b({_SECRET_NAME})(\s*=\s*)('[^']*'|[^&;\s]*)")
_SECRET_KEY_NAME = re.compile(rf"(?i)^(?:{_SECRET_NAME})$")


def _secret_values(url: str) -> list[str]:
    """Every secret a database URL carries, as written and percent-decoded: the userinfo's password and the
    value of each query key named like a secret (longest first, so a decoded form never leaves a tail)."""
    found: set[str] = set()
    if not url:
        return []
    netloc = url.split("://", 1)[1].split("/", 1)[0] if "://" in url else ""
    if "@" in netloc:
        userinfo = netloc.rpartition("@")[0]
        if ":" in userinfo:
            found.add(userinfo.partition(":")[2])
    query = url.split("?", 1)[1] if "?" in url else url  # a key=value connection string is all "query"
    for piece in re.split(r"[&;\s]+", query):
        key, sep, value = piece.partition("=")
        if sep and _SECRET_KEY_NAME.match(urllib.parse.unquote(key).strip()):
            found.add(value.strip("'"))
    out = set()
    for value in found:
        for form in (value, urllib.parse.unquote(value), urllib.parse.unquote_plus(value)):
            out.add(form)
            out.update(m.group(3).strip("'") for m in _SECRET_KEYS.finditer(form))  # options=-c password=X: X
    return sorted((v for v in out if len(v) >= 3), key=len, reverse=True)


def redact_url(url: str) -> str:
    """A database URL fit to print: the password of user:password@ and the value of every key named like a
    secret (password=, options=, token=, ... in the query or a key=value string) replaced by ***, whatever
    their percent-encoding; a URL that does not parse shows its scheme only."""
    text = url
    for secret in _secret_values(url):
        text = text.replace(secret, "***")
    text = _SECRET_KEYS.sub(lambda m: f"{m.group(1)}{m.group(2)}***", text)
    try:
        parts = urllib.parse.urlsplit(text)
        _ = parts.port  # raises on a malformed host:port
    except ValueError:
        scheme = text.split("://", 1)[0] if "://" in text else ""
        return f"{scheme}://(a malformed URL, not shown)" if scheme else "(a malformed URL, not shown)"
    if "@" in parts.netloc:
        userinfo, _, host = parts.netloc.rpartition("@")
        user, sep, _password = userinfo.partition(":")
        netloc = f"{user}:***@{host}" if sep else parts.netloc
        text = urllib.parse.urlunsplit(parts._replace(netloc=netloc))
    query = urllib.parse.urlsplit(text).query if "://" in text else ""
    if query:  # a key named like a secret but percent-encoded (pass%77ord=...): its value too
        masked = "&".join(f"{k}=***" if "=" in piece and _SECRET_KEY_NAME.match(urllib.parse.unquote(k).strip())
                          else piece for piece in query.split("&") for k in [piece.partition("=")[0]])
        text = text.replace(query, masked, 1)
    return text


def _redact(url: str) -> str:
    return redact_url(url)


def redact_text(text: str, url: str) -> str:
    """``text`` (e.g. a driver's or library's error message) with ``url``, and every secret it carries in any
    form the message may quote (as written, percent-decoded, key=value), hidden."""
    if url:
        text = text.replace(url, redact_url(url))
        for secret in _secret_values(url):
            text = text.replace(secret, "***")
    return _SECRET_KEYS.sub(lambda m: f"{m.group(1)}{m.group(2)}***", text)


# --- summaries --------------------------------------------------------------------------------------

def cpk(values: Sequence[float], low: float | None, high: float | None) -> float | None:
    """Process capability: min(USL - mean, mean - LSL) / (3 sigma); None without limits or spread."""
    v = [x for x in values if x is not None and math.isfinite(x)]
    if len(v) < 2 or (low is None and high is None):
        return None
    mean = sum(v) / len(v)
    sigma = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1))
    if sigma == 0:
        return None
    sides = [(high - mean) if high is not None else math.inf, (mean - low) if low is not None else math.inf]
    return min(sides) / (3 * sigma)


_JUDGED = (Verdict.PASS.value, Verdict.MARGINAL.value, Verdict.FAIL.value)


def _first_pass_counts(runs: list[dict[str, Any]]) -> tuple[int, int]:
    """(boards judged at least once, boards whose first judged run passed), runs in recorded order."""
    first: dict[str, str] = {}
    for r in sorted(runs, key=lambda r: r.get("id", 0)):
        if r["verdict"] in _JUDGED:
            first.setdefault(r["board_serial"], r["verdict"])
    return len(first), sum(1 for v in first.values() if v != Verdict.FAIL.value)


CPK_MIN_N = 30  # below this many values a Cpk is shown as indicative only (the usual rule of thumb)


def cpk_interval(value: float | None, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """Approximate 95 % confidence interval of an estimated Cpk (Bissell 1990):
    Cpk +/- z sqrt(1 / (9 n) + Cpk^2 / (2 (n - 1))). At n = 30 and Cpk 1.33 it spans +/-0.36."""
    if value is None or n < 2:
        return None
    half = z * math.sqrt(1.0 / (9.0 * n) + value * value / (2.0 * (n - 1)))
    return value - half, value + half


def _distribution(name: str, judged_runs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """n, mean, min, max, std, the limits, Cpk (with its interval and whether n is enough) of one
    measurement over the judged runs that measured it, its MARGINAL and FAIL counts, and its values
    in run order (for histograms and control charts)."""
    entries = [(r.get("id", 0), r["measurements"][name]) for r in judged_runs if name in r["measurements"]]
    measured = [(i, e) for i, e in entries if e["value"] is not None and e["verdict"] != Judgement.NOT_MEASURED.value]
    values = [e["value"] for _, e in measured]
    if not values:
        return None
    low, high = entries[-1][1]["low"], entries[-1][1]["high"]
    mean = sum(values) / len(values)
    std = math.sqrt(sum((x - mean) ** 2 for x in values) / (len(values) - 1)) if len(values) > 1 else 0.0
    c = cpk(values, low, high)
    return {"n": len(values), "mean": mean, "min": min(values), "max": max(values), "std": std,
            "low": low, "high": high, "unit": entries[-1][1].get("unit", ""), "cpk": c,
            "cpk_interval": cpk_interval(c, len(values)), "cpk_small_n": len(values) < CPK_MIN_N,
            "marginal": sum(1 for _, e in measured if e["verdict"] == Judgement.MARGINAL.value),
            "failed": sum(1 for _, e in measured if e["verdict"] == Judgement.FAIL.value),
            "run_ids": [i for i, _ in measured], "values": values}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts by verdict, yield and first-pass yield, and the distribution of every measurement.

    The yield counts the judged runs only (PASS, MARGINAL, FAIL): an ERROR or ABORTED run says
    nothing about the board. The first-pass yield is the share of boards (serial numbers) whose
    first judged run passed, runs in the order they were recorded.
    """
    by_verdict = {v.value: 0 for v in Verdict}
    for r in runs:
        by_verdict[r["verdict"]] = by_verdict.get(r["verdict"], 0) + 1
    passed = by_verdict[Verdict.PASS.value] + by_verdict[Verdict.MARGINAL.value]
    judged = passed + by_verdict[Verdict.FAIL.value]
    boards, first_passed = _first_pass_counts(runs)
    # the distributions (and Cpk) of judged runs only: an ERROR run's figures may come from a faulty stage
    judged_runs = [r for r in runs if r["verdict"] in _JUDGED]
    params = {}
    for name in sorted({name for r in judged_runs for name in r["measurements"]}):
        distribution = _distribution(name, judged_runs)
        if distribution is not None:
            params[name] = distribution
    failures: dict[str, int] = {}
    for r in runs:
        for name in r["failed_limits"]:
            failures[name] = failures.get(name, 0) + 1
    return {"runs": len(runs), "judged": judged, "passed": passed, "failed": by_verdict[Verdict.FAIL.value],
            "errors": by_verdict[Verdict.ERROR.value], "aborted": by_verdict[Verdict.ABORTED.value],
            "by_verdict": by_verdict, "yield": (passed / judged) if judged else None,
            "boards": boards, "first_pass_yield": (first_passed / boards) if boards else None,
            "failures_by_limit": failures, "parameters": params}


def runs_to_csv(runs: Iterable[dict[str, Any]]) -> str:
    runs = list(runs)
    names = sorted({name for r in runs for name in r["measurements"]})
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    base = ["id", "run_uuid", "board_serial", "firmware_version", "software_version", "station_id", "operator",
            "fixture", "started_utc", "finished_utc", "limits_version", "verdict", "failed_step", "calibration_state",
            "failed_limits", "error"]
    writer.writerow(base + names)
    for r in runs:
        row = [r[k] if k != "failed_limits" else ";".join(r[k]) for k in base]
        row += [r["measurements"].get(n, {}).get("value", "") for n in names]
        writer.writerow(row)
    return out.getvalue()
