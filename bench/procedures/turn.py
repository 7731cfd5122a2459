"""Capture while the table turns, and the shortest path round the table.

A continuous capture records one constant-speed revolution: the board streams flipped samples
(PROTOCOL.md §4.9; 20 a degree up to the line's rate, each averaging as many conversions as fit
in its period) while the stage reports its position (a GRBL status report every 0.2 s, the rate
GRBL's interface notes recommend). Each sample's angle is the stage's position interpolated at
the time the sample was taken: along the trapezoid the stage's own $110/$120 plan (its start
found from the reports at cruise speed), plus what the reports differ from it, interpolated;
without the settings, straight between reports. Its uncertainty (the report's timing window,
the sample's, the reports' spread about the plan, the report's last digit) goes into the fit's
weights. The samples are averaged into bins of one degree: 360 rows in the record.

Sample times: sample k of a stream is taken at t0 + (k + 1) * period by the board's crystal;
t0, when the board started the stream, lies between the STREAM_START leaving the host and its
reply arriving. That window's middle is biased by the command's line time, and at speed a
bias in time is a rotation of every angle; so the rotation is taken from the samples at rest
instead: the stream starts before the turn and ends after it, at two known angles, and the time
offset that makes the moving samples agree with those at rest (one number, found by a line
search on the fit) is applied before the capture is returned. The free-rotation shape of the
fit stands on the turn; its rotation on the table at rest.

In feedback mode the coils are held at zero through the turn and each sample's field is the
bridge signal over the loop gain, measured at rest with a coil step of +-30 A/m, so the stream's
fields are in the coil's scale, as a feedback reading's are (bench.procedures.streaming.FeedbackHold).

The path (``plan_turn``, ``verify_order``): the turn starts where the table stands and goes
the way that keeps it within one turn of machine zero (cables), inside a soft-limited travel;
the next board turns back. Verification angles are visited in one sweep from where the turn
ended, without reversing.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench.procedures.capture import Capture
from bench.procedures.measure import (
    CoilTempcos,
    MeasurementMode,
    codes_per_a_per_m_nominal,
    coil_factor_at_a_per_m_per_ma,
    coil_tempcos_in_use,
    release_compensation,
)
from bench.procedures.streaming import LINE_BYTES_PER_S, FeedbackHold, drain_deadline_s, stop_quietly
from drivers import CompassBoard, CompassError, ExitCode, StageFault
from drivers.stage import Stage, TravelWindow, TurningStage
from firmware_protocol.messages import Axis

BIN_DEG = 1.0
READ_EVERY_S = 0.02
GAIN_STEP_A_PER_M = 30.0  # the coil step that measures the loop gain at rest: well inside the linear range
TURN_DEG = 360.0
MIN_MOVING_REPORTS = 5  # fewer status reports during the turn than this: its angles are not followed
REST_MARGIN_S = 0.15  # the stream runs this long at rest before the turn starts (the rest references)
SAMPLES_PER_DEG = 20  # the stream's rate: this many samples per degree of the turn, up to the line's rate,
MAX_SAMPLE_PERIOD_S = 0.005  # and at least 200 a second; the board averages as many conversions as fit in one


def stream_rate(info: Any, axes: tuple[Axis, ...], speed_deg_per_s: float) -> tuple[int, int]:
    """(averaging, period_us) for a turn at this speed: SAMPLES_PER_DEG a degree, no faster than the
    line carries them (115200 baud assumed), the sensor converting all the while (averaging fills the period)."""
    sample_bytes = 4 * 2 * len(axes) + 2
    line_s = sample_bytes * 1.03 / LINE_BYTES_PER_S  # a full frame's framing is 2-4 % (docs/performance.md)
    period_s = max(min(MAX_SAMPLE_PERIOD_S, 1.0 / (SAMPLES_PER_DEG * max(speed_deg_per_s, 1e-6))), line_s)
    per_conversion_s = len(axes) * info.conversion_time_us * 1e-6
    averaging = int((period_s / 2.0 - info.flip_settle_us * 1e-6) // max(per_conversion_s, 1e-9))
    averaging = max(1, min(averaging, info.max_averaging))
    return averaging, int(round(period_s * 1e6))


class CaptureKind(enum.Enum):
    """How the station captures the rotation."""

    CONTINUOUS = "continuous"  # one revolution, streaming, angles from the stage's position reports
    STEPS = "steps"  # a stop at each angle, one reading at rest


def default_capture_kind(stage: Stage) -> CaptureKind:
    """Continuous on a stage that reports its position while it moves (GRBL), steps otherwise."""
    return CaptureKind.CONTINUOUS if stage.reports_position_in_motion else CaptureKind.STEPS


class TravelError(StageFault):
    """The stage cannot turn a full revolution within its travel (soft limits): the operator's to fix."""

    exit_code = ExitCode.USAGE


