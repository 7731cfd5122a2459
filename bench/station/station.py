"""The production station: one board through identify, self-test, offset, capture, fit, write,
verify, judge and record. Knows nothing of the simulator: it drives a board and a stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench import __version__
from bench.algorithms.conditioning import flip_signal
from bench.algorithms.direction import wrap_deg
from bench.algorithms.fit import DEFAULT_LIMITS, FitLimits, FitRefused, FitResult, fit_reference_angle
from bench.procedures.capture import Capture, capture_turntable
from bench.procedures.measure import (
    CoilTempcoRefused,
    CoilTempcoSource,
    MeasurementMode,
    ProcedureError,
    codes_per_a_per_m_nominal,
    coil_tempcos_in_use,
    measure_field,
    read_field,
    release_compensation,
    resolve_mode,
    use_coil_tempcos,
)
from bench.procedures.turn import (
    CaptureKind,
    TurnReport,
    capture_continuous,
    default_capture_kind,
    plan_turn,
    verify_order,
)
from bench.records.calibration import calibrated_heading_deg, check_mode, record_from_fit
from bench.station import measurements as measured
from bench.station.limits import Limits
from bench.station.measurements import Measurement
from bench.station.outcome import AbortSwitch, CalibrationState, Judgement, RunAborted, Verdict, run_verdict
from bench.station.power import DEFAULT_OFF_S, PowerSwitch
from bench.station.results import MeasurementRow, RunRecord
from drivers import BoardInfo, CompassBoard, CompassError, DeviceError, ExitCode, LinkError, NotFittedError, StageFault
from drivers.board import DEFAULT_RESET_WAIT_S
from drivers.i2c_link import I2CNackError
from drivers.stage import Stage, TravelWindow, as_turning
from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
from firmware_protocol.messages import Axis

STEPS = ("identify", "stage", "self-test", "offset", "capture", "fit", "write", "verify", "judge")
Progress = Callable[[str, int, int, str], None]  # step, done, total, note


@dataclass(frozen=True)
class StationSettings:
    capture_steps: int = 36
    verify_angles: int = 8
    averaging: int = 16
    station_id: str = "station"
    operator: str = ""
    fixture: str = "1"
    # the board's true heading when the turntable is at its 0 (the fixture's mounting): the capture's
    # angles plus this are what the calibration is fitted to, the stage check expects the fit to find it
    mounting_deg: float = 0.0
    mounting_tolerance_deg: float = 5.0
    mode: MeasurementMode | None = None  # None: feedback where the board has compensation coils
    # one board's run, on the board's (injectable) clock: past it the run ends as ERROR at its next step
    deadline_s: float = 900.0
    power_off_s: float = DEFAULT_OFF_S  # a power cycle's off time, where the fixture has a power switch
    capture: CaptureKind | None = None  # None: continuous on a stage that reports its position moving, else steps


@dataclass
class BoardOutcome:
    run: RunRecord
    capture: Capture | None = None
    verify: list[tuple[float, float]] = field(default_factory=list)  # (angle, error)
    raw: np.ndarray | None = None
    corrected: np.ndarray | None = None
    field_strength: float | None = None
    link_lost: bool = False  # the run ended because the link failed: the board is run again when it returns
    turn: TurnReport | None = None  # a continuous capture's figures (samples, polls, the stream's CPU)


def _utc() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


class _StopAfterFailure(Exception):
    """A phase failed its limits: the run stops there (fail fast) and nothing is written."""

    error = ""  # the run's error text where "limits failed, no calibration written" is not the story


class _LostOverPowerCycle(_StopAfterFailure):
    error = "write: the board lost the calibration over a power cycle (its storage does not keep it)"


class StationDeadline(CompassError):
    """The run took longer than the station's deadline (StationSettings.deadline_s, on the board's clock)."""

    exit_code = ExitCode.TIMEOUT


class NoCalibrationToVerify(CompassError):
    """``verify`` on a board that holds no calibration (or has no calibration storage): nothing to verify."""

    exit_code = ExitCode.BAD_CALIBRATION


MAX_POWER_RECOVERIES = 1  # a board that stops answering twice in one run is not run on


def _may_be_silence(exc: CompassError) -> bool:
    """A failure a silent board could have caused: not one where it answered (an error reply, a part it lacks),
    not the stage, the deadline, or a port that went away (the station waits for it to come back)."""
    if isinstance(exc, I2CNackError):
        return True  # a hung or unpowered I2C target does not acknowledge
    return not isinstance(exc, (DeviceError, NotFittedError, StageFault, StationDeadline, LinkError))


class StageDisagrees(StageFault):
    """The capture contradicts the angles the stage says it turned to: the stage, not the board, is wrong."""


STEP_AGREEMENT_FLOOR_DEG = 1.0
MAX_TURN_ANGLE_SIGMA_DEG = 2.0  # a turn whose angles are less certain than this is captured again at rest
STEP_AGREEMENT_SPREAD_FACTOR = 6.0


def fit_mounting_deg(correction: np.ndarray) -> float:
    """The board's heading at table angle 0 that a reference-angle fit implies: the rotation part of
    its model matrix D (m - c = D (cos, -sin) of the commanded angle), by polar decomposition."""
    d = np.linalg.inv(np.asarray(correction, dtype=float))
    u, _, vt = np.linalg.svd(d)
    r = u @ vt
    return float(-math.degrees(math.atan2(r[1, 0], r[0, 0])))


# the stage check's own fit: no residual gates, so a slipped stage is told apart from a bad board
STAGE_CHECK_FIT = dataclasses.replace(DEFAULT_LIMITS, max_residual_rms=math.inf, max_heading_residual_deg=math.inf,
                                      max_outlier_fraction=1.0, max_axis_ratio=math.inf)


def check_stage_agrees(m: np.ndarray, commanded_deg: list[float], flags: list[bool],
                       settings: StationSettings) -> None:
    """The stage checked against the board, independently of the angles it reports, before the fit is judged.

    A constant offset (a controller that restarted counting elsewhere) shows as a mounting
    rotation the fixture does not have; a lost or extra step as one step of the board's own
    rotation that differs from the commanded one. Raises StageDisagrees (an ERROR).
    """
    try:
        fit = fit_reference_angle(m, commanded_deg, flags=flags, limits=STAGE_CHECK_FIT)
    except (FitRefused, ValueError, np.linalg.LinAlgError):
        return  # too few or too poor readings to tell: the fit proper refuses them and says why
    mounting = fit_mounting_deg(np.array(fit.matrix))
    off = float(wrap_deg(mounting - settings.mounting_deg))
    if abs(off) > settings.mounting_tolerance_deg:
        raise StageDisagrees(f"the board sits {mounting:+.1f} deg from where the turntable says it is (the fixture's "
                             f"mounting is {settings.mounting_deg:g} deg, +-{settings.mounting_tolerance_deg:g}): "
                             f"the turntable's angles are not the true ones (a controller that restarted "
                             f"counting elsewhere?); nothing written")
    corrected = fit.apply(m)
    measured = np.degrees(np.arctan2(-corrected[:, 1], corrected[:, 0]))
    keep = ~np.asarray(flags, dtype=bool)
    commanded = np.asarray(commanded_deg, dtype=float)[keep]
    measured = measured[keep]
    if len(measured) < 3:
        return
    step_err = wrap_deg(np.diff(measured) - np.diff(commanded))
    # the spread of a step's error, robustly (one slipped step must not widen its own allowance)
    spread = 1.4826 * float(np.median(np.abs(step_err - np.median(step_err))))
    worst = int(np.argmax(np.abs(step_err)))
    limit = max(STEP_AGREEMENT_FLOOR_DEG, STEP_AGREEMENT_SPREAD_FACTOR * spread)
    if abs(step_err[worst]) > limit:
        raise StageDisagrees(f"the capture's step from {commanded[worst]:.1f} to {commanded[worst + 1]:.1f} deg "
                             f"turned the board {step_err[worst]:+.2f} deg more than commanded (the steps' scatter, "
                             f"{spread:.2f} deg, allows {limit:.2f}): the turntable lost or gained steps; nothing "
                             f"written")


class _Collector:
    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.rows: list[MeasurementRow] = []

    def add(self, measurement: Measurement, value: float) -> None:
        name, unit = measurement.name, measurement.unit
        limit = self.limits.get(name)
        verdict = limit.judge(value) if limit else (Judgement.PASS if math.isfinite(value) else Judgement.FAIL)
        self.rows.append(MeasurementRow(name, float(value), limit.unit if limit else unit,
                                        limit.low if limit else None, limit.high if limit else None, verdict))

    def not_measured(self, measurement: Measurement) -> None:
        name, unit = measurement.name, measurement.unit
        limit = self.limits.get(name)
        self.rows.append(MeasurementRow(name, math.nan, limit.unit if limit else unit, limit.low if limit else None,
                                        limit.high if limit else None, Judgement.NOT_MEASURED))

    @property
    def failed(self) -> list[str]:
        return [r.name for r in self.rows if r.verdict is Judgement.FAIL]


Finish = Callable[[BoardOutcome], None]


def min_capture_steps() -> int:
    """The fewest equally spaced turntable steps whose capture the fit's coverage gate accepts."""
    limits = FitLimits()
    return max(limits.min_points_2d, limits.min_reference_points, math.ceil(limits.min_coverage_2d * 24))


