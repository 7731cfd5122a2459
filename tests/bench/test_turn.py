"""Capture while the table turns (issue 23): the simulated GRBL's motion against the trapezoid its
$110/$120 define, a station run on it against the simulator's true parameters, and the path round
the table. Everything on one ManualClock: a 90-second cycle costs no wall time, and nothing here
asserts a wall-clock time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.procedures.measure import MeasurementMode, measure_field
from bench.procedures.turn import CaptureKind, TravelError, default_capture_kind, plan_turn, verify_order
from bench.records.calibration import calibrated_heading_deg
from bench.station.outcome import Verdict
from firmware_protocol.calibration import CalibrationRecord
from tests.drivers.test_grbl import _calibrate, cli_rig, make_rig  # noqa: F401 (cli_rig: a fixture)

VERIFY = [22.5 + 45.0 * k for k in range(8)]


def trapezoid_deg(t: float, distance_deg: float, rate_deg_per_min: float, accel_deg_per_s2: float) -> float:
    """Where a rest-to-rest move of ``distance_deg`` is ``t`` s after it starts: GRBL's planner, from the
    two settings alone (rate $110, acceleration $120)."""
    v, a, d = rate_deg_per_min / 60.0, accel_deg_per_s2, distance_deg
    v = min(v, math.sqrt(a * d))
    t_ramp, t_total = v / a, 2 * v / a + (d - v * v / a) / v
    if t <= 0:
        return 0.0
    if t < t_ramp:
        return 0.5 * a * t * t
    if t < t_total - t_ramp:
        return 0.5 * a * t_ramp ** 2 + v * (t - t_ramp)
    if t < t_total:
        return d - 0.5 * a * (t_total - t) ** 2
    return d


def test_a_turn_on_the_simulated_grbl_follows_the_trapezoid_of_its_settings() -> None:
    rig = make_rig(fast=False)  # GRBL's shipped $110=500, $120=10
    start = rig.clock.monotonic()
    assert rig.send("G0 X360") == b"ok\r\n"
    sent = start  # the block was planned when the line arrived
    for t in np.arange(0.3, 46.0, 0.7):
        rig.clock.now = sent + float(t)
        report = rig.rt(b"?").decode()
        mpos = float(report.split("MPos:")[1].split(",")[0])
        expected = trapezoid_deg(float(t), 360.0, 500.0, 10.0)
        assert abs(mpos - expected) <= 0.1 * 8.34 + 0.004  # the report is read at most 0.1 s after `t`
        # and the board on the table sees the table where it physically is, whenever it is sampled
        at = sent + float(t) - 0.05
        assert rig.grbl.physical_deg_at(at) == pytest.approx(trapezoid_deg(float(t) - 0.05, 360.0, 500.0, 10.0) % 360,
                                                              abs=0.005)
    assert report.startswith("<Idle|")


def _floor_headings(board, sim, m: np.ndarray) -> np.ndarray:
    """Headings of feedback readings inverted with the simulator's true parameters, at 25 degC: a feedback
    reading is the field along each sensor in the coil's scale (the stated factor over the true one)."""
    p = sim.params
    gains = np.array([board.info.coil_field_factor_a_per_m_per_ma[i] / p.coil_field_factor_a_per_m_per_ma[i]
                      for i in range(2)])
    a = gains[:, None] * np.array(p.sensor_directions)[:2]
    aw = a @ np.array(p.soft_iron)
    down = sim.sensor.earth_field_ned()[2]
    rest = m - a @ np.array(p.hard_iron_a_per_m) - aw[:, 2] * down
    horizontal = np.linalg.solve(aw[:, :2], rest.T).T  # (H cos psi, -H sin psi)
    return np.degrees(np.arctan2(-horizontal[:, 1], horizontal[:, 0])) % 360.0