# --- the path --------------------------------------------------------------------------------------

def _window(window: TravelWindow | tuple[float, float] | None) -> TravelWindow | None:
    return TravelWindow(*window) if isinstance(window, tuple) else window


def plan_turn(position_deg: float, window_deg: TravelWindow | tuple[float, float] | None = None,
              home_deg: float = 0.0) -> tuple[float, float]:
    """(start, end) of the capture turn from where the table stands.

    The turn goes towards machine zero's side, so the table never winds more than one turn from
    it: from at or below zero it turns up, from above it turns down (the next board, starting
    where this one's verification ended, turns back). Inside a soft-limited ``window_deg`` the turn
    takes the direction that fits, starting from the nearer end of the window if neither does from
    here; a window narrower than a turn is refused with what the stage needs (in the stage's words).
    """
    lo, hi = (home_deg - TURN_DEG, home_deg + TURN_DEG)
    window = _window(window_deg)
    if window is not None:
        if window.span_deg < TURN_DEG - 1e-9:
            raise TravelError(f"the turntable has {window.limited_by} and {window.span_deg:g} deg of travel"
                              f"{window.set_by}: a capture turn needs {TURN_DEG:g} deg; {window.widen}, or use "
                              f"--capture steps")
        lo, hi = max(lo, window.low_deg), min(hi, window.high_deg)
        if hi - lo < TURN_DEG - 1e-9:
            lo, hi = window.low_deg, window.low_deg + TURN_DEG
    up = position_deg <= home_deg
    for direction in ((1.0, -1.0) if up else (-1.0, 1.0)):
        end = position_deg + direction * TURN_DEG
        if lo - 1e-9 <= end <= hi + 1e-9 and lo - 1e-9 <= position_deg <= hi + 1e-9:
            return position_deg, end
    start = lo if abs(position_deg - lo) <= abs(position_deg - hi) else hi
    return start, start + (TURN_DEG if start == lo else -TURN_DEG)


def verify_order(end_deg: float, angles_deg: list[float], window_deg: TravelWindow | tuple[float, float] | None = None,
                 home_deg: float = 0.0) -> list[float]:
    """The verification angles (mod 360) as machine positions in one sweep from ``end_deg``.

    Each angle is placed at its position nearest the turn's end on the side the sweep goes; the
    sweep continues the way the turn came back from (no reversal from the turn's end but one),
    and of the two directions takes the shorter that stays within one turn of home and the window.
    """
    lo, hi = (home_deg - TURN_DEG, home_deg + TURN_DEG)
    window = _window(window_deg)
    if window is not None:
        lo, hi = max(lo, window.low_deg), min(hi, window.high_deg)
    best: list[float] | None = None
    best_travel = math.inf
    for direction in (-1.0, 1.0):
        # positions along the sweep: each angle at its first occurrence from end_deg in this direction
        offsets = sorted(((a - end_deg) * direction) % 360.0 for a in angles_deg)
        path = [end_deg + direction * o for o in offsets]
        if any(p < lo - 1e-9 or p > hi + 1e-9 for p in path):
            continue
        travel = offsets[-1] if offsets else 0.0
        if travel < best_travel - 1e-9:
            best, best_travel = path, travel
    if best is None:  # neither sweep fits the window: visit them in order of the nearest position
        return [min((a + k * 360.0 for k in range(-2, 3) if lo <= a + k * 360.0 <= hi),
                    key=lambda p: abs(p - end_deg), default=a) for a in sorted(angles_deg)]
    return best


