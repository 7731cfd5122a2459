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
import re
import threading
import urllib.parse
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.station.outcome import CalibrationState, Judgement, Verdict

DEFAULT_DB_URL = "sqlite:///compass-results.sqlite"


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
)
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


class ResultsStore:
    """One results database; safe to share between fixture threads (one lock per store)."""

    def __init__(self, url: str = DEFAULT_DB_URL, *, must_exist: bool = False) -> None:
        self.url = url
        self.kind, target = parse_db_url(url)
        self._lock = threading.Lock()
        if self.kind == "sqlite":
            import sqlite3
            path = Path(target)
            if path.parent and not path.parent.exists():
                raise ResultsError(f"--db {url!r}: the folder {path.parent} does not exist")
            if must_exist and not path.is_file():
                raise ResultsError(f"--db {url!r}: no such database file {target} (calibrate creates one; "
                                   f"check the name)")
            try:
                self.conn: Any = sqlite3.connect(target, timeout=30.0, check_same_thread=False, isolation_level=None)
                self.conn.execute("PRAGMA journal_mode=WAL")
                self.conn.execute("PRAGMA synchronous=FULL")
                self.conn.execute("PRAGMA foreign_keys=ON")
            except sqlite3.Error as exc:
                raise ResultsError(f"--db {url!r}: cannot open: {exc}") from None
            self._param = "?"
            self._serial = "INTEGER"
            self._errors: tuple[type[BaseException], ...] = (sqlite3.Error,)
        else:
            try:
                import psycopg
            except ImportError:
                raise ResultsError("PostgreSQL results need psycopg: pip install 'psycopg[binary]'") from None
            try:
                self.conn = psycopg.connect(target, autocommit=True, connect_timeout=10)
            except psycopg.Error as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise ResultsError(f"--db {_redact(url)}: cannot connect: {redact_text(first, url)}") from None
            self._param = "%s"
            self._serial = "BIGSERIAL"
            self._errors = (psycopg.Error,)
        self._migrate()

    # --- plumbing -------------------------------------------------------------------------------
    def _sql(self, text: str) -> str:
        return text.replace("?", self._param)

    def _execute(self, cur: Any, text: str, params: Sequence[Any] = ()) -> Any:
        cur.execute(self._sql(text), tuple(params))
        return cur

    def _begin(self, cur: Any) -> None:
        cur.execute("BEGIN IMMEDIATE" if self.kind == "sqlite" else "BEGIN")

    def _migrate(self) -> None:
        with self._lock:
            cur = self.conn.cursor()
            try:
                self._begin(cur)
                cur.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
                cur.execute("SELECT version FROM schema_version")
                row = cur.fetchone()
                current = row[0] if row else 0
                if current > SCHEMA_VERSION:
                    raise ResultsError(f"--db {_redact(self.url)}: schema version {current} is newer than this tool's "
                                       f"{SCHEMA_VERSION}: upgrade compass-bench")
                for version, _, statements in MIGRATIONS:
                    if version <= current:
                        continue
                    for statement in statements:
                        cur.execute(statement.format(serial=self._serial))
                if row is None:
                    cur.execute(self._sql("INSERT INTO schema_version (version) VALUES (?)"), (SCHEMA_VERSION,))
                else:
                    cur.execute(self._sql("UPDATE schema_version SET version = ?"), (SCHEMA_VERSION,))
                cur.execute("COMMIT")
            except self._errors as exc:
                cur.execute("ROLLBACK")
                raise ResultsError(f"--db {_redact(self.url)}: schema migration failed: "
                                   f"{redact_text(str(exc), self.url)}") from None
            except BaseException:
                cur.execute("ROLLBACK")
                raise

    @property
    def schema_version(self) -> int:
        cur = self.conn.cursor()
        cur.execute("SELECT version FROM schema_version")
        return int(cur.fetchone()[0])

    # --- writing ---------------------------------------------------------------------------------
    def record(self, run: RunRecord) -> int:
        """Store one board's run in a single transaction; returns its id."""
        with self._lock:
            cur = self.conn.cursor()
            try:
                self._begin(cur)
                values = (run.run_uuid, run.board_serial, run.firmware_version, run.software_version, run.station_id,
                          run.operator, run.fixture, run.port, run.started_utc, run.finished_utc, run.limits_version,
                          run.verdict.value, json.dumps(run.failed_limits), run.error, json.dumps(run.fit),
                          json.dumps(run.calibration), run.capture_csv, 0, len(run.measurements), run.failed_step,
                          run.calibration_state.value, json.dumps([list(p) for p in run.verify]))
                text = ("INSERT INTO runs (run_uuid, board_serial, firmware_version, software_version, station_id, "
                        "operator, fixture, port, started_utc, finished_utc, limits_version, verdict, failed_limits, "
                        "error, fit_json, calibration_json, capture_csv, complete, measurement_count, failed_step, "
                        "calibration_state, verify_json) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
                if self.kind == "postgresql":
                    self._execute(cur, text + " RETURNING id", values)
                    run_id = int(cur.fetchone()[0])
                else:
                    self._execute(cur, text, values)
                    run_id = int(cur.lastrowid or 0)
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

    # --- reading ---------------------------------------------------------------------------------
    def runs(self, *, serial: str | None = None, verdict: str | None = None, station: str | None = None,
             limit: int | None = None) -> list[dict[str, Any]]:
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
                + " AND ".join(where) + " ORDER BY id")
        if limit:
            text += f" LIMIT {int(limit)}"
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


_SECRET_KEYS = re.compile(r"(?i)\b((?:ssl)?pass(?:word|wd)?|pwd|secret|token)(\s*=\s*)('[^']*'|[^&;\s]*)")


def redact_url(url: str) -> str:
    """A database URL fit to print: the password of user:password@, any password= (query or key=value
    form) replaced by ***; a URL that does not parse shows its scheme only."""
    text = _SECRET_KEYS.sub(lambda m: f"{m.group(1)}{m.group(2)}***", url)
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
    return text


def _redact(url: str) -> str:
    return redact_url(url)


def redact_text(text: str, url: str) -> str:
    """``text`` (e.g. a driver's error message) with ``url`` and any password in it hidden."""
    if url:
        text = text.replace(url, redact_url(url))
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