def _wrap(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def test_a_continuous_station_run_at_grbl_defaults_calibrates_to_the_noise_floor() -> None:
    rig = make_rig(fast=False)
    stage = rig.stage(connect=False)
    assert default_capture_kind(stage) is CaptureKind.CONTINUOUS
    t0 = rig.clock.monotonic()
    outcome = rig.run(stage, capture=CaptureKind.CONTINUOUS)
    elapsed = rig.clock.monotonic() - t0
    assert outcome.run.verdict in (Verdict.PASS, Verdict.MARGINAL), outcome.run.error
    # physics, not a timing target: one turn and the verification moves can take no less than the trapezoids
    at_least = trapezoid_total(360.0) + trapezoid_total(22.5) + 7 * trapezoid_total(45.0)
    assert elapsed >= at_least
    # the stage was asked for its position at GRBL's recommended 5 Hz, never faster
    polls = [t for t, data in rig.written if data == b"?"]
    assert min(b - a for a, b in zip(polls, polls[1:])) >= 0.2 - 1e-9
    assert outcome.turn is not None and outcome.turn.polls <= 5.0 * outcome.turn.turn_s + 2
    # the calibration, checked at 36 headings at rest against the same readings inverted with the truth
    stored = rig.board.cal_read()
    assert stored is not None
    held = CalibrationRecord.unpack(stored[1])
    assert held.measurement_mode == "feedback"
    readings, truth = [], []
    for k in range(36):
        stage.move_to(k * 10.0 + 5.0)
        readings.append(np.array(measure_field(rig.board, averaging=16, mode=MeasurementMode.FEEDBACK)
                                 .field_a_per_m)[:2])
        truth.append(rig.grbl.physical_deg() % 360.0)
    m = np.array(readings)
    err = _wrap(calibrated_heading_deg(held, m) - np.array(truth))
    floor = _wrap(_floor_headings(rig.board, rig.sim, m) - np.array(truth))
    rms = float(np.sqrt(np.mean(err ** 2)))
    floor_rms = float(np.sqrt(np.mean(floor ** 2)))
    assert floor_rms < 0.05  # the check itself is sound: the truth inverts its readings to the noise
    assert rms <= 1.2 * floor_rms, (rms, floor_rms)


def trapezoid_total(distance_deg: float, rate_deg_per_min: float = 500.0, accel: float = 10.0) -> float:
    v = min(rate_deg_per_min / 60.0, math.sqrt(accel * distance_deg))
    return 2 * v / accel + (distance_deg - v * v / accel) / v


def test_boards_one_after_another_turn_back_and_never_wind_more_than_a_turn() -> None:
    rig = make_rig()  # the fast table
    targets: list[float] = []
    rig.hooks.append(lambda data: targets.append(float(data.split(b"X")[1])) if b"G0 X" in data else None)
    turns = []
    for _ in range(3):
        targets.clear()
        outcome = rig.run(capture=CaptureKind.CONTINUOUS)
        assert outcome.run.verdict in (Verdict.PASS, Verdict.MARGINAL), outcome.run.error
        assert outcome.capture is not None
        turns.append(outcome.capture.metadata["turn_deg"])
        assert max(abs(t) for t in targets) <= 360.0
        # the turn, then the verification in one sweep: it never reverses
        verification = targets[1:]
        assert len(verification) in (7, 8), targets  # the turn's end is a verification angle from the 2nd board
        steps = np.diff([targets[0], *verification])
        assert np.all(steps < 0) or np.all(steps > 0), targets
    assert turns == ["0..360", "22.5..-337.5", "-22.5..337.5"]  # up, back down, up: the cable never winds on


def test_soft_limits_with_less_than_a_turn_of_travel_say_what_the_station_needs() -> None:
    rig = make_rig(settings={22: 1, 20: 1, 130: 200.0})
    rig.grbl.power_cycle()
    rig.clock.sleep(3)
    with pytest.raises(TravelError) as caught:
        rig.run(rig.stage(connect=False, unlock=True), capture=CaptureKind.CONTINUOUS)
    message = str(caught.value)
    assert "$20=1" in message and "$130=200" in message and "360" in message
    assert "\n" not in message
    assert rig.board.cal_read() is None
    # 360 deg of travel (machine space -360..0, GRBL's default homing direction) is enough: it turns down
    rig = make_rig(settings={22: 1, 20: 1, 130: 360.0})
    rig.grbl.power_cycle()
    rig.clock.sleep(3)
    outcome = rig.run(rig.stage(connect=False, unlock=True), capture=CaptureKind.CONTINUOUS)
    assert outcome.run.verdict in (Verdict.PASS, Verdict.MARGINAL), outcome.run.error
    assert -360.0 - 1e-6 <= min(rig.grbl.mpos()[0], 0.0) and rig.grbl.mpos()[0] <= 0.0


def test_a_slip_during_the_turn_is_caught_and_nothing_written() -> None:
    rig = make_rig()
    slipped = []

    def slip(data: bytes) -> None:
        if data == b"?" and not slipped and rig.grbl.mpos()[0] > 180.0:
            slipped.append(True)
            rig.grbl.mount_deg += 10.0  # the table slips on its shaft: the controller does not know
    rig.hooks.append(slip)
    outcome = rig.run(capture=CaptureKind.CONTINUOUS)
    assert slipped
    assert outcome.run.verdict is Verdict.ERROR and outcome.run.failed_step == "fit", outcome.run.error
    assert rig.board.cal_read() is None


def test_a_reset_during_the_turn_is_an_error_blamed_on_the_capture() -> None:
    rig = make_rig(fast=False)
    count = [0]

    def reset(data: bytes) -> None:
        if data == b"?" and rig.grbl.mpos()[0] > 90.0 and not count[0]:
            count[0] += 1
            rig.grbl.receive(b"\x18")
    rig.hooks.append(reset)
    outcome = rig.run(capture=CaptureKind.CONTINUOUS)
    assert outcome.run.verdict is Verdict.ERROR and outcome.run.failed_step == "capture", outcome.run.error
    assert "Alarm" in outcome.run.error or "ALARM" in outcome.run.error
    assert rig.board.cal_read() is None
    assert not rig.board.get_state().streaming  # the stream was stopped on the way out


def test_the_path_round_the_table() -> None:
    # from machine zero the turn goes up; from above zero it comes back down; from below it goes up
    assert plan_turn(0.0) == (0.0, 360.0)
    assert plan_turn(22.5) == (22.5, -337.5)
    assert plan_turn(-22.5) == (-22.5, 337.5)
    # in a soft-limited machine space -360..0 it turns down from 0
    assert plan_turn(0.0, (-360.0, 0.0)) == (0.0, -360.0)
    with pytest.raises(TravelError):
        plan_turn(0.0, (-200.0, 0.0))
    # the verification sweeps from the turn's end, no reversal, the shorter way
    assert verify_order(360.0, VERIFY) == [337.5, 292.5, 247.5, 202.5, 157.5, 112.5, 67.5, 22.5]
    assert verify_order(-337.5, VERIFY) == [-337.5, -292.5, -247.5, -202.5, -157.5, -112.5, -67.5, -22.5]
    path = verify_order(337.5, VERIFY)
    assert sorted(p % 360 for p in path) == sorted(VERIFY) and max(abs(p) for p in path) <= 360.0
    assert all(b < a for a, b in zip(path, path[1:])) or all(b > a for a, b in zip(path, path[1:]))


def test_a_stage_that_cannot_report_its_position_captures_in_steps() -> None:
    from bench.station.stages import ManualStage
    from mocks.stage import SimulatedStage
    assert default_capture_kind(ManualStage()) is CaptureKind.STEPS
    rig = make_rig()
    assert default_capture_kind(SimulatedStage(rig.sim)) is CaptureKind.STEPS
    outcome = rig.run(SimulatedStage(rig.sim), capture=CaptureKind.CONTINUOUS)
    assert outcome.run.verdict is Verdict.ERROR and "--capture steps" in outcome.run.error


def test_cli_soft_limits_refused_in_one_line_and_continuous_by_default(cli_rig, capsys, tmp_path) -> None:  # noqa: F811
    rig = cli_rig(settings={22: 1, 20: 1, 130: 200.0})
    rig.grbl.power_cycle()
    code, err, runs = _calibrate(capsys, tmp_path, "--stage-unlock")
    assert code == 2, err
    lines = [line for line in err.splitlines() if "error" in line]
    assert len(lines) == 1 and "$130=200" in lines[0] and "--capture steps" in lines[0], err
    assert "Traceback" not in err
    # the same station with --capture steps runs its 36 stops inside the travel
    rig = cli_rig(settings={22: 1, 20: 1, 130: 360.0, 23: 1})
    rig.grbl.power_cycle()
    code, err, runs = _calibrate(capsys, tmp_path, "--stage-unlock", "--capture", "steps")
    assert code == 0, err
    assert "# capture: continuous" not in _capture_text(tmp_path, runs[-1]["id"])
    rig = cli_rig(settings={22: 1, 20: 1, 130: 360.0, 23: 1})
    rig.grbl.power_cycle()
    code, err, runs = _calibrate(capsys, tmp_path, "--stage-unlock")
    assert code == 0, err
    assert "# capture: continuous" in _capture_text(tmp_path, runs[-1]["id"])


def _capture_text(tmp_path, run_id: int) -> str:
    from bench.station.results import ResultsStore
    store = ResultsStore(f"sqlite:///{tmp_path / 'r.sqlite'}")
    try:
        return store.capture_csv(run_id)
    finally:
        store.close()