# --- the capture -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TurnReport:
    """What a continuous capture did besides its rows."""

    samples: int
    samples_lost: int
    polls: int
    turn_s: float
    poll_rate_hz: float
    host_cpu_s_per_sample: float
    time_offset_s: float  # the correction the samples at rest asked of the stream's start time
    angle_sigma_deg_median: float
    moving_reports: int  # status reports taken while the table turned (Run)
    bin_angles_deg: np.ndarray = field(repr=False)  # machine angle of each bin (the sweep's coordinate)
    bin_signal_a_per_m: np.ndarray = field(repr=False)  # flipped signal, nominal A/m, coils off (bins, axes)
    bin_level_pct: np.ndarray = field(repr=False)  # per axis, the bin's largest level, % of the ADC's range

    def as_dict(self) -> dict:
        return {"samples": self.samples, "samples_lost": self.samples_lost, "status_polls": self.polls,
                "turn_s": self.turn_s, "poll_rate_hz": self.poll_rate_hz,
                "host_cpu_s_per_sample": self.host_cpu_s_per_sample, "time_offset_s": self.time_offset_s,
                "angle_sigma_deg_median": self.angle_sigma_deg_median, "moving_reports": self.moving_reports}

    def too_uncertain(self, max_sigma_deg: float) -> bool:
        """The turn's angles cannot be trusted: more uncertain than ``max_sigma_deg``, or too few reports
        while it turned to follow it (a table faster than the polling)."""
        return self.angle_sigma_deg_median > max_sigma_deg or self.moving_reports < MIN_MOVING_REPORTS

    def near(self, angle_deg: float) -> int:
        """The bin nearest a machine angle."""
        return int(np.argmin(np.abs(self.bin_angles_deg - angle_deg)))


def measure_loop_gain(board: CompassBoard, axes: tuple[Axis, ...], averaging: int = 64,
                      tempcos: CoilTempcos | None = None) -> tuple[float, ...]:
    """Per axis, the bridge's response to its own coil over what the coil's factor says (the loop gain),
    from a step of +-GAIN_STEP_A_PER_M at rest; the currents are off afterwards. The coil's factor is
    corrected to the temperature with ``tempcos`` (default: what the board's feedback loop uses), so the
    fields this gain scales are in the same coil scale as a feedback reading's."""
    info = board.info
    tempcos = tempcos or coil_tempcos_in_use(board)
    temperature = board.read_temperature_c() if info.temperature else 25.0
    avg = board.clamp_averaging(averaging)
    applied: dict[Axis, list[float]] = {a: [] for a in axes}
    readings = []
    for sign in (1.0, -1.0):
        for a in axes:
            k = coil_factor_at_a_per_m_per_ma(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)], temperature,
                                              tempcos.of(a) or 0.0)
            code = board.set_compensation_ma(a, sign * GAIN_STEP_A_PER_M / k)
            applied[a].append(info.dac_code_to_ma(code) * k)
        r = board.read_flipped(axes, averaging=avg)
        readings.append((np.array(r.set_code, dtype=float) - np.array(r.reset_code, dtype=float)) / 2.0)
    for a in axes:
        board.set_compensation(a, 0)
    per_code = codes_per_a_per_m_nominal(info)
    delta = (readings[0] - readings[1]) / per_code
    return tuple(float(delta[i] / (applied[a][0] - applied[a][1])) for i, a in enumerate(axes))


@dataclass
class _Recording:
    counter: list[np.ndarray] = field(default_factory=list)
    levels: list[np.ndarray] = field(default_factory=list)
    temperature: list[np.ndarray] = field(default_factory=list)
    reports: list[Any] = field(default_factory=list)

    def take(self, result: Any) -> None:
        for batch in result.batches:
            if len(batch):
                self.counter.append(batch.counter.astype(np.int64))
                self.levels.append(batch.levels.astype(np.int64))
                self.temperature.append(batch.temperature_centi_c.astype(float) / 100.0)

    @property
    def samples(self) -> int:
        return sum(len(c) for c in self.counter)


