"""Rotation captures on a board, and their coverage; the file format is bench.procedures.capture_file.

The capture's rows and their CSV (reading real files as they come) live in capture_file, which
imports numpy alone: the offline ``fit`` and ``apply`` read files without loading the drivers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from bench.algorithms.fit import coverage_2d, coverage_3d, fit_sphere, missing_directions
from bench.algorithms.tilt import pitch_roll_deg
from bench.procedures.capture_file import (  # noqa: F401  (the capture's file format, under its old names)
    FEEDBACK_COLUMNS,
    KNOWN_COLUMNS,
    MAX_CSV_ROWS,
    Capture,
    CaptureFileError,
    parse_csv,
    read_csv,
    write_atomic,
)
from bench.procedures.measure import MeasurementMode, measure_field
from drivers import CompassBoard
from drivers.stage import Stage
from firmware_protocol.messages import Axis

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