def _trusted_field(board: CompassBoard, averaging: int, axes: tuple[Axis, ...] | None,
                   mode: MeasurementMode | None = None) -> tuple[float, ...]:
    """A field reading the station may use: an upset that stays after re-measuring is not judged.

    Open loop without ``mode``; with one, in that measurement mode.
    """
    reading = (read_field(board, averaging=averaging, axes=axes) if mode is None else
               measure_field(board, averaging=averaging, axes=axes, mode=mode))
    if reading.upset:
        raise ProcedureError(f"the {','.join(a.name.lower() for a in reading.upset)} sensor keeps flipping "
                             f"unprompted (a strong field near the fixture?): its readings cannot be judged",
                             port=board.port)
    return reading.field_a_per_m


@dataclass
class _FlipFigures:
    """The self-test's flip effect and ADC use per axis, the largest over the headings seen so far."""

    flip_effect: dict[Axis, float]
    adc_use: dict[Axis, float]

    def see(self, axes: tuple[Axis, ...], signal_a_per_m: np.ndarray, level_pct: np.ndarray) -> None:
        for i, a in enumerate(axes):
            self.flip_effect[a] = max(self.flip_effect[a], abs(float(signal_a_per_m[i])))
            self.adc_use[a] = max(self.adc_use[a], float(level_pct[i]))

    def add_to(self, collect: _Collector, axes: tuple[Axis, ...]) -> None:
        for a in axes:
            collect.add(measured.FLIP_EFFECT[a], self.flip_effect[a])
            collect.add(measured.ADC_USE[a], self.adc_use[a])