def _record_turn(board: CompassBoard, stage: TurningStage, axes: tuple[Axis, ...], start_deg: float, end_deg: float,
                 averaging: int, period_us: int, progress: Callable[[int, int, str], None] | None
                 ) -> tuple[_Recording, Any, Any, float, float]:
    """Stream while the stage turns from start to end; every status report kept. Returns the recording,
    the stream's config, the move, the middle of the window the stream started in and its width."""
    clock = board.clock
    rec = _Recording()
    if stage.position_deg is None or abs(stage.position_deg - start_deg) > 1e-6:
        stage.finish_move(stage.begin_move(start_deg))
    rec.reports.append(stage.poll())  # at rest at the start
    sent = clock.monotonic()
    config = board.start_stream(axes, flip=True, averaging=averaging, period_us=period_us)
    replied = clock.monotonic()
    period_s = config.period_us * 1e-6
    try:
        clock.sleep(REST_MARGIN_S)  # samples at rest, the turn's rotation reference
        rec.take(board.read_stream_batch(0.0))
        move = stage.begin_move(end_deg)
        limit_s = 3.0 * stage_move_time_s(stage, end_deg - start_deg) + 5.0
        tolerance = max(float(stage.tolerance_deg), 1e-6)
        last_note = clock.monotonic()
        while True:
            if clock.monotonic() >= stage.next_poll_s():
                report = stage.poll()
                rec.reports.append(report)
                if report.idle and report.position_deg is not None and \
                        abs(report.position_deg - end_deg) <= tolerance:
                    break
                if clock.monotonic() - move.ok_time_s > limit_s or not (report.moving or report.idle):
                    stage.finish_move(move)  # waits out or raises what went wrong (a hold, a stall) in its words
                    rec.reports.append(stage.poll())
                    break
            rec.take(board.read_stream_batch(0.0))
            if progress and clock.monotonic() - last_note >= 0.5:
                last_note = clock.monotonic()
                done = abs((rec.reports[-1].position_deg or start_deg) - start_deg)
                progress(min(int(done), int(TURN_DEG)), int(TURN_DEG), f"turning: {done:5.1f} deg, "
                         f"{rec.samples} samples")
            clock.sleep(max(0.0, min(READ_EVERY_S, stage.next_poll_s() - clock.monotonic())))
        clock.sleep(max(float(stage.settle_s), REST_MARGIN_S))  # at rest at the end
        rec.take(board.read_stream_batch(0.0))
    except BaseException:
        stop_quietly(board)
        raise
    sent_total, _dropped = board.stop_stream()
    deadline = clock.monotonic() + drain_deadline_s(sent_total - rec.samples, config.sample_size, config.period_us,
                                                    config.samples_per_frame)
    while rec.samples < sent_total and clock.monotonic() < deadline:
        rec.take(board.read_stream_batch(0.05))
    return rec, config, move, (sent + replied) / 2.0 + period_s, replied - sent + period_s


def stage_move_time_s(stage: TurningStage, distance_deg: float) -> float:
    """The stage's own time for a move from rest to rest (GRBL's trapezoid), or a guess at 10 deg/s."""
    settings = stage.settings
    return float(settings.move_time_s(distance_deg)) if settings is not None else abs(distance_deg) / 10.0


