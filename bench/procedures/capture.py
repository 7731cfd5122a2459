"""Rotation captures: the rows a calibration is fitted from, their CSV form, and their coverage.

CSV: optional ``# key: value`` metadata lines, then a header row, then one reading per row.
Columns x, y (required), z, pitch_deg, roll_deg, heading_deg (the known angle), weight (the
row's relative weight in the fit: a capture taken while the table turned weighs each row by its
angle's and field's uncertainty), flagged (1: saturated or upset, kept out of fits). Other
columns are ignored and said so. Metadata keys are lower case; ``unit`` is the field unit of
x, y, z (``A/m``, ``uT``, ``G``, ``counts``...); ``capture`` also writes ``source``, ``board_serial``,
``measurement_mode`` and, when known, ``temperature_c``. Other ``#`` lines are comments. A capture measured
through the feedback loop (``measurement_mode: feedback``) also carries current_x_ma,
current_y_ma (current_z_ma), the compensation currents that nulled each reading, and
temperature_c, the board temperature the coil factor was taken at; a file without the
metadata line is a feedback capture when it has the current columns.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.algorithms.fit import coverage_2d, coverage_3d, fit_sphere, missing_directions
from bench.algorithms.tilt import pitch_roll_deg
from bench.procedures.measure import MeasurementMode, measure_field
from drivers import CompassBoard
from drivers.stage import Stage
from firmware_protocol.messages import Axis

FEEDBACK_COLUMNS = ("current_x_ma", "current_y_ma", "current_z_ma", "temperature_c")
KNOWN_COLUMNS = ("x", "y", "z", "pitch_deg", "roll_deg", "heading_deg", "weight", "flagged") + FEEDBACK_COLUMNS
MAX_CSV_ROWS = 2_000_000


class CaptureFileError(ValueError):
    """A capture file that cannot be read as one: names the line and column."""


@dataclass
class Capture:
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    z: list[float] | None = None
    pitch_deg: list[float] | None = None
    roll_deg: list[float] | None = None
    heading_deg: list[float] | None = None
    flagged: list[bool] = field(default_factory=list)
    ignored_columns: tuple[str, ...] = ()
    metadata: dict[str, str] = field(default_factory=dict)  # the file's "# key: value" lines
    lines: list[int] = field(default_factory=list)  # the file line of each reading (when read from a file)
    current_x_ma: list[float] | None = None
    current_y_ma: list[float] | None = None
    current_z_ma: list[float] | None = None
    temperature_c: list[float] | None = None
    weight: list[float] | None = None  # per row, relative (None: all alike)

    @property
    def mode(self) -> str:
        """'feedback' or 'open_loop': as the file states (``# measurement_mode:``), else 'feedback' when
        the rows carry the coil currents that measured them."""
        stated = self.metadata.get("measurement_mode")
        if stated in ("feedback", "open_loop"):
            return stated
        return "feedback" if self.current_x_ma is not None else "open_loop"

    @property
    def unit(self) -> str | None:
        """The field unit the capture states (``# unit:``), or None."""
        return self.metadata.get("unit") or None

    def __len__(self) -> int:
        return len(self.x)

    @property
    def dims(self) -> int:
        return 3 if self.z is not None else 2

    def field_array(self) -> np.ndarray:
        cols = [self.x, self.y] + ([self.z] if self.z is not None else [])
        return np.column_stack([np.asarray(c, dtype=float) for c in cols]) if len(self) else np.zeros((0, self.dims))

    def columns(self) -> list[str]:
        out = ["x", "y"]
        for name in ("z", "pitch_deg", "roll_deg", "heading_deg", "weight") + FEEDBACK_COLUMNS:
            if getattr(self, name) is not None:
                out.append(name)
        return out + ["flagged"]

    def append(self, b: Sequence[float], *, heading: float | None = None, pitch: float | None = None,
               roll: float | None = None, flagged: bool = False, current_ma: Sequence[float] | None = None,
               temperature_c: float | None = None) -> None:
        self.x.append(float(b[0]))
        self.y.append(float(b[1]))
        if len(b) > 2:
            if self.z is None:
                self.z = []
            self.z.append(float(b[2]))
        currents = list(current_ma) if current_ma is not None else []
        extra = [(f"current_{a}_ma", currents[i] if i < len(currents) else None) for i, a in enumerate("xyz")]
        for name, value in [("heading_deg", heading), ("pitch_deg", pitch), ("roll_deg", roll),
                            ("temperature_c", temperature_c), *extra]:
            if value is not None:
                if getattr(self, name) is None:
                    setattr(self, name, [])
                getattr(self, name).append(float(value))
        self.flagged.append(bool(flagged))

    # --- CSV -------------------------------------------------------------------------------------
    def to_csv_text(self) -> str:
        out = io.StringIO()
        for key, value in self.metadata.items():
            out.write(f"# {key}: {value}\n")
        writer = csv.writer(out, lineterminator="\n")
        names = self.columns()
        writer.writerow(names)
        for i in range(len(self)):
            row: list[int | str] = []
            for name in names:
                if name == "flagged":
                    row.append(int(self.flagged[i]))
                else:
                    row.append(repr(float(getattr(self, name)[i])))
            writer.writerow(row)
        return out.getvalue()

    def write_csv(self, path: str | os.PathLike[str]) -> None:
        """Atomically: a killed capture leaves the old file or the whole new one, never half."""
        write_atomic(Path(path), self.to_csv_text())


def write_atomic(path: Path, text: str) -> None:
    """Kept for callers of the old name: the one output writer is bench.common.output.write_atomic."""
    from bench.common.output import write_atomic as _write
    _write(path, text)


def read_csv(path: str | os.PathLike[str]) -> Capture:
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            return parse_csv(handle.read(), str(path))
    except FileNotFoundError:
        raise CaptureFileError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise CaptureFileError(f"{path}: not a text (UTF-8) CSV file") from None
    except IsADirectoryError:
        raise CaptureFileError(f"{path}: is a directory, not a CSV file") from None


def _metadata_line(line: str) -> tuple[str, str] | None:
    body = line.lstrip()[1:].strip()
    key, sep, value = body.partition(":")
    key = key.strip().lower()
    if not sep or not key or " " in key:
        return None  # a comment
    return key, value.strip()


STREAM_FIELD_COLUMNS = {"x_field_a_per_m": "x", "y_field_a_per_m": "y", "z_field_a_per_m": "z"}


def _header(row: list[str], name: str, line_no: int) -> dict[str, int]:
    names = [h.strip().lower() for h in row]
    if "x" not in names and "y" not in names:  # a `stream` CSV: its fields are <axis>_field_a_per_m
        names = [STREAM_FIELD_COLUMNS.get(n, n) for n in names]
    where = f"{name}: line {line_no}"
    if "x" not in names or "y" not in names:
        raise CaptureFileError(f"{where}: the header needs columns x and y (found {','.join(names) or 'none'})")
    if len(set(names)) != len(names):
        raise CaptureFileError(f"{where}: a column name appears twice")
    index = {n: i for i, n in enumerate(names)}
    if ("pitch_deg" in index) != ("roll_deg" in index):
        raise CaptureFileError(f"{where}: pitch_deg and roll_deg come together")
    if ("current_x_ma" in index) != ("current_y_ma" in index):
        raise CaptureFileError(f"{where}: current_x_ma and current_y_ma come together")
    return index


_NUMERIC = ("x", "y", "z", "pitch_deg", "roll_deg", "heading_deg", "weight", *FEEDBACK_COLUMNS)


def _csv_reading(row: list[str], index: dict[str, int], name: str, line_no: int) -> tuple[dict[str, float], bool]:
    if len(row) != len(index):
        raise CaptureFileError(f"{name}: line {line_no}: {len(row)} fields, the header has {len(index)}")
    values = {}
    for col in _NUMERIC:
        if col not in index:
            continue
        cell = row[index[col]].strip()
        try:
            value = float(cell)
        except ValueError:
            raise CaptureFileError(f"{name}: line {line_no}: {col}={cell!r} is not a number") from None
        if not math.isfinite(value):
            raise CaptureFileError(f"{name}: line {line_no}: {col}={cell!r} is not finite")
        values[col] = value
    flag = row[index["flagged"]].strip() if "flagged" in index else "0"
    if flag not in ("0", "1", ""):
        raise CaptureFileError(f"{name}: line {line_no}: flagged={flag!r} must be 0 or 1")
    return values, flag == "1"


def _new_capture(index: dict[str, int], metadata: dict[str, str]) -> Capture:
    capture = Capture(ignored_columns=tuple(n for n in index if n not in KNOWN_COLUMNS), metadata=metadata)
    for col in ("z", "pitch_deg", "roll_deg", "heading_deg", "weight", *FEEDBACK_COLUMNS):
        if col in index:
            setattr(capture, col, [])
    return capture


def _fill(capture: Capture, rows: list[list[str]], lines: list[int], index: dict[str, int], name: str) -> None:
    """Every reading at once (numpy); on any bad cell, the row-by-row reader names the first bad line."""
    try:
        table = np.array([[row[index[c]] for c in _NUMERIC if c in index] for row in rows], dtype=float)
        flags = [row[index["flagged"]].strip() for row in rows] if "flagged" in index else []
        fast = bool(np.all(np.isfinite(table))) and set(flags) <= {"0", "1", ""}
    except ValueError:
        fast = False
    if not fast:
        for row, line_no in zip(rows, lines, strict=True):
            _csv_reading(row, index, name, line_no)  # raises on the first bad row
        raise CaptureFileError(f"{name}: unreadable readings")  # not reached: the loop names the bad row
    for k, col in enumerate(c for c in _NUMERIC if c in index):
        values = table[:, k].tolist() if len(rows) else []
        if col in ("x", "y"):
            getattr(capture, col).extend(values)
        else:
            setattr(capture, col, values)
    capture.flagged = [f == "1" for f in flags] if flags else [False] * len(rows)
    capture.lines = list(lines)


def parse_csv(text: str, name: str = "capture") -> Capture:
    """A capture from CSV text; every error names the line (and the column) that is wrong."""
    metadata: dict[str, str] = {}
    capture: Capture | None = None
    index: dict[str, int] = {}
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        for line_no, row in enumerate(csv.reader(io.StringIO(text)), start=1):
            if row and row[0].lstrip().startswith("#"):
                item = _metadata_line(",".join(row)) if capture is None else None
                if item is not None:
                    metadata[item[0]] = item[1]
            elif not row or all(not cell.strip() for cell in row):
                continue
            elif capture is None:
                index = _header(row, name, line_no)
                capture = _new_capture(index, metadata)
            elif len(rows) >= MAX_CSV_ROWS:
                raise CaptureFileError(f"{name}: more than {MAX_CSV_ROWS} rows")
            elif len(row) != len(index):
                raise CaptureFileError(f"{name}: line {line_no}: {len(row)} fields, the header has {len(index)}")
            else:
                rows.append(row)
                lines.append(line_no)
    except csv.Error as exc:
        raise CaptureFileError(f"{name}: {exc}") from None
    if capture is None:
        raise CaptureFileError(f"{name}: empty file; expected a header row such as 'x,y' or 'x,y,z'"
                               + (" after the # lines" if metadata else ""))
    if not rows:
        raise CaptureFileError(f"{name}: a header but no readings")
    _fill(capture, rows, lines, index, name)
    return capture


# --- coverage ------------------------------------------------------------------------------------

def coverage(capture: Capture) -> tuple[float, str]:
    """(fraction covered, what is missing) for a live display: sectors of the circle, or of the sphere."""
    if len(capture) < 3:
        return 0.0, "too few readings yet"
    v = capture.field_array()
    if capture.heading_deg is not None:  # a turntable: the known angles say what is covered
        have = set((np.round(np.asarray(capture.heading_deg) % 360, 6) // 15).astype(int))
        missing = [k for k in range(24) if k not in have]
        return len(have) / 24, "missing: " + _ranges(missing) if missing else "full circle"
    if capture.dims == 2:
        center = fit_sphere(v)[0] if len(capture) >= 4 else v.mean(axis=0)
        frac = coverage_2d(v, center)
        angles = np.degrees(np.arctan2(v[:, 1] - center[1], v[:, 0] - center[0])) % 360
        have = set((angles // 15).astype(int))
        missing = [k for k in range(24) if k not in have]
        return frac, "missing: " + _ranges(missing) if missing else "full circle"
    center = fit_sphere(v)[0] if len(capture) >= 5 else v.mean(axis=0)
    frac = coverage_3d(v, center)
    gaps = missing_directions(v, center)
    return frac, (f"{len(gaps)} of 32 sphere cells empty" if len(gaps) else "whole sphere")


def _ranges(sectors: list[int]) -> str:
    out: list[str] = []
    runs: list[list[int]] = []
    for s in sectors:
        if runs and s == runs[-1][-1] + 1:
            runs[-1].append(s)
        else:
            runs.append([s])
    out = [f"{run[0] * 15}-{(run[-1] + 1) * 15} deg" for run in runs]
    return ", ".join(out)


# --- procedures ----------------------------------------------------------------------------------

Progress = Callable[[int, int, str], None]


def _reading(board: CompassBoard, averaging: int, accel_tilt: np.ndarray | None,
             mode: MeasurementMode | None = None) -> tuple:
    r = measure_field(board, averaging=averaging, mode=mode)
    pitch = roll = None
    if board.info.accelerometer and Axis.Z in board.info.axes:
        f = np.array(board.read_accel(4).as_tuple())
        if accel_tilt is not None:
            f = accel_tilt @ f
        p, q = pitch_roll_deg(f)
        pitch, roll = float(p), float(q)
    return r.field_a_per_m, pitch, roll, r.flagged, r.current_ma, r.temperature_c


def level_accel(board: CompassBoard, stage: Stage | None, readings: int = 10) -> np.ndarray | None:
    """The accelerometer's mean level reading (board level on the stage), or None without one."""
    if not board.info.accelerometer:
        return None
    if stage is not None:
        stage.move_to(0.0, 0.0, 0.0)
    return np.mean([board.read_accel(4).as_tuple() for _ in range(readings)], axis=0)


def capture_turntable(board: CompassBoard, stage: Stage, angles_deg: Iterable[float], *, averaging: int = 16,
                      accel_tilt: np.ndarray | None = None, progress: Progress | None = None,
                      mode: MeasurementMode | None = None, into: Capture | None = None) -> Capture:
    """Step the stage through known headings; each row records the angle as heading_deg.

    ``mode`` None: feedback where the board has compensation coils, else open loop. ``into``: the
    capture to fill (a live view reads it at each progress event), else a new one."""
    angles = list(angles_deg)
    capture = Capture() if into is None else into
    for i, angle in enumerate(angles):
        stage.move_to(float(angle))
        b, pitch, roll, clipped, current, temperature = _reading(board, averaging, accel_tilt, mode)
        capture.append(b, heading=float(angle) % 360.0, pitch=pitch, roll=roll, flagged=clipped, current_ma=current,
                       temperature_c=temperature)
        if progress:
            progress(i + 1, len(angles), coverage(capture)[1])
    return capture


def tumble_attitudes(count: int, max_tilt_deg: float, seed: int = 0) -> list[tuple[float, float, float]]:
    """A deterministic path of (heading, pitch, roll) covering headings and tilts up to the limit.

    Up to 90 degrees pitch and roll both span the limit. Beyond it the hand turns the board over:
    roll spans up to 180 degrees (upside down) and pitch stays within 90, which with every heading
    is every attitude, so a tumble of 180 points the field in every direction of the board.
    """
    rng = np.random.default_rng(seed)
    pitch_limit_deg = min(max_tilt_deg, 90.0)
    out = []
    for i in range(count):
        heading = (i * 360.0 * 0.618034) % 360.0
        pitch = float(rng.uniform(-pitch_limit_deg, pitch_limit_deg))
        roll = float(rng.uniform(-max_tilt_deg, max_tilt_deg))
        out.append((heading, pitch, roll))
    return out


def capture_free(board: CompassBoard, count: int, *, stage: Stage | None = None, max_tilt_deg: float = 0.0,
                 averaging: int = 16, interval_s: float = 0.0, accel_tilt: np.ndarray | None = None,
                 progress: Progress | None = None, seed: int = 0, mode: MeasurementMode | None = None,
                 into: Capture | None = None) -> Capture:
    """Readings while the board is turned by hand (no known angles). With a simulated stage the
    'hand' follows :func:`tumble_attitudes` (level when max_tilt_deg is 0). ``into``: the capture
    to fill (a live view reads it, and keeps it when it stops the capture early), else a new one."""
    capture = Capture() if into is None else into
    path = tumble_attitudes(count, max_tilt_deg, seed)
    for i in range(count):
        if stage is not None:
            h, p, r = path[i]
            stage.move_to(h, p if stage.supports_tilt else 0.0, r if stage.supports_tilt else 0.0)
        elif interval_s > 0:
            board.clock.sleep(interval_s)
        b, pitch, roll, clipped, current, temperature = _reading(board, averaging, accel_tilt, mode)
        capture.append(b, pitch=pitch, roll=roll, flagged=clipped, current_ma=current, temperature_c=temperature)
        if progress:
            progress(i + 1, count, coverage(capture)[1])
    return capture