def _self_test(board: CompassBoard, stage: Stage, collect: _Collector, axes: tuple[Axis, ...], averaging: int,
               headings: tuple[float, ...] = (0.0, 90.0)) -> _FlipFigures | None:
    """Temperature, flip effect at two headings 90 deg apart, ADC use and the compensation coils' response.

    With one heading (a continuous capture brings the second, 90 deg on in its turn) the flip
    figures are returned to be completed, not judged yet, unless no axis shows a flip effect at
    all (a dead flip coil: no heading can bring it back)."""
    info = board.info
    if info.temperature:
        collect.add(measured.TEMPERATURE, board.read_temperature_c())
    else:
        collect.not_measured(measured.TEMPERATURE)
    release_compensation(board)  # a coil an earlier feedback run left on would null the flip effect
    flips = _FlipFigures({a: 0.0 for a in axes}, {a: 0.0 for a in axes})
    for heading in headings:
        if stage.position_deg != heading:
            stage.move_to(heading)  # a table already there is not asked to move (a GRBL move costs a poll)
        r = board.read_flipped(axes, averaging=averaging)
        signal, _ = flip_signal(r.set_code, r.reset_code)
        levels = [100.0 if a in r.clipped else max(abs(r.set_code[i]), abs(r.reset_code[i])) / info.adc_max_code * 100
                  for i, a in enumerate(axes)]
        flips.see(axes, np.asarray(signal) / codes_per_a_per_m_nominal(info), np.array(levels))
    deferred = len(headings) < 2
    strongest = max(flips.flip_effect.values(), default=0.0)
    limit = collect.limits.get(measured.FLIP_EFFECT[axes[0]].name) if axes else None
    if not deferred or (limit is not None and limit.judge(strongest) is Judgement.FAIL):
        flips.add_to(collect, axes)
        deferred = False
    if collect.failed:  # a dead flip coil reads like an upset at every pair: the flip effect names it
        raise _StopAfterFailure("self-test")
    base = np.array(_trusted_field(board, averaging, axes))
    current_ma = 0.5
    for i, a in enumerate(axes):
        board.set_compensation_ma(a, current_ma)
        moved = np.array(_trusted_field(board, averaging, axes))
        board.set_compensation(a, 0)
        expected = info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] * \
            info.dac_code_to_ma(info.ma_to_dac_code(current_ma))
        collect.add(measured.COIL_RESPONSE[a], (moved[i] - base[i]) / expected if expected else math.nan)
    return flips if deferred else None