@dataclass(frozen=True)
class _Profile:
    """The stage's own motion for the turn: a trapezoid at $110/$120 from rest to rest, starting at ``t_start``."""

    start_deg: float
    end_deg: float
    speed_deg_per_s: float
    accel_deg_per_s2: float
    t_start: float

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(angle, speed) at times ``t``."""
        d = abs(self.end_deg - self.start_deg)
        a = self.accel_deg_per_s2
        v = min(self.speed_deg_per_s, math.sqrt(a * d))
        t_ramp = v / a
        t_cruise = max(d - v * t_ramp, 0.0) / v
        total = 2 * t_ramp + t_cruise
        u = np.clip(np.asarray(t, dtype=float) - self.t_start, 0.0, total)
        up = np.minimum(u, t_ramp)
        cruise = np.clip(u - t_ramp, 0.0, t_cruise)
        down = np.clip(u - t_ramp - t_cruise, 0.0, t_ramp)
        s = 0.5 * a * up ** 2 + v * cruise + v * down - 0.5 * a * down ** 2
        speed = np.where(u < t_ramp, a * up, np.where(u < t_ramp + t_cruise, v, v - a * down))
        sign = 1.0 if self.end_deg >= self.start_deg else -1.0
        return self.start_deg + sign * s, speed


def _profile(settings: Any, start_deg: float, end_deg: float, report_t: np.ndarray,
             report_pos: np.ndarray) -> _Profile | None:
    """The trapezoid the stage's settings plan, its start time found from the reports at cruise speed;
    None without settings or without reports at cruise."""
    if settings is None:
        return None
    v, a = float(settings.speed_deg_per_s), float(settings.accel_deg_per_s2)
    ramp_deg = v * v / (2 * a)
    done = np.abs(report_pos - start_deg)
    cruise = (done > ramp_deg + 1e-6) & (np.abs(end_deg - report_pos) > ramp_deg + 1e-6)
    if not cruise.any():
        return None
    t_start = float(np.mean(report_t[cruise] - (done[cruise] + ramp_deg) / v))
    return _Profile(start_deg, end_deg, v, a, t_start)


def _angles(times: np.ndarray, report_t: np.ndarray, report_pos: np.ndarray, report_sigma_t: np.ndarray,
            profile: _Profile | None, resolution_deg: float, sample_sigma_t: float) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's angle, interpolated in time from the reports around it, and its uncertainty.

    With the stage's planned profile the interpolation is of what the reports differ from it (a
    ramp is then followed, not cut by a chord); without, straight between reports, and the most
    a chord can miss a ramp by (a dt^2 / 8) in the uncertainty where the speed changed."""
    i = np.clip(np.searchsorted(report_t, times), 1, len(report_t) - 1)
    dt = report_t[i] - report_t[i - 1]
    sigma_t = np.sqrt(np.maximum(report_sigma_t[i], report_sigma_t[i - 1]) ** 2 + sample_sigma_t ** 2)
    if profile is not None:
        model_r, _ = profile.at(report_t)
        residual = report_pos - model_r
        model, speed = profile.at(times)
        angle = model + np.interp(times, report_t, residual)
        spread = float(np.sqrt(np.mean(residual ** 2)))
        sigma = np.sqrt((speed * sigma_t) ** 2 + spread ** 2 + resolution_deg ** 2 / 12.0)
        return angle, sigma
    angle = np.interp(times, report_t, report_pos)
    seg_speed = np.abs(np.diff(report_pos)) / np.maximum(np.diff(report_t), 1e-9)
    speed = seg_speed[i - 1]
    before = seg_speed[np.maximum(i - 2, 0)]
    after = seg_speed[np.minimum(i, len(seg_speed) - 1)]
    changing = (np.abs(before - speed) > 0.01 * speed + 1e-9) | (np.abs(after - speed) > 0.01 * speed + 1e-9)
    accel = np.abs(after - before) / np.maximum(2 * dt, 1e-9)
    curvature = np.where(changing, accel * dt ** 2 / 8.0, 0.0)
    sigma = np.sqrt((speed * sigma_t) ** 2 + curvature ** 2 + resolution_deg ** 2 / 12.0)
    return angle, sigma


def _rest_rotation_deg(m: np.ndarray, psi_deg: np.ndarray, w: np.ndarray, moving: np.ndarray,
                       rest: np.ndarray) -> float:
    """How far the moving samples' angles are rotated from those at rest: a linear fit m = c + D (cos, -sin)
    on the moving samples, then the mean angle it gives the samples at rest against their known angle."""
    psi = np.radians(psi_deg[moving])
    design = np.column_stack([np.ones(psi.size), np.cos(psi), -np.sin(psi)])
    sw = np.sqrt(w[moving])[:, None]
    coef, *_ = np.linalg.lstsq(design * sw, m[moving] * sw, rcond=None)
    c, d = coef[0], coef[1:].T  # m = c + d @ (cos, -sin)
    u = np.linalg.solve(d, (m[rest] - c).T).T
    found = np.arctan2(-u[:, 1], u[:, 0])
    err = np.angle(np.mean(np.exp(1j * (found - np.radians(psi_deg[rest])))))
    return float(np.degrees(err))


@dataclass(frozen=True)
class _Samples:
    times: np.ndarray
    fields: np.ndarray
    signal: np.ndarray
    levels: np.ndarray
    temps: np.ndarray
    clipped: np.ndarray
    lost: int


def _samples(rec: _Recording, config: Any, t0: float, averaging: int, info: Any, hold: FeedbackHold | None
             ) -> _Samples:
    counter = np.concatenate(rec.counter)
    order = np.argsort(counter, kind="stable")
    counter = counter[order]
    levels = np.concatenate(rec.levels)[order]
    temps = np.concatenate(rec.temperature)[order]
    signal = (levels[:, 0::2] - levels[:, 1::2]) / 2.0 / averaging / codes_per_a_per_m_nominal(info)
    fields = hold.fields(signal, temps, config.axes) if hold is not None else signal
    clipped = np.any(np.abs(levels) >= averaging * info.adc_max_code, axis=1)
    lost = int(counter[-1] + 1 - len(counter))
    return _Samples(t0 + counter * config.period_us * 1e-6, fields, signal, levels, temps, clipped, lost)


