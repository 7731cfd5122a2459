"""The production station: one board through identify, self-test, offset, capture, fit, write,
verify, judge and record. Knows nothing of the simulator: it drives a board and a stage.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers import CompassBoard, CompassError, LinkError
from firmware_protocol.calibration import CalibrationRecord
from firmware_protocol.messages import Axis

from . import __version__
from .calibration import calibrated_heading_deg, record_from_fit
from .capture import Capture, Stage, capture_turntable
from .conditioning import flip_signal
from .fit import FitRefused, fit_reference_angle
from .limits import Limits, Verdict
from .procedures import codes_per_a_per_m_nominal, read_field
from .results import MeasurementRow, RunRecord

STEPS = ("identify", "self-test", "offset", "capture", "fit", "write", "verify", "judge")
Progress = Callable[[str, int, int, str], None]  # step, done, total, note


@dataclass(frozen=True)
class StationSettings:
    capture_steps: int = 36
    verify_angles: int = 8
    averaging: int = 16
    station_id: str = "station"
    operator: str = ""
    fixture: str = "1"


@dataclass
class BoardOutcome:
    run: RunRecord
    capture: Capture | None = None
    verify: list[tuple[float, float]] = field(default_factory=list)  # (angle, error)
    raw: np.ndarray | None = None
    corrected: np.ndarray | None = None
    field_strength: float | None = None


def _utc() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


class _StopAfterFailure(Exception):
    """A phase failed its limits: the run stops there (fail fast) and nothing is written."""


class _Collector:
    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.rows: list[MeasurementRow] = []

    def add(self, name: str, value: float, unit: str = "") -> None:
        limit = self.limits.get(name)
        verdict = limit.judge(value) if limit else Verdict.PASS
        self.rows.append(MeasurementRow(name, float(value), limit.unit if limit else unit,
                                        limit.low if limit else None, limit.high if limit else None, verdict))

    @property
    def failed(self) -> list[str]:
        return [r.name for r in self.rows if r.verdict is Verdict.FAIL]


def calibrate_board(board: CompassBoard, stage: Stage, limits: Limits, settings: StationSettings,
                    progress: Progress | None = None) -> BoardOutcome:
    """Run the station procedure on the board in the fixture; always returns a judged record.

    A step that cannot complete (no reply, a refused fit) ends the run as FAIL with the step
    named; the record is still returned, for the database.
    """
    started = _utc()
    collect = _Collector(limits)
    info = board.info
    outcome = BoardOutcome(RunRecord(info.serial_number, info.firmware_version, __version__, settings.station_id,
                                     settings.operator, settings.fixture, board.port, started, "", limits.version,
                                     Verdict.FAIL, []))
    step_now = "identify"

    def step(name: str, done: int = 0, total: int = 1, note: str = "") -> None:
        nonlocal step_now
        step_now = name
        if progress:
            progress(name, done, total, note)

    axes = tuple(a for a in info.axes if a in (Axis.X, Axis.Y))
    names = {Axis.X: "x", Axis.Y: "y"}
    try:
        step("identify", 1, 1, info.serial_number)
        # --- self-test: temperature, flip effect at two headings, coil response, ADC use
        step("self-test")
        collect.add("temperature_c", board.read_temperature_c(), "degC")
        flip_effect = {a: 0.0 for a in axes}
        adc_use = {a: 0.0 for a in axes}
        for heading in (0.0, 90.0):
            stage.move_to(heading)
            r = board.read_flipped(axes, averaging=settings.averaging)
            signal, _ = flip_signal(r.set_code, r.reset_code)
            for i, a in enumerate(axes):
                flip_effect[a] = max(flip_effect[a], abs(signal[i]) / codes_per_a_per_m_nominal(info))
                level = max(abs(r.set_code[i]), abs(r.reset_code[i])) / info.adc_max_code * 100
                adc_use[a] = max(adc_use[a], 100.0 if a in r.clipped else level)
        for a in axes:
            collect.add(f"flip_effect_{names[a]}_a_per_m", flip_effect[a], "A/m")
            collect.add(f"adc_use_{names[a]}_pct", adc_use[a], "%")
        base = np.array(read_field(board, averaging=settings.averaging, axes=axes).field_a_per_m)
        current_ma = 0.5
        for i, a in enumerate(axes):
            board.set_compensation_ma(a, current_ma)
            moved = np.array(read_field(board, averaging=settings.averaging, axes=axes).field_a_per_m)
            board.set_compensation(a, 0)
            expected = info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] * \
                info.dac_code_to_ma(info.ma_to_dac_code(current_ma))
            collect.add(f"coil_response_{names[a]}_ratio", (moved[i] - base[i]) / expected if expected else math.nan)
        step("self-test", 1, 1)
        if collect.failed:
            raise _StopAfterFailure("self-test")
        # --- offset by flipping
        step("offset")
        r = board.read_flipped(axes, averaging=64)
        _, offset = flip_signal(r.set_code, r.reset_code)
        for i, a in enumerate(axes):
            collect.add(f"offset_{names[a]}_mv_per_v", info.code_to_bridge_mv_per_v(float(offset[i])), "mV/V")
        # --- rotation capture on the turntable
        angles = [k * 360.0 / settings.capture_steps for k in range(settings.capture_steps)]
        capture = capture_turntable(board, stage, angles, averaging=settings.averaging,
                                    progress=lambda d, t, note: step("capture", d, t, note))
        outcome.capture = capture
        outcome.run.capture_csv = capture.to_csv_text()
        # --- fit
        step("fit")
        m = capture.field_array()[:, :2]
        fit = fit_reference_angle(m, capture.heading_deg, flags=capture.flagged)
        matrix = np.array(fit.matrix)
        sv = np.linalg.svd(matrix, compute_uv=False)
        collect.add("field_strength_a_per_m", fit.field_strength, "A/m")
        collect.add("hard_iron_pct", float(np.linalg.norm(fit.offset)) / fit.field_strength * 100, "%")
        collect.add("soft_iron_axis_ratio", float(sv.max() / sv.min()))
        collect.add("fit_residual_pct", fit.residual_rms * 100, "%")
        outcome.raw, outcome.corrected, outcome.field_strength = m, fit.apply(m), fit.field_strength
        if collect.failed:
            raise _StopAfterFailure("fit")  # a board out of limits keeps the calibration it had
        record = record_from_fit(fit, created_by=f"compass-bench {__version__} station", board_serial=info.serial_number)
        outcome.run.fit = {"model": fit.model.name, "offset": list(fit.offset), "matrix": [list(r) for r in fit.matrix],
                           "field_strength": fit.field_strength, "residual_rms": fit.residual_rms,
                           "coverage": fit.coverage, "offset_sigma": list(fit.offset_sigma)}
        # --- write into the board and read back
        step("write")
        board.cal_write(record.pack(), record.format)
        stored = board.cal_read()
        if stored is None:
            raise CompassError("the board holds no calibration after the write", port=board.port)
        held = CalibrationRecord.unpack(stored[1])
        outcome.run.calibration = held.to_json_dict()
        # --- verify at reference angles with what the board now holds
        verify_angles = [22.5 + k * 360.0 / settings.verify_angles for k in range(settings.verify_angles)]
        errors = []
        for k, angle in enumerate(verify_angles):
            stage.move_to(angle)
            b = np.array(read_field(board, averaging=settings.averaging, axes=axes).field_a_per_m)
            heading = float(calibrated_heading_deg(held, b)[0])
            err = (heading - angle + 180.0) % 360.0 - 180.0
            errors.append(err)
            outcome.verify.append((angle, err))
            step("verify", k + 1, len(verify_angles), f"{angle:6.1f} deg: {err:+.3f}")
        collect.add("verify_max_error_deg", float(np.max(np.abs(errors))), "deg")
        collect.add("verify_rms_error_deg", float(np.sqrt(np.mean(np.square(errors)))), "deg")
        stage.move_to(0.0)
    except _StopAfterFailure as exc:
        outcome.run.error = f"stopped after {exc}: limits failed, no calibration written"
    except FitRefused as exc:
        outcome.run.error = f"{step_now}: {exc}"
        collect.rows.append(MeasurementRow(exc.gate.name.replace(" ", "_"), exc.gate.value, "", None, exc.gate.threshold,
                                           Verdict.FAIL))
    except LinkError:
        raise  # the board went away mid-run: not a verdict; the station waits and runs it again
    except CompassError as exc:
        outcome.run.error = f"{step_now}: {exc}"
    step("judge")
    outcome.run.measurements = collect.rows
    stopped_on_error = outcome.run.error and not outcome.run.error.startswith("stopped after")
    outcome.run.failed_limits = collect.failed + ([f"step:{step_now}"] if stopped_on_error else [])
    if outcome.run.failed_limits:
        outcome.run.verdict = Verdict.FAIL
    elif any(r.verdict is Verdict.MARGINAL for r in collect.rows):
        outcome.run.verdict = Verdict.MARGINAL
    else:
        outcome.run.verdict = Verdict.PASS
    outcome.run.finished_utc = _utc()
    return outcome


def verify_board(board: CompassBoard, stage: Stage, limits: Limits, angles: int = 8, averaging: int = 16
                 ) -> tuple[Verdict, list[MeasurementRow], list[tuple[float, float]]]:
    """The verification step alone, on a calibrated board, with its stored calibration."""
    stored = board.cal_read()
    if stored is None:
        raise CompassError("the board holds no calibration to verify: calibrate it first", port=board.port)
    held = CalibrationRecord.unpack(stored[1])
    collect = _Collector(limits)
    points = []
    for k in range(angles):
        angle = 22.5 + k * 360.0 / angles
        stage.move_to(angle)
        b = np.array(read_field(board, averaging=averaging).field_a_per_m)
        heading = float(calibrated_heading_deg(held, b[:held.dims] if held.dims == 2 else b)[0])
        points.append((angle, (heading - angle + 180.0) % 360.0 - 180.0))
    errs = np.array([e for _, e in points])
    collect.add("verify_max_error_deg", float(np.max(np.abs(errs))), "deg")
    collect.add("verify_rms_error_deg", float(np.sqrt(np.mean(errs ** 2))), "deg")
    stage.move_to(0.0)
    verdict = Verdict.FAIL if collect.failed else (
        Verdict.MARGINAL if any(r.verdict is Verdict.MARGINAL for r in collect.rows) else Verdict.PASS)
    return verdict, collect.rows, points


def banner(verdict: Verdict, serial: str, failed: list[str]) -> str:
    """The big, unambiguous end of a run, naming every failed limit."""
    word = {"PASS": "PASS", "MARGINAL": "PASS (MARGINAL)", "FAIL": "FAIL"}[verdict.value]
    line = "=" * 60
    text = [line, f"  {word}   board {serial}", line]
    if failed:
        text.insert(2, "  failed: " + ", ".join(failed))
    return "\n".join(text)