class StationRun:
    """One board's run at the station, one method per phase, driven in the order of STEPS.

    Each phase announces itself (``step``) before it acts, so a fault is blamed on the step it
    happened in; the phases are public so a station page or an OpenHTF phase can call them rather
    than copy them. ``run`` turns whatever happened into the outcome model (bench/station/outcome.py).
    """

    def __init__(self, board: CompassBoard, stage: Stage, limits: Limits, settings: StationSettings,
                 progress: Progress | None = None, abort: AbortSwitch | None = None,
                 power: PowerSwitch | None = None, live: Any = None) -> None:
        self.board, self.stage, self.limits, self.settings = board, stage, limits, settings
        self.progress, self.abort, self.power = progress, abort, power
        self.live = live  # bench.station.liverun.LiveRun: the run's in-progress row (started, writing), or None
        self.deadline = board.clock.monotonic() + settings.deadline_s
        self.power_cycles = 0  # by this run: recoveries and the check after the write
        self.recoveries = 0  # power cycles that brought back a board that had stopped answering
        self.collect = _Collector(limits)
        info = board.info
        self.outcome = BoardOutcome(RunRecord(info.serial_number, info.firmware_version, __version__,
                                              settings.station_id, settings.operator, settings.fixture, board.port,
                                              _utc(), "", limits.version, Verdict.ERROR, []))
        self.step_now = "identify"
        self.axes = tuple(a for a in info.axes if a in (Axis.X, Axis.Y))
        self.before: tuple[int, bytes] | None = None
        self.wrote = False  # a write into the board was begun: what it holds must be found out afterwards
        self.known_before = False  # what the board held before the run was read
        self.mode = MeasurementMode.OPEN_LOOP
        self.fit_result: FitResult | None = None
        self.record: CalibrationRecord | None = None
        self.held: CalibrationRecord | None = None  # what the board holds after the write
        self.calibration_temperature_c: float | None = None
        self.kind = settings.capture or default_capture_kind(stage)
        self.flips: _FlipFigures | None = None  # a self-test the capture's turn completes

    @property
    def run_record(self) -> RunRecord:
        """The record this run fills in."""
        return self.outcome.run

    def step(self, name: str, done: int = 0, total: int = 1, note: str = "") -> None:
        """Announce the step (progress, the step blamed for a fault) and honour an operator's abort."""
        self.step_now = name
        if self.progress:
            self.progress(name, done, total, note)
        if self.abort is not None:
            self.abort.check()
        if self.board.clock.monotonic() > self.deadline:
            raise StationDeadline(f"the run took longer than the station's deadline of {self.settings.deadline_s:g} s",
                                  port=self.board.port)

    # --- the phases, in STEPS order --------------------------------------------------------------
    def identify(self) -> None:
        """Note which board this is and what calibration it holds before the run."""
        self.before = self.board.cal_read()  # before the first progress event: an abort there still knows it
        self.known_before = True
        self.step("identify", 1, 1, self.board.info.serial_number)

    def connect_stage(self) -> None:
        """Open the turntable if it is not open yet."""
        self.step("stage")
        if not self.stage.connected:
            self.stage.connect()
        if self.kind is CaptureKind.CONTINUOUS:
            if not self.stage.reports_position_in_motion:
                raise StageFault("--capture continuous needs a stage that reports its position while it turns "
                                 "(grbl:PORT); this one does not: use --capture steps")
            self._plan_turn()  # a table that cannot turn says so now

    def _plan_turn(self) -> tuple[float, float]:
        return plan_turn(self._position(), self.stage.travel_window())

    def _position(self) -> float:
        position = self.stage.position_deg
        return float(position) if position is not None else 0.0

    def self_test(self) -> None:
        """Temperature, flip effect at two headings, coil response, ADC use."""
        self.step("self-test")
        # a continuous capture's turn brings the second heading: the self-test moves nowhere
        headings = (self._position(),) if self.kind is CaptureKind.CONTINUOUS else (0.0, 90.0)
        self.flips = _self_test(self.board, self.stage, self.collect, self.axes, self.settings.averaging, headings)
        self.step("self-test", 1, 1)
        if self.collect.failed:
            raise _StopAfterFailure("self-test")

    def offset(self) -> None:
        """The bridge offsets by flipping (AN00022 eq. 4/5)."""
        self.step("offset")
        info = self.board.info
        r = self.board.read_flipped(self.axes, averaging=64)
        _, offset = flip_signal(r.set_code, r.reset_code)
        for i, a in enumerate(self.axes):
            figure = info.code_to_bridge_mv_per_v(float(offset[i]))
            self.collect.add(measured.OFFSET[a], figure)

    def capture(self) -> None:
        """The rotation on the turntable, in the board's measurement mode."""
        settings = self.settings
        angles = [k * 360.0 / settings.capture_steps for k in range(settings.capture_steps)]
        self.step("capture", 0, len(angles))  # announced as it starts: a fault in its first move is the capture's
        self.mode = resolve_mode(self.board.info, settings.mode, axes=self.axes)
        if self.mode is MeasurementMode.FEEDBACK:
            self._carry_coil_tempcos()
        if self.kind is CaptureKind.CONTINUOUS:
            capture = self._capture_turning()
        else:
            self.outcome.capture = Capture()  # filled as the readings arrive: a station page draws it at each step
            capture = capture_turntable(self.board, self.stage, angles, averaging=settings.averaging, mode=self.mode,
                                        progress=lambda d, t, note: self.step("capture", d, t, note),
                                        into=self.outcome.capture)
        self.calibration_temperature_c = self.board.read_temperature_c() if self.board.info.temperature else None
        if self.mode is MeasurementMode.FEEDBACK:  # the coil scale its fields are in
            for key, value in coil_tempcos_in_use(self.board).metadata().items():
                capture.metadata.setdefault(key, value)
        self.outcome.capture = capture
        self.run_record.capture_csv = capture.to_csv_text()

    def _carry_coil_tempcos(self) -> None:
        """The capture converts in the coil scale the new record will hold: the coil tempcos already set on
        the board's loop (by whoever runs the station: use_coil_tempcos), else those the board's earlier
        record measured for this board (its coils have not changed), else the note's 0.01 %/K."""
        if coil_tempcos_in_use(self.board).source is not CoilTempcoSource.NOMINAL or self.before is None:
            return
        try:
            old = CalibrationRecord.unpack(self.before[1])
        except CalibrationRecordError:
            return  # an unreadable earlier record carries nothing; this run replaces it
        if old.board_serial == self.board.info.serial_number:
            try:
                use_coil_tempcos(self.board, old)
            except CoilTempcoRefused:
                pass  # tempcos for axes this board lacks: not this board's; the note's 0.01 %/K

    def _capture_turning(self) -> Capture:
        """One revolution recorded while it turns; the self-test's second heading is 90 deg into it."""
        start, end = self._plan_turn()
        stage = as_turning(self.stage)
        assert stage is not None  # connect_stage refused a continuous capture on any other stage
        capture, turn = capture_continuous(self.board, stage, start, end, mode=self.mode,
                                           progress=lambda d, t, note: self.step("capture", d, t, note))
        self.outcome.turn = turn
        if turn.too_uncertain(MAX_TURN_ANGLE_SIGMA_DEG):
            return self._capture_steps_instead(turn, end)
        if self.flips is not None:
            k = turn.near(start + math.copysign(90.0, end - start))
            self.flips.see(self.axes, turn.bin_signal_a_per_m[k], turn.bin_level_pct[k])
            self.flips.add_to(self.collect, self.axes)
            if self.collect.failed:
                raise _StopAfterFailure("self-test")
        return capture

    def _capture_steps_instead(self, turn: TurnReport, here: float) -> Capture:
        """The turn's angles were too uncertain (status reports too far apart, or too late): the rotation
        again at rest, step by step from where the table stands, the way back; the self-test's second
        heading read at rest on the way."""
        self.step("capture", 0, self.settings.capture_steps,
                  f"the table's positions while turning are {turn.angle_sigma_deg_median:.1f} deg uncertain "
                  f"({turn.polls} status reports in {turn.turn_s:.0f} s): capturing at rest, step by step")
        direction = -1.0 if turn.bin_angles_deg[-1] > turn.bin_angles_deg[0] else 1.0
        direction = -math.copysign(1.0, here) if here else direction
        if self.flips is not None:
            release_compensation(self.board)
            self.stage.move_to(here + 90.0 * direction)
            r = self.board.read_flipped(self.axes, averaging=self.settings.averaging)
            signal, _ = flip_signal(r.set_code, r.reset_code)
            levels = [100.0 if a in r.clipped else max(abs(r.set_code[i]), abs(r.reset_code[i]))
                      / self.board.info.adc_max_code * 100 for i, a in enumerate(self.axes)]
            self.flips.see(self.axes, np.asarray(signal) / codes_per_a_per_m_nominal(self.board.info),
                           np.array(levels))
            self.flips.add_to(self.collect, self.axes)
            if self.collect.failed:
                raise _StopAfterFailure("self-test")
        n = self.settings.capture_steps
        angles = [here + direction * k * 360.0 / n for k in range(n)]
        return capture_turntable(self.board, self.stage, angles, averaging=self.settings.averaging, mode=self.mode,
                                 progress=lambda d, t, note: self.step("capture", d, t, note))

    def fit(self) -> None:
        """Check the stage against the capture, fit, judge the fit's figures, build the record."""
        self.step("fit")
        capture, settings, info = self.outcome.capture, self.settings, self.board.info
        assert capture is not None and capture.heading_deg is not None  # a turntable capture knows its angles
        m = capture.field_array()[:, :2]
        check_stage_agrees(m, capture.heading_deg, capture.flagged, settings)
        # the board's true headings: the table's angles plus the fixture's mounting
        true_heading = [(a + settings.mounting_deg) % 360.0 for a in capture.heading_deg]
        fit = fit_reference_angle(m, true_heading, flags=capture.flagged, weights=capture.weight,
                                  limits=self.limits.fit)
        sv = np.linalg.svd(np.array(fit.matrix), compute_uv=False)
        self.collect.add(measured.FIELD_STRENGTH, fit.field_strength)
        self.collect.add(measured.HARD_IRON, float(np.linalg.norm(fit.offset)) / fit.field_strength * 100)
        self.collect.add(measured.SOFT_IRON_AXIS_RATIO, float(sv.max() / sv.min()))
        self.collect.add(measured.FIT_RESIDUAL, fit.residual_rms * 100)
        self.outcome.raw, self.outcome.corrected = m, fit.apply(m)
        self.outcome.field_strength = fit.field_strength
        if self.collect.failed:
            raise _StopAfterFailure("fit")  # a board out of limits keeps the calibration it had
        self.fit_result = fit
        self.record = record_from_fit(fit, created_by=f"compass-bench {__version__} station",
                                      board_serial=info.serial_number, measurement_mode=self.mode.value,
                                      calibration_temperature_c=self.calibration_temperature_c,
                                      coil_tempco_pct_per_k=self._measured_coil_tempcos(fit.dims))
        self.run_record.fit = {"model": fit.model.name, "offset": list(fit.offset),
                               "matrix": [list(r) for r in fit.matrix], "field_strength": fit.field_strength,
                               "residual_rms": fit.residual_rms, "coverage": fit.coverage,
                               "offset_sigma": list(fit.offset_sigma)}

    def _measured_coil_tempcos(self, dims: int) -> dict[str, float] | None:
        """The coil tempcos the capture converted with, for the record, where they were measured (given or
        carried from the earlier record) on the record's ``dims`` axes; None: the note's 0.01 %/K (none held)."""
        if self.mode is not MeasurementMode.FEEDBACK:
            return None
        measured = coil_tempcos_in_use(self.board).measured()
        return {a: v for a, v in measured.items() if a in "xyz"[:dims]} or None

    def write(self) -> None:
        """Write the record into the board and read back what it holds."""
        self.step("write")
        assert self.record is not None
        if self.live is not None:  # noted first: a kill during the write still lets the next start tell what it holds
            self.live.writing(self.record.to_json_dict())
        self.wrote = True
        self.board.cal_write(self.record.pack(), self.record.format)
        stored = self.board.cal_read()
        if stored is None:
            raise CompassError("the board holds no calibration after the write", port=self.board.port)
        self.held = CalibrationRecord.unpack(stored[1])
        self.run_record.calibration = self.held.to_json_dict()
        if self.power is not None:
            self._check_kept_over_power_cycle(stored)

    def _check_kept_over_power_cycle(self, stored: tuple[int, bytes]) -> None:
        """Power-cycle the board and read it back: its boot counter must have moved (it really was off) and it
        must still hold the record, byte for byte."""
        assert self.power is not None
        self.step("write", 0, 1, f"power cycle through {self.power.name}")
        boots = self.board.info.boot_counter
        info = self._power_cycle()
        if info.boot_counter == boots:
            raise CompassError(f"the power switch {self.power.name} did not power-cycle the board: its boot counter "
                               f"stayed {boots} (wrong outlet?)", port=self.board.port)
        kept = self.board.cal_read() == stored
        self.collect.rows.append(MeasurementRow("calibration_kept_over_power_cycle", float(kept), "", 1.0, 1.0,
                                                Judgement.PASS if kept else Judgement.FAIL))
        if not kept:
            raise _LostOverPowerCycle("write")
        self.step("write", 1, 1, f"kept over a power cycle (boot {boots} -> {info.boot_counter})")

    def verify(self) -> None:
        """Headings at reference angles with what the board now holds."""
        count = self.settings.verify_angles
        self.step("verify", 0, count)
        assert self.held is not None

        def point(k: int, angle: float, err: float) -> None:
            self.outcome.verify.append((angle, err))
            self.step("verify", k + 1, count, f"{angle:6.1f} deg: {err:+.3f}")

        errors = verify_headings(self.board, self.stage, self.held, count, self.settings.averaging, self.axes,
                                 self.mode, self.settings.mounting_deg, point, window=self.stage.travel_window())
        add_verify_figures(self.collect, errors)

    def judge(self) -> None:
        """The verdict of the measured figures against the limits."""
        self.step("judge")
        run = self.run_record
        run.verdict = run_verdict(r.verdict for r in self.collect.rows)
        run.failed_step = "verify" if run.verdict is Verdict.FAIL else ""

    # --- recovery by power cycle -------------------------------------------------------------------
    def _power_cycle(self) -> BoardInfo:
        """Off, on, and the board identified again (it may take its boot time), on the board's clock: the same
        board, or a CompassError."""
        assert self.power is not None
        serial = self.board.info.serial_number
        self.power.cycle(self.settings.power_off_s)
        self.power_cycles += 1
        wait_until = min(self.deadline, self.board.clock.monotonic() + max(self.board.reset_wait_s,
                                                                            DEFAULT_RESET_WAIT_S))
        while True:
            try:
                info = self.board.identify()
                break
            except CompassError as exc:
                if isinstance(exc, StageFault) or self.board.clock.monotonic() >= wait_until:
                    raise CompassError(f"power-cycled through {self.power.name}, the board does not answer: {exc}",
                                       port=self.board.port) from None
        if info.serial_number != serial:
            raise CompassError(f"power-cycled through {self.power.name}, a different board answers "
                               f"({info.serial_number}, not {serial}): check the fixture's power wiring",
                               port=self.board.port)
        return info

    def _answers(self) -> bool:
        try:
            self.board.ping()
        except CompassError:
            return False
        return True

    def _recover(self, exc: CompassError) -> bool:
        """After a phase failed: a board that no longer answers, at a fixture with a power switch, is power-cycled
        and identified again (True: run the phase again). False: the failure stands (no switch, the board does
        answer, the deadline passed, or it already had its power cycle in this run)."""
        if (self.power is None or not _may_be_silence(exc) or self.recoveries >= MAX_POWER_RECOVERIES
                or self.board.clock.monotonic() >= self.deadline or self._answers()):
            return False
        self.step(self.step_now, 0, 1, f"no answer: power-cycling through {self.power.name}")
        self.recoveries += 1
        try:
            self._power_cycle()
        except CompassError as failed:
            error = CompassError(f"{exc}; {failed}")
            error.exit_code = exc.exit_code
            raise error from None
        return True

    def _run_phases(self) -> None:
        """Every phase in turn; one that fails because the board stopped answering runs again after a power
        cycle (where the fixture has a switch), from its start, its partial figures dropped."""
        phases = self.phases()
        i = 0
        while i < len(phases):
            rows, points = len(self.collect.rows), len(self.outcome.verify)
            try:
                phases[i]()
            except CompassError as exc:
                if not self._recover(exc):
                    raise
                del self.collect.rows[rows:]
                del self.outcome.verify[points:]
                continue
            i += 1

    # --- the run ----------------------------------------------------------------------------------
    def phases(self) -> tuple[Callable[[], None], ...]:
        """The phases in the order of STEPS (identify, stage, self-test, offset, capture, fit, write, verify,
        judge)."""
        return (self.identify, self.connect_stage, self.self_test, self.offset, self.capture, self.fit,
                self.write, self.verify, self.judge)

    def _record_failure(self, exc: BaseException) -> None:
        """What an exception in a phase means for the run (the outcome model)."""
        run, step_now = self.run_record, self.step_now
        if isinstance(exc, _StopAfterFailure):
            run.verdict, run.failed_step = Verdict.FAIL, str(exc)
            run.error = exc.error or f"stopped after {exc}: limits failed, no calibration written"
            return
        run.failed_step = step_now
        if isinstance(exc, FitRefused):
            run.verdict, run.error = Verdict.FAIL, f"{step_now}: {exc}"
            self.collect.rows.append(MeasurementRow(exc.gate.name.replace(" ", "_"), exc.gate.value, "", None,
                                                    exc.gate.threshold, Judgement.FAIL))
        elif isinstance(exc, (RunAborted, KeyboardInterrupt)):
            run.verdict, run.error = Verdict.ABORTED, f"{step_now}: stopped by the operator"
        elif isinstance(exc, CompassError):  # the stage, the link, the board's replies, a reset mid-command
            run.verdict, run.error = Verdict.ERROR, f"{step_now}: {exc}"
            self.outcome.link_lost = isinstance(exc, LinkError) and not isinstance(exc, StageFault)
        else:  # a bug in this tool: still a recorded run, and said so
            run.verdict = Verdict.ERROR
            run.error = f"{step_now}: internal error: {type(exc).__name__}: {exc}"

    def run(self, finish: Finish | None = None) -> BoardOutcome:
        """Every phase in turn; whatever happens, the run is settled, recorded through ``finish`` and returned."""
        if self.live is not None:
            self.live.started(self.run_record)  # the in-progress row, before the board is asked anything
        try:
            self._run_phases()
        except StageFault as exc:
            if exc.exit_code == ExitCode.USAGE:
                raise  # asked of the stage what it cannot do (an axis it lacks): the operator's to fix, not a run
            self._record_failure(exc)
            self.stop_stage()
        except (Exception, KeyboardInterrupt) as exc:  # every started run ends with a verdict
            self._record_failure(exc)
            self.stop_stage()
        return self.finish(finish)

    def stop_stage(self) -> bool:
        """A run that ends while the stage is moving (Ctrl-C, SIGTERM, an error, the deadline) stops it first
        (GRBL: feed hold, then reset), and its record says so; True when it was stopped."""
        if not self.stage.moving:
            return False
        try:
            self.stage.stop()
        except Exception as exc:  # the run's own error stands; the stage's is added to it
            self.run_record.error += f"; the turntable was moving and could not be stopped: {exc}"
            return False
        self.run_record.error += "; the turntable was moving: stopped (feed hold, then reset)"
        return True

    def fail(self, exc: BaseException) -> bool:
        """Record what an exception in a phase means for the run, for a caller driving the phases itself
        (an OpenHTF phase); True when it is the board's FAIL (limits failed, a fit refused: the run stops
        there and nothing more is written), False for an ERROR or ABORTED."""
        self._record_failure(exc)
        return self.run_record.verdict is Verdict.FAIL

    def finish(self, finish: Finish | None = None) -> BoardOutcome:
        """Settle the run once its phases are over: its record filled in, what the board holds settled (a
        written calibration of a run that did not pass is put back), ``finish`` called, Ctrl-C held off."""
        with self.abort.deferred() if self.abort is not None else contextlib.nullcontext():
            run = self.run_record
            if self.abort is not None and self.abort.requested.is_set() and run.verdict is not Verdict.ABORTED:
                # asked to stop before the run was settled: ABORTED, as the stop message said (decided once, here)
                run.verdict, run.failed_step = Verdict.ABORTED, self.step_now
                run.error = f"{self.step_now}: stopped by the operator"
            if self.power is not None:  # how often the board had to be brought back: a figure of the run
                self.collect.rows.append(MeasurementRow("power_recoveries", float(self.recoveries), "", None, None,
                                                        Judgement.PASS))
            run.measurements = self.collect.rows
            run.failed_limits = self.collect.failed
            run.verify = list(self.outcome.verify)
            run.calibration_state = (_settle_calibration(self.board, run, self.before, self.wrote)
                                     if self.known_before else CalibrationState.UNKNOWN)
            run.finished_utc = _utc()
            if finish is not None:
                finish(self.outcome)
        return self.outcome