def capture_continuous(board: CompassBoard, stage: TurningStage, start_deg: float, end_deg: float, *,
                       mode: MeasurementMode = MeasurementMode.OPEN_LOOP, averaging: int | None = None,
                       bin_deg: float = BIN_DEG, progress: Callable[[int, int, str], None] | None = None
                       ) -> tuple[Capture, TurnReport]:
    """One turn from ``start_deg`` to ``end_deg`` (machine angles), recorded while it turns.

    Rows: one per ``bin_deg`` of the turn (and the two ends at rest), the field averaged over the
    bin's samples, heading_deg the bin's mean angle (mod 360), the weight the fit gives it, flagged
    when a sample clipped."""
    info = board.info
    axes = tuple(a for a in info.axes if a in (Axis.X, Axis.Y, Axis.Z))
    cpu0 = time.process_time()
    hold = _feedback_hold(board, axes) if mode is MeasurementMode.FEEDBACK else None
    if hold is None:
        release_compensation(board)
    speed = abs(end_deg - start_deg) / max(stage_move_time_s(stage, end_deg - start_deg), 1e-9)
    auto_averaging, period_us = stream_rate(info, axes, speed)
    averaging = board.clamp_averaging(averaging or auto_averaging)
    polls0 = stage.status_requests
    rec, config, move, t0, t0_window = _record_turn(board, stage, axes, start_deg, end_deg, averaging, period_us,
                                                    progress)
    if rec.samples < 10:
        raise CompassError(f"the stream gave {rec.samples} samples over the turn: too few to calibrate from",
                           port=board.port)
    smp = _samples(rec, config, t0, averaging, info, hold)
    reports = [r for r in rec.reports if r.position_deg is not None]
    idle = reports[-1]
    # the table stood at the start until the move left the host: a report of that, exact
    reports.insert(1, dataclasses.replace(idle, time_s=move.sent_time_s, time_sigma_s=0.0, position_deg=start_deg,
                                          idle=True, moving=False))
    report_t = np.array([r.time_s for r in reports])
    report_pos = np.array([r.position_deg for r in reports])
    report_sigma = np.array([r.time_sigma_s for r in reports])
    settings = stage.settings
    resolution = float(settings.report_resolution_deg) if settings is not None else 0.0
    profile = _profile(settings, start_deg, end_deg, report_t, report_pos)
    sample_sigma_t = math.hypot(t0_window / math.sqrt(12.0), config.period_us * 1e-6 / math.sqrt(12.0))
    margin = 4.0 * sample_sigma_t
    rest = (smp.times < move.sent_time_s - margin) | (smp.times > idle.time_s + 4.0 * idle.time_sigma_s + margin)
    moving = ~rest & (smp.times >= report_t[0]) & (smp.times <= report_t[-1])
    noise = _sample_noise(smp.fields)
    strength = float(np.median(np.linalg.norm(smp.fields[:, :2], axis=1)))

    def angles(offset_s: float) -> tuple[np.ndarray, np.ndarray]:
        psi, sigma = _angles(smp.times + offset_s, report_t, report_pos, report_sigma, profile, resolution,
                             sample_sigma_t)
        return np.where(rest, np.where(smp.times < move.sent_time_s, start_deg, end_deg), psi), sigma

    offset_s = _rest_time_offset(angles, smp, rest, moving, noise, strength,
                                 math.copysign(speed, end_deg - start_deg))
    psi, sigma = angles(offset_s)
    sigma = np.where(rest, resolution / math.sqrt(12.0), sigma)
    keep = rest | moving
    capture, bins = _binned(smp.fields[keep], psi[keep], sigma[keep], smp.temps[keep], smp.clipped[keep],
                            smp.signal[keep], smp.levels[keep], info.adc_max_code * averaging, noise, bin_deg, hold)
    capture.metadata.update({"capture": "continuous", "measurement_mode": mode.value, "unit": "A/m",
                             "turn_deg": f"{start_deg:g}..{end_deg:g}", "samples": str(int(keep.sum())),
                             "time_offset_s": f"{offset_s:.6f}"})
    if hold is not None and hold.coil_tempcos is not None:  # the coil scale the fields are in
        capture.metadata.update(hold.coil_tempcos.metadata())
    polls = stage.status_requests - polls0
    turn_s = float(idle.time_s - move.sent_time_s)
    report = TurnReport(int(keep.sum()), smp.lost, polls, turn_s, polls / max(float(report_t[-1] - report_t[0]), 1e-9),
                        (time.process_time() - cpu0) / max(int(keep.sum()), 1), offset_s,
                        float(np.median(sigma[moving])) if moving.any() else 0.0,
                        sum(1 for r in rec.reports if r.moving), *bins)
    capture.metadata.update({"status_poll_rate_hz": f"{report.poll_rate_hz:.3f}",
                             "host_cpu_s_per_sample": f"{report.host_cpu_s_per_sample:.3e}",
                             "angle_sigma_deg_median": f"{report.angle_sigma_deg_median:.4f}"})
    return capture, report


