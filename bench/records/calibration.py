"""Calibration records in use: made from a fit, applied to readings (pure functions).

The record's layout is the wire contract (firmware_protocol.calibration); this module is
what the host does with one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bench import __version__
from bench.algorithms import kmz52
from bench.algorithms.direction import heading_deg, wrap_deg
from bench.algorithms.fit import Exclusion, FitResult
from bench.algorithms.tilt import pitch_roll_deg, tilt_compensated_heading_deg
from drivers.errors import ExitCode
from firmware_protocol import precompiled
from firmware_protocol.calibration import (
    COIL_AXES,
    IDENTITY3,
    CalibrationRecord,
    coil_tempco_fields,
)

if TYPE_CHECKING:  # numpy.typing costs a fresh process 2 ms; it is for the annotations only
    from numpy.typing import ArrayLike


def _pad3(matrix: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    m = np.eye(3)
    a = np.array(matrix)
    m[: a.shape[0], : a.shape[1]] = a
    return tuple(tuple(float(x) for x in row) for row in m)


def record_from_fit(fit: FitResult, *, unit: str = "A/m", created_by: str = "", board_serial: str = "",
                    accel_alignment: np.ndarray | None = None, declination_deg: float | None = None,
                    now: float | None = None, lines: Sequence[int] | None = None,
                    measurement_mode: str = "open_loop", calibration_temperature_c: float | None = None,
                    coil_tempco_pct_per_k: Mapping[str, float] | None = None) -> CalibrationRecord:
    """The calibration record of a fit; its report holds the gates, notes and the readings kept out.

    ``coil_tempco_pct_per_k`` (axis 'x', 'y', 'z' -> %/K) is each compensation coil's measured
    field-factor tempco: given (non-empty), the record is format 3 and holds them (a feedback
    record only); left out, it is format 2 and a host uses the note's 0.01 %/K.

    ``lines`` maps each reading to its line in the capture file, so ``report.excluded``
    names both (``row``: the reading's index from 0, ``line``: the file line).
    """
    report = {"gates": [_finite_dict(g.as_dict()) for g in fit.gates], "notes": list(fit.notes),
              "offset_sigma": [x if math.isfinite(x) else None for x in fit.offset_sigma],
              "n_excluded": fit.n_excluded, "excluded": excluded_rows(fit.excluded, lines), **fit.extra}
    return CalibrationRecord(
        model=fit.model.name, dims=fit.dims, offset=fit.offset, matrix=_pad3(fit.matrix),
        rotation=_pad3(fit.rotation),
        accel_alignment=IDENTITY3 if accel_alignment is None else tuple(tuple(float(x) for x in r)
                                                                        for r in accel_alignment),
        heading_offset_deg=_wrap180(fit.heading_offset_deg), declination_deg=declination_deg,
        field_strength=fit.field_strength, residual_rms=fit.residual_rms, coverage=fit.coverage,
        n_points=fit.n_points, created_unix_s=time.time() if now is None else now, unit=unit,
        created_by=(created_by or f"compass-bench {__version__}")[:32], board_serial=board_serial[:16],
        measurement_mode=measurement_mode, calibration_temperature_c=calibration_temperature_c,
        **coil_tempco_fields(coil_tempco_pct_per_k), report=report).check_ranges()  # fit --out and the station


def _wrap180(angle_deg: float) -> float:
    """The same heading rotation within -180..+180 (PROTOCOL.md §5.1), an angle that is not finite kept as it is."""
    angle = float(angle_deg)
    return float(wrap_deg(angle)) if math.isfinite(angle) and not -180.0 <= angle <= 180.0 else angle


def coil_tempco_text(record: CalibrationRecord) -> str:
    """For people: the coil tempcos a feedback record holds, and what is used for a coil it leaves out ('' for
    an open-loop record, where the coils play no part)."""
    if record.measurement_mode != "feedback":
        return ""
    measured = record.measured_coil_tempcos()
    axes = COIL_AXES[:record.dims]
    nominal = f"the note's {kmz52.COIL_TEMPCO_PCT_PER_K:g} %/K"
    if not measured:
        return f"coil tempcos: not measured, {nominal} per coil (record format {record.format})"
    held = ", ".join(f"{a} {measured[a]:+.5f} %/K" for a in axes if a in measured)
    rest = [a for a in axes if a not in measured]
    tail = f"; {', '.join(rest)} not measured: {nominal}" if rest else ""
    return f"coil tempcos (measured, record format {record.format}): {held}{tail}"


class ModeMismatch(ValueError):
    """A calibration made in one measurement mode, asked to correct readings taken in the other."""

    exit_code = ExitCode.USAGE  # what was asked for cannot be done with this record (README, "Exit codes")


def check_mode(record: CalibrationRecord, mode: str, source: str = "the calibration") -> None:
    """Refuse, in one line naming both modes, to mix a record of one mode with readings of the other.

    Open-loop readings carry the bridge sensitivity S(T) of the board; feedback readings carry the
    coil field factor instead: a correction fitted to one is wrong by their ratio on the other.
    """
    if record.measurement_mode != mode:
        other = "with --open-loop" if record.measurement_mode == "open_loop" else "without --open-loop"
        raise ModeMismatch(f"{source} was made in {record.measurement_mode} mode but these readings are {mode} "
                           f"mode: measure {other} or calibrate again in {mode} mode")


COIL_SCALE_MISMATCH_MAX = 1e-5  # 0.001 % of scale: a heading error of a few 1e-4 deg (0.3 deg/% of dS)


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class StatedCoilTempcos:
    """The coil tempcos a feedback file (stream or capture) says its fields were converted with."""

    pct_per_k: dict[str, float]  # per axis of the file; the note's 0.01 %/K where it states none
    source: str  # its coil_tempco_source: option | calibration | nominal | none ('nominal' if it states none)
    nominal_axes: str = ""  # axes converted with the note's figure although the source is not 'nominal'

    def measured(self) -> dict[str, float]:
        """The given or measured ones (source option or calibration), for the record a fit of the file makes."""
        if self.source not in ("option", "calibration"):
            return {}
        return {a: v for a, v in self.pct_per_k.items() if a not in self.nominal_axes and math.isfinite(v)}


def stated_coil_tempcos(metadata: dict[str, str], axes: str) -> StatedCoilTempcos:
    """What a file's ``# coil_tempco_<axis>_pct_per_k`` / ``# coil_tempco_source`` lines say, for ``axes``
    ('xy', 'xyz'). A file that states none was converted with the note's 0.01 %/K, as every feedback file
    before record format 3 was; a value that is not a number is NaN (it agrees with nothing)."""
    out: dict[str, float] = {}
    for a in axes:
        text = metadata.get(f"coil_tempco_{a}_pct_per_k")
        try:
            out[a] = kmz52.COIL_TEMPCO_PCT_PER_K if text is None else float(text)
        except ValueError:
            out[a] = math.nan
    return StatedCoilTempcos(out, metadata.get("coil_tempco_source", "nominal"),
                             metadata.get("coil_tempco_nominal_axes", ""))


@dataclass(frozen=True)
class CoilTempcoCheck:
    """A feedback file's fields against a record: the coil tempcos each was made with, and the worst
    relative scale difference that makes at the file's temperatures (inf: temperatures unknown)."""

    stated: StatedCoilTempcos
    measured: dict[str, float]  # the record's measured ones on the file's axes
    worst_scale: float

    def describe(self) -> str:
        def fmt(d: dict[str, float]) -> str:
            return ", ".join(f"{a} {v:.6f}" for a, v in sorted(d.items()))
        stated = {a: v for a, v in self.stated.pct_per_k.items() if a in self.measured}
        return (f"its fields were converted with coil tempcos {fmt(stated)} %/K ({self.stated.source}), the "
                f"calibration holds the measured {fmt(self.measured)} %/K")


def coil_tempco_check(record: CalibrationRecord, metadata: dict[str, str], axes: str,
                      temperature_c: Sequence[float] | None) -> CoilTempcoCheck | None:
    """How a feedback file and a record with measured coil tempcos disagree, or None where they agree (or
    the record measured none, or the file's board had no temperature sensor: neither applied a tempco).
    The difference acts as (c_file - c_record) * (T - 25 degC) on the scale of each reading."""
    measured = {a: v for a, v in record.measured_coil_tempcos().items() if a in axes}
    stated = stated_coil_tempcos(metadata, axes)
    if not measured or stated.source == "none":
        return None
    diffs = [abs(stated.pct_per_k[a] - measured[a]) for a in measured]
    diff = max(diffs) if all(math.isfinite(d) for d in diffs) else math.inf  # a value no number: no agreement
    if diff <= 5e-7:  # the file states them to 6 decimals
        return None
    temps = np.asarray(temperature_c if temperature_c is not None else [], dtype=float)
    finite = temps.size and np.all(np.isfinite(temps))
    span = float(np.max(np.abs(temps - 25.0))) if finite else math.inf  # the coils' factor is reported at 25 degC
    worst = diff / 100.0 * span if math.isfinite(diff) else math.inf
    return CoilTempcoCheck(stated, measured, worst)


def _finite_dict(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def excluded_rows(excluded: Sequence[tuple[int, str]], lines: Sequence[int] | None = None) -> list[dict]:
    """``[{"row": i, "line": L, "reason": r}]`` for the readings a fit kept out (``line`` when known)."""
    out = []
    for i, reason in excluded:
        item: dict = {"row": int(i), "reason": str(reason)}
        if lines is not None and i < len(lines):
            item["line"] = int(lines[i])
        out.append(item)
    return out


def row_exclusions(record: CalibrationRecord, m: ArrayLike, flagged: Sequence[bool] | None = None
                   ) -> list[str | None]:
    """Why each reading would be kept out of a fit under this calibration, or None.

    flagged by the board, all zero (a failed read), or an outlier: its corrected magnitude
    off the field strength by more than the fit's ``report.outlier_limit`` (a record
    without one, e.g. read back from a board, checks only the first two).
    """
    v = np.atleast_2d(np.asarray(m, dtype=float))
    limit = record.report.get("outlier_limit") if record.report else None
    magnitude = np.linalg.norm(corrected_field(record, v), axis=1) / record.field_strength - 1.0
    out: list[str | None] = []
    for i in range(len(v)):
        if flagged is not None and flagged[i]:
            out.append(Exclusion.FLAGGED.value)
        elif np.all(v[i] == 0.0):
            out.append(Exclusion.ZERO.value)
        elif isinstance(limit, (int, float)) and abs(magnitude[i]) > limit:
            out.append(Exclusion.OUTLIER.value)
        else:
            out.append(None)
    return out


def corrected_field(record: CalibrationRecord, m: ArrayLike) -> np.ndarray:
    """corrected = rotation @ matrix @ (m - offset), for readings of 2 or 3 components."""
    v = np.atleast_2d(np.asarray(m, dtype=float))
    n = v.shape[1]
    full = np.zeros((len(v), 3))
    full[:, :n] = v
    c = (full - np.array(record.offset)) @ np.array(record.matrix).T @ np.array(record.rotation).T
    return c[:, :n]


def calibrated_heading_deg(record: CalibrationRecord, m: ArrayLike, accel_g: ArrayLike | None = None
                           ) -> np.ndarray:
    """Magnetic heading of readings under a calibration; tilt-compensated when 3-D with accelerometer."""
    v = np.atleast_2d(np.asarray(m, dtype=float))
    c = corrected_field(record, v)
    if v.shape[1] == 3 and accel_g is not None:
        f = np.atleast_2d(np.asarray(accel_g, dtype=float)) @ np.array(record.accel_alignment).T
        h = tilt_compensated_heading_deg(c, f)
    else:
        h = heading_deg(c[:, 0], c[:, 1])
    return (h + record.heading_offset_deg) % 360.0


def accel_from_pitch_roll(pitch_deg: ArrayLike, roll_deg: ArrayLike) -> np.ndarray:
    """The specific force a board at rest reads at that pitch and roll (inverse of pitch_roll_deg)."""
    t = np.radians(np.asarray(pitch_deg, dtype=float))
    p = np.radians(np.asarray(roll_deg, dtype=float))
    return np.stack([np.sin(t), -np.sin(p) * np.cos(t), -np.cos(p) * np.cos(t)], axis=-1)


__all__ = ["record_from_fit", "excluded_rows", "row_exclusions", "corrected_field", "calibrated_heading_deg",
           "accel_from_pitch_roll", "pitch_roll_deg"]


# --- is this calibration fit for this board? (issue 16) ---------------------------------------------

MAX_ENTRY = 1e6  # a correction matrix scales by a few at most; 1e308 would overflow the first product
MAX_CONDITION = 1e6  # a matrix this close to singular throws the heading away
MAX_OFFSET_A_PER_M = 1e4  # hard iron beyond this would saturate the sensor (linear to 200 A/m)
BOARD_FIELD_UNIT = "A/m"  # what every reading of a board is in (read, heading, capture's '# unit:' line)
UNITLESS = ("counts", "codes")  # a capture that named no physical unit (bench.algorithms.fit)
PLAUSIBLE_FIELD_A_PER_M = (1.0, 100.0)  # the earth's field is 20..52 A/m in total, the horizontal part less
PLAUSIBLE_SOFT_IRON_CONDITION = 2.0  # as bench.algorithms.fit.FitLimits.max_axis_ratio: beyond, no fit would give it


@dataclass(frozen=True)
class CalibrationCheck:
    """What is wrong with a record for a board: ``broken`` can never give a heading (refused always);
    ``implausible`` could, but is not what a fit of this board gives (refused unless forced)."""

    broken: tuple[str, ...]
    implausible: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.broken and not self.implausible


def unit_problem(record: CalibrationRecord) -> str:
    """Why a record cannot correct a board's readings, which are in A/m, for its unit (a fit of another logger's
    file in gauss or microtesla: its offsets are not A/m), or ''. Counts and codes say no unit: a capture
    without a '# unit:' line may well be A/m, so that is left to the field strength's plausibility."""
    if record.unit in (BOARD_FIELD_UNIT, *UNITLESS):
        return ""
    return (f"the calibration is in {record.unit or 'no unit'}, but the board's readings are in {BOARD_FIELD_UNIT}: "
            f"fit a capture of this board (compass-bench capture), not another logger's file")


def check_calibration(record: CalibrationRecord, serial_number: str, axes: str) -> CalibrationCheck:
    """Check a record against the board it is for: ``axes`` as the board reports them ("xy", "xyz").

    Broken: non-finite or huge numbers, a singular matrix, a 3-D record for a board without a z axis, a
    record in a physical unit other than the board's A/m (a fit of a file in gauss).
    Implausible: a field strength no compass on earth sees, a soft-iron correction beyond what a fit
    accepts, another board's serial number.
    """
    broken: list[str] = []
    implausible: list[str] = []
    dims = int(record.dims)
    problem = record.range_problem()  # PROTOCOL.md 5.1's field ranges: cal write, a stored record, heading --cal
    if problem:
        broken.append(problem)
    if dims == 3 and "z" not in axes:
        broken.append(f"the calibration is 3-D but the board has axes {axes}")
    if problem := unit_problem(record):
        broken.append(problem)
    for name in ("matrix", "rotation", "accel_alignment"):
        m = np.array(getattr(record, name), dtype=float)[:dims, :dims]
        if not np.all(np.isfinite(m)) or float(np.max(np.abs(m))) > MAX_ENTRY:
            broken.append(f"the {name} has entries beyond {MAX_ENTRY:g}: not a calibration of a compass")
            continue
        with np.errstate(all="ignore"):
            condition = float(np.linalg.cond(m))
        if not condition <= MAX_CONDITION:
            broken.append(f"the {name} is singular (condition number {condition:.3g}): it cannot correct a reading")
        elif name == "matrix" and condition > PLAUSIBLE_SOFT_IRON_CONDITION:
            implausible.append(f"the soft-iron correction has condition number {condition:.3g}, beyond the "
                               f"{PLAUSIBLE_SOFT_IRON_CONDITION:g} a fit accepts")
    offset = np.array(record.offset, dtype=float)[:dims]
    if not np.all(np.isfinite(offset)) or float(np.max(np.abs(offset))) > MAX_OFFSET_A_PER_M:
        broken.append(f"the offset is beyond {MAX_OFFSET_A_PER_M:g} A/m: not a calibration of a compass")
    low, high = PLAUSIBLE_FIELD_A_PER_M
    if record.field_strength and not low <= record.field_strength <= high:
        implausible.append(f"the field strength {record.field_strength:.4g} {record.unit} is outside the "
                           f"{low:g}..{high:g} A/m of the earth's field")
    if record.board_serial and record.board_serial != serial_number:
        implausible.append(f"it was made for board {record.board_serial}, not {serial_number}")
    return CalibrationCheck(tuple(broken), tuple(implausible))


_DATACLASS_CODE.close()  # the last dataclass of this module is made