def calibrate_board(board: CompassBoard, stage: Stage, limits: Limits, settings: StationSettings,
                    progress: Progress | None = None, abort: AbortSwitch | None = None,
                    finish: Finish | None = None, power: PowerSwitch | None = None, live: Any = None) -> BoardOutcome:
    """Run the station procedure on the board in the fixture; every run that started returns a record.

    The verdict is PASS or MARGINAL (the board is good), FAIL (out of limits: the failing step
    and limits named), ERROR (the station, stage or link failed: the step named) or ABORTED
    (``abort`` was requested: checked at every progress event). A run that wrote a calibration
    and did not pass puts the board's earlier record back (``restored``), so what the board holds
    is always what the record says. ``finish`` (record, report, print) runs with Ctrl-C deferred,
    together with that restore, so the database, the board and the report agree.

    With ``power`` (the fixture's power switch), a board that stops answering is power-cycled and
    identified again (the same serial number), once per run, and the phase it stopped in runs again;
    after the write, a power cycle proves the board keeps the record. Every wait is bounded by
    ``settings.deadline_s`` on the board's clock: the run ends PASS, FAIL or ERROR, never hangs.
    """
    return StationRun(board, stage, limits, settings, progress, abort, power, live).run(finish)


def verify_headings(board: CompassBoard, stage: Stage, held: CalibrationRecord, count: int, averaging: int,
                    axes: tuple[Axis, ...] | None, mode: MeasurementMode, mounting_deg: float,
                    on_point: Callable[[int, float, float], None] | None = None,
                    window: TravelWindow | None = None) -> list[float]:
    """Heading errors at ``count`` reference angles (22.5 deg + k * 360/count) under ``held``.

    A stage that knows where it stands is taken round them in one sweep from there, the shorter
    way, and left at the last (the next board starts there); others in order, from 22.5 deg. In feedback
    mode the coils' tempcos are ``held``'s measured ones (the note's 0.01 %/K where it has none)."""
    if mode is MeasurementMode.FEEDBACK:
        use_coil_tempcos(board, held)
    errors = []
    angles = [22.5 + k * 360.0 / count for k in range(count)]
    here = stage.position_deg
    path = verify_order(float(here), angles, window) if here is not None else angles
    for k, position in enumerate(path):
        angle = position % 360.0
        stage.move_to(position)
        b = np.array(_trusted_field(board, averaging, axes, mode))
        heading = float(calibrated_heading_deg(held, b[:held.dims] if held.dims == 2 else b)[0])
        err = float(wrap_deg(heading - angle - mounting_deg))
        errors.append(err)
        if on_point is not None:
            on_point(k, angle, err)
    return errors