def _feedback_hold(board: CompassBoard, axes: tuple[Axis, ...]) -> FeedbackHold:
    """A feedback stream's scale: the coils held at zero, the loop gain measured at rest."""
    info = board.info
    tempcos = coil_tempcos_in_use(board)
    gains = measure_loop_gain(board, axes, tempcos=tempcos)
    temperature = board.read_temperature_c() if info.temperature else 25.0
    return FeedbackHold(tuple(0.0 for _ in axes),
                        tuple(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] for a in axes),
                        gains, float(temperature), tempcos)


def _rest_time_offset(angles: Callable[[float], tuple[np.ndarray, np.ndarray]], smp: _Samples, rest: np.ndarray,
                      moving: np.ndarray, noise: float, strength: float, speed_deg_per_s: float) -> float:
    """The stream's start-time correction that makes the moving samples agree with those at rest (see the
    module's docstring); 0 without enough of either."""
    offset_s = 0.0
    if rest.sum() < 3 or moving.sum() < 30:
        return offset_s
    for _ in range(3):
        psi, sigma = angles(offset_s)
        w = 1.0 / (noise ** 2 + (strength * np.radians(sigma)) ** 2)
        rotation = _rest_rotation_deg(smp.fields[:, :2], psi, w, moving & ~smp.clipped, rest & ~smp.clipped)
        offset_s -= rotation / speed_deg_per_s
    return offset_s


def _sample_noise(fields: np.ndarray) -> float:
    """One sample's field noise, from consecutive samples' differences (robust: the turn moves them little)."""
    d = np.diff(fields[:, :2], axis=0)
    if not len(d):
        return 1e-3
    return max(float(1.4826 * np.median(np.abs(d - np.median(d, axis=0)))) / math.sqrt(2.0), 1e-6)


def _binned(fields: np.ndarray, psi: np.ndarray, sigma: np.ndarray, temps: np.ndarray, clipped: np.ndarray,
            signal: np.ndarray, levels: np.ndarray, full_scale: float, noise: float, bin_deg: float,
            hold: FeedbackHold | None) -> tuple[Capture, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Average the samples into bins of angle; each bin's weight from its samples' count and angle spread."""
    key = np.floor((psi - psi.min()) / bin_deg + 0.5).astype(np.int64)
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    n = len(uniq)

    def mean(values: np.ndarray) -> np.ndarray:
        out = np.zeros((n,) + values.shape[1:])
        np.add.at(out, inverse, values)
        return out / counts.reshape((n,) + (1,) * (values.ndim - 1))

    b = mean(fields)
    angle = mean(psi)
    angle_sigma = np.sqrt(mean(sigma ** 2))  # the timing error is common to a bin's samples: not averaged down
    strength = float(np.median(np.linalg.norm(b[:, :2], axis=1)))
    weight = 1.0 / (noise ** 2 / counts + (strength * np.radians(angle_sigma)) ** 2)
    weight = weight / weight.max()
    flag = np.zeros(n, dtype=bool)
    np.logical_or.at(flag, inverse, clipped)
    per_axis = np.maximum(np.abs(levels[:, 0::2]), np.abs(levels[:, 1::2])) / full_scale * 100.0
    level_pct = np.zeros((n, per_axis.shape[1]))
    np.maximum.at(level_pct, inverse, per_axis)
    t = mean(temps)
    capture = Capture()
    for i in range(n):
        capture.append(b[i], heading=float(angle[i]) % 360.0, flagged=bool(flag[i]), temperature_c=float(t[i]),
                       current_ma=list(hold.current_ma) if hold is not None else None)
    capture.weight = [float(x) for x in weight]
    return capture, (angle, mean(signal), level_pct)