def add_verify_figures(collect: _Collector, errors: list[float]) -> None:
    """The verification's two judged figures: worst and RMS heading error."""
    errs = np.array(errors)
    collect.add(measured.VERIFY_MAX_ERROR, float(np.max(np.abs(errs))))
    collect.add(measured.VERIFY_RMS_ERROR, float(np.sqrt(np.mean(np.square(errs)))))


def _settle_calibration(board: CompassBoard, run: RunRecord, before: tuple[int, bytes] | None,
                        wrote: bool) -> CalibrationState:
    """What the board holds now; a run that wrote and did not pass puts the earlier record back."""
    if not wrote:
        return CalibrationState.OLD if before is not None else CalibrationState.NONE
    if run.verdict.passed:
        return CalibrationState.NEW
    try:
        now = board.cal_read()
        if now == before:
            return CalibrationState.OLD if before is not None else CalibrationState.NONE
        if before is not None:
            board.cal_write(before[1], before[0])
            return CalibrationState.RESTORED
        board.cal_erase()
        return CalibrationState.NONE
    except CompassError as exc:
        run.error += f"; the board's calibration could not be checked or put back: {exc}"
        return CalibrationState.UNKNOWN


def verify_board(board: CompassBoard, stage: Stage, limits: Limits, angles: int = 8, averaging: int = 16,
                 mounting_deg: float = 0.0, mode: MeasurementMode | None = None
                 ) -> tuple[Verdict, list[MeasurementRow], list[tuple[float, float]]]:
    """The verification step alone, on a calibrated board, with its stored calibration, in the
    board's measurement mode (``mode`` None: feedback where it has coils); a record made in the
    other mode is refused (ModeMismatch), never applied."""
    if not board.info.calibration_storage:
        raise NoCalibrationToVerify(f"board {board.info.serial_number} has no calibration storage: verify checks "
                                    "the calibration a board holds; check a calibration file with 'heading --cal "
                                    "FILE' instead", port=board.port)
    stored = board.cal_read()
    if stored is None:
        raise NoCalibrationToVerify(f"board {board.info.serial_number} holds no calibration to verify: calibrate it "
                                    "first ('compass-bench calibrate')", port=board.port)
    held = CalibrationRecord.unpack(stored[1])
    mode = resolve_mode(board.info, mode)
    check_mode(held, mode.value, "the board's calibration")
    collect = _Collector(limits)
    points: list[tuple[float, float]] = []
    errors = verify_headings(board, stage, held, angles, averaging, None, mode, mounting_deg,
                             lambda _k, angle, err: points.append((angle, err)))
    add_verify_figures(collect, errors)
    return run_verdict(r.verdict for r in collect.rows), collect.rows, points


def banner(verdict: Verdict, serial: str, failed: list[str], failed_step: str = "",
           calibration_state: CalibrationState | None = None, error: str = "") -> str:
    """The big, unambiguous end of a run, naming every failed limit, the step it stopped in and what
    the board holds now."""
    word = {"PASS": "PASS", "MARGINAL": "PASS (MARGINAL)", "FAIL": "FAIL", "ERROR": "ERROR (station, stage or link)",
            "ABORTED": "ABORTED (stopped by the operator)"}[verdict.value]
    line = "=" * 60
    text = [line, f"  {word}   board {serial}", line]
    extra = []
    if failed:
        extra.append("  failed: " + ", ".join(failed))
    if failed_step:
        extra.append(f"  stopped in: {failed_step}")
    if error and not verdict.judged:
        extra.append(f"  error: {error.split(': ', 1)[-1] if error.startswith(failed_step + ': ') else error}")
    if calibration_state is not None:
        extra.append(f"  calibration: {calibration_state.value}")
    text[2:2] = extra
    return "\n".join(text)


