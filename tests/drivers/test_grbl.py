"""The GRBL turntable: the simulated GRBL 1.1h (mocks/grbl.py) against its documented behaviour, and the
driver and the station against it, one test per row of issue 15's table.

Everything runs on one ManualClock shared by the simulated board, the simulated controller and the
driver, so GRBL's real timing (a 36-step capture at $110=500 takes minutes) costs no wall time.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
import serial

from bench.procedures.turn import CaptureKind
from bench.station.limits import load_limits
from bench.station.outcome import CalibrationState, Verdict
from bench.station.results import ResultsStore, summarise
from bench.station.station import StationSettings, calibrate_board
from drivers import CompassBoard, ManualClock
from drivers.grbl import (
    GrblAlarm,
    GrblConfigError,
    GrblError,
    GrblLocked,
    GrblMoveError,
    GrblNoAnswer,
    GrblReset,
    GrblStage,
    GrblStateError,
)
from mocks.firmware import SimulatedBoard
from mocks.grbl import FAST_TABLE, GrblSerial, GrblSimulator
from tests.conftest import open_sim

BOARD = "mock://?profile=typical&seed=3"


@dataclass
class Rig:
    """A simulated board in a fixture on a simulated GRBL turntable, and a driver for each, on one clock."""

    clock: ManualClock
    board: CompassBoard
    sim: SimulatedBoard
    grbl: GrblSimulator
    hooks: list[Callable[[bytes], None]] = field(default_factory=list)
    written: list[tuple[float, bytes]] = field(default_factory=list)
    log: list[str] = field(default_factory=list)

    def wire(self) -> GrblSerial:
        return GrblSerial(self.grbl, on_write=self._on_write)

    def _on_write(self, data: bytes) -> None:
        self.written.append((self.clock.monotonic(), data))
        for hook in list(self.hooks):
            hook(data)

    def stage(self, connect: bool = True, **kw) -> GrblStage:
        return GrblStage("sim-grbl", clock=self.clock, serial_instance=self.wire(), connect=connect,
                         log=self.log.append, **kw)

    def send(self, text: str) -> bytes:
        """Another sender's line, straight into the controller; its answer."""
        self.grbl.receive(text.encode() + b"\n")
        self.clock.sleep(0.2)
        return self.grbl.read_output()

    def rt(self, byte: bytes) -> bytes:
        """A real-time byte to the controller; what it answers."""
        self.grbl.receive(byte)
        self.clock.sleep(0.05)
        return self.grbl.read_output()

    def run(self, stage: GrblStage | None = None, **settings):
        """A station run; step by step unless ``capture=`` says otherwise (issue 15's rows are about steps)."""
        settings.setdefault("capture", CaptureKind.STEPS)
        return calibrate_board(self.board, stage or self.stage(connect=False), load_limits(),
                               StationSettings(**settings))

    def on_move(self, angle: float, action: Callable[[], None], nth: int = 1) -> None:
        """Run ``action`` just before the nth move to ``angle`` reaches the controller."""
        seen = [0]
        prefix = f"G0 X{angle:.4f}".encode()

        def hook(data: bytes) -> None:
            if prefix in data:
                seen[0] += 1
                if seen[0] == nth:
                    self.hooks.remove(hook)
                    action()
        self.hooks.append(hook)


def make_rig(url: str = BOARD, settings: dict[int, float] | None = None, fast: bool = True, **kw) -> Rig:
    clock = ManualClock()
    board, sim = open_sim(url, clock=clock)
    table = dict(FAST_TABLE) if fast else {}
    table.update(settings or {})
    rig = Rig(clock, board, sim, GrblSimulator(sim, settings=table, **kw))
    clock.sleep(0.1)
    rig.grbl.read_output()  # its power-up banner, before anyone listened
    return rig


def held_axes(rig: Rig) -> tuple:
    from firmware_protocol.messages import Axis
    return tuple(a for a in rig.board.info.axes if a in (Axis.X, Axis.Y))


def assert_error_nothing_written(rig: Rig, outcome, step: str, match: str) -> None:
    assert outcome.run.verdict is Verdict.ERROR, outcome.run.error
    assert outcome.run.failed_step == step, outcome.run.error
    assert outcome.run.failed_limits == []
    assert match in outcome.run.error
    assert rig.board.cal_read() is None  # nothing was written into the board


# --- the simulated controller is GRBL 1.1h as documented --------------------------------------------------

def test_simulated_grbl_ships_with_grbl_defaults_and_three_axes() -> None:
    rig = make_rig(fast=False)
    text = rig.send("$$").decode()
    for line in ("$100=250.000", "$110=500.000", "$120=10.000", "$130=200.000", "$10=1", "$13=0", "$20=0",
                 "$22=0"):
        assert line + "\r\n" in text
    assert "$103=" not in text and text.endswith("ok\r\n")
    assert rig.send("G0 A10") == b"error:20\r\n"  # stock GRBL 1.1 has no A axis
    assert rig.rt(b"?").startswith(b"<Idle|MPos:0.000,0.000,0.000|FS:0,0")
    rig4 = make_rig(axes=4)
    assert rig4.send("G0 A10") == b"ok\r\n"


def test_simulated_grbl_moves_in_whole_steps_with_its_rate_and_acceleration() -> None:
    rig = make_rig(fast=False, settings={100: 8.889})
    assert rig.send("G0 X10") == b"ok\r\n"
    rig.clock.sleep(30)
    assert b"MPos:10.012," in rig.rt(b"?")  # lround(10 * 8.889) = 89 steps = 10.0124
    # 90 deg at 500 deg/min (8.33 deg/s) and 10 deg/s^2: 90/8.333 + 8.333/10 = 11.63 s (a trapezoid)
    rig = make_rig(fast=False)
    start = rig.clock.monotonic()
    rig.send("G0 X90")
    rig.clock.now = start + 11.5
    assert rig.rt(b"?").startswith(b"<Run|")
    rig.clock.now = start + 11.7
    assert rig.rt(b"?").startswith(b"<Idle|MPos:90.000,")


def test_simulated_grbl_reset_in_motion_is_alarm_3_and_stays_in_alarm() -> None:
    rig = make_rig(fast=False)
    rig.send("G0 X90")
    rig.clock.sleep(2)
    out = rig.rt(b"\x18")
    assert out == b"ALARM:3\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"
    assert rig.send("G0 X0") == b"error:9\r\n"
    assert rig.send("$X") == b"[MSG:Caution: Unlocked]\r\nok\r\n"


def test_simulated_grbl_soft_limit_silences_it_until_reset() -> None:
    rig = make_rig(settings={20: 1, 22: 1})
    rig.send("$X")
    assert rig.send("G0 X10") == b"ALARM:2\r\n[MSG:Reset to continue]\r\n"  # no ok: the line never completes
    assert rig.rt(b"?") == b""  # not even '?' is answered
    assert rig.send("$X") == b""
    assert rig.rt(b"\x18") == b"\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"


def test_simulated_grbl_soft_limit_in_motion_stops_first() -> None:
    rig = make_rig(fast=False, settings={20: 1, 22: 1, 23: 1, 130: 100.0})
    rig.send("$X")
    rig.send("G0 X90")
    rig.clock.sleep(3)  # cruising at 500 deg/min: 0.83 s to stop at 10 deg/s^2
    assert rig.send("G0 X150") == b""  # the planner meets the limit: a controlled stop first
    assert rig.rt(b"?").startswith(b"<Hold:1|")  # status still answered while it decelerates
    rig.clock.sleep(2)
    assert rig.grbl.read_output() == b"ALARM:2\r\n[MSG:Reset to continue]\r\n"
    assert rig.rt(b"?") == b""
    assert 0 < rig.grbl.physical_deg() < 90


def test_simulated_grbl_homing_lock_has_no_alarm_line() -> None:
    rig = make_rig(settings={22: 1})
    wire = rig.wire()
    rig.grbl.power_cycle()
    rig.clock.sleep(2)
    wire.timeout = 0.1
    assert wire.read(1000) == b"\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"


def test_simulated_grbl_control_endpoint_commands() -> None:
    from mocks.grbl import control
    rig = make_rig()
    rig.send("G0 X90")
    rig.clock.sleep(0.3)
    assert control(rig.grbl, ["hold"]) == "ok"
    rig.clock.sleep(5)
    state = json.loads(control(rig.grbl, ["state"])[3:])
    assert state["state"] == "Hold:0" and 0 < state["mpos"][0] < 90
    assert control(rig.grbl, ["resume"]) == "ok"
    rig.clock.sleep(5)
    assert json.loads(control(rig.grbl, ["state"])[3:])["state"] == "Idle"
    assert control(rig.grbl, ["latency", "2100"]) == "ok" and rig.grbl.latency_s == pytest.approx(2.1)
    assert control(rig.grbl, ["power-cycle"]) == "ok"
    state = json.loads(control(rig.grbl, ["state"])[3:])
    assert state["mpos"][0] == 0.0 and state["physical_deg"] == pytest.approx(90.0)  # the table did not move
    assert control(rig.grbl, ["fly"]).startswith("error")


# --- the table of issue 15, row by row --------------------------------------------------------------------

def test_a_full_station_run_at_grbl_default_settings_passes() -> None:
    rig = make_rig(fast=False)
    start = rig.clock.monotonic()
    outcome = rig.run()
    assert outcome.run.verdict in (Verdict.PASS, Verdict.MARGINAL), outcome.run.error
    assert rig.board.cal_read() is not None
    # GRBL's 500 deg/min and 10 deg/s^2 take minutes, simulated: no less than the trapezoids of the moves
    # (self-test 0 -> 90, back to 0, 35 steps of 10, the verification from 350: 12.5 then 7 x 45)
    def trapezoid_s(d: float, v: float = 500.0 / 60.0, a: float = 10.0) -> float:
        return 2.0 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a
    assert rig.clock.monotonic() - start >= (2 * trapezoid_s(90) + 35 * trapezoid_s(10) + trapezoid_s(12.5)
                                             + 7 * trapezoid_s(45))


def test_wpos_reports_are_read_with_the_wco() -> None:
    rig = make_rig(settings={10: 0})
    rig.send("G10 L2 P1 X5")
    stage = rig.stage()
    stage.move_to(30.0)
    assert stage.position_deg == pytest.approx(30.0) and rig.grbl.physical_deg() == pytest.approx(30.0)
    assert rig.run(stage).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_a_work_offset_does_not_shift_the_table() -> None:
    rig = make_rig()
    assert rig.send("G10 L2 P1 X5") == b"ok\r\n"
    stage = rig.stage()
    stage.move_to(0.0)
    assert rig.grbl.physical_deg() == pytest.approx(0.0)  # machine coordinates, not G54
    stage.move_to(10.0)
    assert rig.sim.env.heading_deg == pytest.approx(10.0)
    assert rig.run(stage).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


@pytest.mark.parametrize("how", ["$13=1 reports inches", "G20 left active"])
def test_inches_neither_misread_nor_spun(how: str) -> None:
    rig = make_rig(settings={13: 1} if how.startswith("$13") else None)
    if how.startswith("G20"):
        assert rig.send("G20") == b"ok\r\n"
    stage = rig.stage()
    stage.move_to(10.0)
    assert rig.grbl.physical_deg() == pytest.approx(10.0, abs=0.01)  # not 254 deg
    assert stage.position_deg == pytest.approx(10.0, abs=0.003)
    assert rig.run(stage).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_homing_lock_is_named_and_unlocked_only_when_asked() -> None:
    rig = make_rig(settings={22: 1})
    rig.grbl.power_cycle()
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "stage", "'$H'|'$X' to unlock")
    assert "$22=1" in outcome.run.error and "--stage-unlock" in outcome.run.error
    assert "ALARM:0" not in outcome.run.error
    assert not any(b"$X" in data for _, data in rig.written)  # never unlocked on its own
    assert rig.run(rig.stage(connect=False, unlock=True)).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_homing_lock_is_named_when_its_message_went_by_before_the_station_listened() -> None:
    # real GRBL prints [MSG:'$H'|'$X' to unlock] once, at power-up; a controller powered long before
    # the station opens its port (no reset on open) only shows an Alarm state, but $$ says $22=1
    rig = make_rig(settings={22: 1})  # make_rig reads the power-up output away, as nobody listened
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "stage", "$22=1")
    assert "--stage-unlock" in outcome.run.error and "homed" in outcome.run.error
    assert not any(b"$X" in data for _, data in rig.written)


def test_soft_limit_is_alarm_2_and_the_controller_is_left_answering() -> None:
    rig = make_rig(settings={20: 1, 22: 1, 23: 1, 130: 100.0})  # travel 0..100: the capture goes past it
    outcome = rig.run(rig.stage(connect=False, unlock=True))
    assert_error_nothing_written(rig, outcome, "capture", "ALARM:2")
    assert "soft limit" in outcome.run.error
    # the station reset it, so the next run is told of the Alarm, not "no answer"
    with pytest.raises(GrblLocked, match="--stage-unlock"):
        rig.stage()


def test_a_controller_silenced_by_a_limit_alarm_is_reset_at_connect() -> None:
    rig = make_rig(settings={20: 1, 22: 1, 23: 1, 130: 100.0})
    rig.send("$X")
    rig.send("G0 X150")  # ALARM:2, then silence until a reset
    with pytest.raises(GrblLocked, match="Alarm"):
        rig.stage()
    assert any("soft reset" in line for line in rig.log)


def test_slow_table_gets_a_deadline_from_its_settings() -> None:
    rig = make_rig(fast=False, settings={110: 300.0})  # 5 deg/s
    stage = rig.stage()
    assert stage.move_timeout_s(350.0) > 70.5  # 350 deg at 5 deg/s is 70 s + 1 s of ramps: more than 60
    stage.move_to(350.0)
    assert rig.grbl.physical_deg() == pytest.approx(350.0)
    assert rig.run(stage).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_a_move_given_up_stops_the_table() -> None:
    rig = make_rig()
    stage = rig.stage(move_timeout_s=5.0)
    rig.hooks.append(lambda data: rig.grbl.feed_hold() if data == b"?" and rig.grbl.state == "Run" else None)
    with pytest.raises(GrblMoveError, match="stopped it"):
        stage.move_to(300.0)
    where = rig.grbl.physical_deg()
    rig.clock.sleep(60)
    assert rig.grbl.physical_deg() == where and rig.grbl.state == "Alarm"  # stopped for good, not resumed


def test_a_coarse_table_is_judged_to_half_a_step() -> None:
    rig = make_rig(settings={100: 8.889})  # 3200 steps per turn
    stage = rig.stage()
    stage.move_to(10.0)
    assert stage.position_deg == pytest.approx(10.012)
    assert stage.tolerance_deg >= 0.5 / 8.889
    with pytest.raises(GrblConfigError, match="half a step"):
        rig.stage(tolerance_deg=0.01)
    assert rig.run(rig.stage(connect=False)).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


@pytest.mark.parametrize("state", ["Check", "Sleep"])
def test_check_mode_and_sleep_end_the_run_at_once(state: str) -> None:
    rig = make_rig()
    rig.send("$C" if state == "Check" else "$SLP")
    start = rig.clock.monotonic()
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "stage", {"Check": "check mode", "Sleep": "asleep"}[state])
    assert rig.clock.monotonic() - start < 5.0  # not a 60 s deadline


def test_check_mode_entered_mid_run_ends_it() -> None:
    rig = make_rig()
    rig.on_move(90.0, lambda: rig.grbl.receive(b"$C\n"))
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "self-test", "check mode")


@pytest.mark.parametrize("pause", ["hold", "door"])
def test_hold_and_door_are_waited_on_with_a_line(pause: str) -> None:
    rig = make_rig()
    stage = rig.stage()

    def pause_it() -> None:
        rig.grbl.feed_hold() if pause == "hold" else rig.grbl.open_door()
    rig.hooks.append(lambda data: pause_it() if data == b"?" and rig.grbl.state == "Run" else None)
    resumed = []

    def resume_later(data: bytes) -> None:
        if data == b"?" and rig.grbl.state in ("Hold", "Door") and rig.clock.monotonic() > t0 + 3 and not resumed:
            resumed.append(True)
            rig.hooks.clear()
            if pause == "door":
                rig.grbl.close_door()
            rig.grbl.cycle_start()
    t0 = rig.clock.monotonic()
    rig.hooks.append(resume_later)
    stage.move_to(180.0)
    assert resumed and rig.grbl.physical_deg() == pytest.approx(180.0)
    assert any({"hold": "Hold", "door": "Door"}[pause] in line and "waiting" in line for line in rig.log)


def test_hold_never_resumed_is_an_error_with_the_table_stopped() -> None:
    rig = make_rig()
    # the capture's first move is held and never resumed (the self-test's 0 needs no move: the table is there)
    rig.on_move(0.0, rig.grbl.feed_hold, nth=1)
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "capture", "did not reach")
    assert rig.grbl.state == "Alarm" and not rig.grbl.blocks


def test_arduino_reset_on_open_is_waited_for() -> None:
    rig = make_rig(reset_on_open=True)
    stage = rig.stage()
    assert rig.grbl.power_cycles == 1  # the port's opening reset it
    stage.move_to(45.0)
    assert rig.grbl.physical_deg() == pytest.approx(45.0)
    stage.move_to(0.0)
    assert rig.run(rig.stage(connect=False)).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_simulator_process_grbl_resets_on_open_and_takes_control_commands() -> None:
    """The pty served by `mock --pty --grbl`: an Arduino-like reset when the port opens, and the
    control endpoint's grbl commands; real (wall-clock) time, a fast table."""
    from tests.bench.cli.test_cli import _control, mock_process
    with mock_process("--pty", "--grbl", "--grbl-fast", "--grbl-reset-on-open", "mock://?profile=ideal",
                      count=3) as lines:
        control, grbl = lines[1].split(" ", 1)[1], lines[2].split(" ", 1)[1]
        stage = GrblStage(grbl, reply_timeout_s=5.0)  # generous: the simulator shares a loaded machine
        try:
            state = json.loads(_control(control, "grbl state")[3:])
            assert state["power_cycles"] == 1 and state["state"] == "Idle"
            stage.move_to(30.0)
            assert json.loads(_control(control, "truth")[3:])["heading_deg"] == pytest.approx(30.0)
            assert _control(control, "grbl power-cycle") == "ok"
            with pytest.raises(GrblReset):
                stage.move_to(60.0)
        finally:
            stage.close()


def test_latency_beyond_the_reply_timeout_names_the_flag_that_fixes_it() -> None:
    rig = make_rig(latency_s=2.1)
    with pytest.raises(GrblNoAnswer, match="--stage-reply-timeout"):
        rig.stage()
    rig = make_rig(latency_s=2.1)
    stage = rig.stage(reply_timeout_s=5.0)
    stage.move_to(20.0)
    assert rig.grbl.physical_deg() == pytest.approx(20.0)


@pytest.mark.parametrize("when", ["before connect", "during the settings"])
def test_a_stray_error_is_not_taken_for_the_reply_to_our_line(when: str) -> None:
    rig = make_rig()
    if when == "before connect":
        rig.grbl.latency_s = 0.3
        rig.grbl.receive(b"$H\n")  # another sender's homing, with $22=0: its error:5 arrives after we open
    else:
        rig.hooks.append(lambda data: rig.grbl.receive(b"$H\n") if data == b"$$\n" else None)
    stage = rig.stage()
    stage.move_to(30.0)
    assert rig.grbl.physical_deg() == pytest.approx(30.0)
    assert stage.stray_replies == ["error:5"]
    assert any("ignored a reply to no line of ours" in line for line in rig.log)
    stage.move_to(0.0)
    assert rig.run(stage).run.verdict in (Verdict.PASS, Verdict.MARGINAL)


def test_axis_a_is_refused_on_stock_grbl_and_used_on_four_axes() -> None:
    rig = make_rig()
    with pytest.raises(GrblConfigError, match="3 axes"):
        rig.stage(axis="A")
    rig = make_rig(axes=4, axis="A")
    stage = rig.stage(axis="A")
    stage.move_to(60.0)
    assert rig.grbl.mpos()[3] == pytest.approx(60.0) and rig.sim.env.heading_deg == pytest.approx(60.0)


def test_status_is_polled_at_no_more_than_10_hz() -> None:
    rig = make_rig(fast=False)
    stage = rig.stage()
    start = rig.clock.monotonic()
    for angle in (180.0, 190.0, 0.0):
        stage.move_to(angle)
    polls = [t for t, data in rig.written if data == b"?" and t >= start]
    assert len(polls) > 100
    assert min(b - a for a, b in zip(polls, polls[1:])) >= 0.1 - 1e-9  # GRBL's notes: 5 to 10 Hz at most

def test_a_reset_in_a_move_is_alarm_3_blamed_on_the_step_it_was_in() -> None:
    rig = make_rig(fast=False)
    rig.on_move(10.0, lambda: rig.hooks.append(
        lambda data: (rig.hooks.clear(), rig.grbl.receive(b"\x18")) if data == b"?" else None))
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "capture", "ALARM:3")


def test_power_cycle_at_90_during_the_self_test_is_an_error_with_nothing_written() -> None:
    rig = make_rig()
    rig.on_move(0.0, rig.grbl.power_cycle, nth=1)  # at 90 deg, before the capture's first move
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "capture", "position is lost")
    assert rig.grbl.physical_deg() == pytest.approx(90.0)


def test_a_constant_offset_without_a_banner_is_caught_by_the_mounting_check() -> None:
    rig = make_rig()
    rig.send("G0 X90")
    rig.clock.sleep(5)
    rig.grbl.power_cycle()  # before the station opens the port: it never sees the banner
    rig.clock.sleep(3)
    outcome = rig.run()
    assert_error_nothing_written(rig, outcome, "fit", "deg from where the turntable says it is")
    assert "+89" in outcome.run.error or "+90" in outcome.run.error or "+91" in outcome.run.error
    # a fixture really mounted at 90 deg says so in the station file, and then passes
    rig2 = make_rig()
    rig2.send("G0 X90")
    rig2.clock.sleep(5)
    rig2.grbl.power_cycle()
    rig2.clock.sleep(3)
    assert rig2.run(mounting_deg=90.0).run.verdict in (Verdict.PASS, Verdict.MARGINAL)
    # and its calibration gives the board's true heading, not the table's angle
    from bench.procedures.measure import read_field
    from bench.records.calibration import calibrated_heading_deg
    from firmware_protocol.calibration import CalibrationRecord
    stored = rig2.board.cal_read()
    assert stored is not None
    held = CalibrationRecord.unpack(stored[1])
    for angle in (0.0, 120.0):
        rig2.stage().move_to(angle)
        heading = float(calibrated_heading_deg(held, read_field(rig2.board, axes=held_axes(rig2)).field_a_per_m)[0])
        assert abs((heading - rig2.sim.env.heading_deg + 180) % 360 - 180) < 1.0
        assert rig2.sim.env.heading_deg == pytest.approx((angle + 90.0) % 360)


def test_a_lost_step_in_the_capture_is_caught() -> None:
    rig = make_rig()
    # the table slips 10 degrees (the controller does not know) once the capture is halfway
    rig.on_move(180.0, lambda: setattr(rig.grbl, "mount_deg", rig.grbl.mount_deg + 10.0))
    outcome = rig.run()
    assert outcome.run.verdict is Verdict.ERROR and rig.board.cal_read() is None
    assert outcome.run.failed_step == "fit"


@pytest.mark.parametrize("before", ["none", "a previous record"])
def test_a_reset_after_the_write_puts_the_previous_record_back(before: str) -> None:
    rig = make_rig()
    if before != "none":
        first = rig.run()
        assert first.run.verdict in (Verdict.PASS, Verdict.MARGINAL)
    held = rig.board.cal_read()
    rig.on_move(22.5 + 45.0 * 3, rig.grbl.power_cycle)  # in the verification
    outcome = rig.run()
    assert outcome.run.verdict is Verdict.ERROR and outcome.run.failed_step == "verify"
    assert outcome.run.calibration_state is (CalibrationState.NONE if before == "none" else
                                             CalibrationState.RESTORED)
    assert rig.board.cal_read() == held


def test_a_stage_fault_is_not_counted_in_yield_or_cpk(tmp_path) -> None:
    rig = make_rig()
    good = rig.run()
    rig.on_move(90.0, rig.grbl.power_cycle)
    bad = rig.run()
    assert bad.run.verdict is Verdict.ERROR
    store = ResultsStore(f"sqlite:///{tmp_path / 'r.sqlite'}")
    store.record(good.run)
    store.record(bad.run)
    summary = summarise(store.runs())
    assert summary["judged"] == 1 and summary["yield"] == 1.0 and summary["errors"] == 1
    assert all(p["n"] == 1 for p in summary["parameters"].values())
    store.close()


# --- through the command line ----------------------------------------------------------------------------

@pytest.fixture
def cli_rig(monkeypatch):
    """calibrate on the command line, its board and GRBL simulated in-process on one ManualClock;
    ``--stage grbl:simgrbl://`` is the simulated controller."""
    from bench.cli import station_cmds

    rigs: list[Rig] = []
    real_for_url = serial.serial_for_url

    def make(**kw) -> Rig:
        rig = make_rig(**kw)
        rigs.append(rig)
        return rig

    def open_port(port: str, **kw) -> CompassBoard:
        return rigs[-1].board

    def for_url(url: str, *args, **kw):
        if url.startswith("simgrbl://"):
            return rigs[-1].wire()
        return real_for_url(url, *args, **kw)

    monkeypatch.setattr(station_cmds, "open_port", open_port)
    monkeypatch.setattr("drivers.grbl.serial.serial_for_url", for_url)
    return make


def _calibrate(capsys, tmp_path, *extra: str) -> tuple[int, str, list[dict]]:
    from bench.cli.app import main
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code = main(["calibrate", "--port", "mock://", "--stage", "grbl:simgrbl://", "--db", db, "--out",
                 str(tmp_path / "reports"), "--json", "--replug-wait", "0", *extra])
    _, err = capsys.readouterr()
    store = ResultsStore(db)
    runs = store.runs()
    store.close()
    return code, err, runs


def test_cli_a_stage_fault_exits_7_recorded_as_error(cli_rig, capsys, tmp_path) -> None:
    cli_rig(settings={22: 1}).grbl.power_cycle()
    code, _err, runs = _calibrate(capsys, tmp_path)
    assert code == 7
    assert runs[0]["verdict"] == "ERROR" and runs[0]["failed_limits"] == []
    assert "'$H'|'$X' to unlock" in runs[0]["error"]


def test_cli_unlock_flag_and_a_slow_table_pass(cli_rig, capsys, tmp_path) -> None:
    cli_rig(settings={22: 1, 110: 300.0}).grbl.power_cycle()
    code, err, runs = _calibrate(capsys, tmp_path, "--stage-unlock")
    assert code == 0, err
    assert runs[0]["verdict"] in ("PASS", "MARGINAL")
    assert "unlocking ($X)" in err


def test_cli_reply_timeout_and_tolerance_flags(cli_rig, capsys, tmp_path) -> None:
    cli_rig(latency_s=2.1)
    code, err, runs = _calibrate(capsys, tmp_path)
    assert code == 7 and runs[-1]["verdict"] == "ERROR" and "--stage-reply-timeout" in err
    cli_rig(latency_s=2.1, settings={100: 8.889})
    code, err, _runs = _calibrate(capsys, tmp_path, "--stage-reply-timeout", "5", "--stage-tolerance", "0.06")
    assert code == 0, err
    cli_rig(settings={100: 8.889})
    code, err, _runs = _calibrate(capsys, tmp_path, "--stage-tolerance", "0.01")
    assert code == 2 and "half a step" in err


def test_cli_station_file_mounting_deg(cli_rig, capsys, tmp_path) -> None:
    """A fixture mounted at 90 deg says so in the station file; without it, the same fixture is an ERROR."""
    from bench.cli.app import main

    def rotated() -> None:
        rig = cli_rig()
        rig.send("G0 X90")
        rig.clock.sleep(5)
        rig.grbl.power_cycle()  # GRBL's 0 is now at the table's 90
        rig.clock.sleep(3)

    station = tmp_path / "station.toml"
    for mounting, expected in ((90.0, 0), (None, 7)):
        rotated()
        line = "" if mounting is None else f"mounting_deg = {mounting}\n"
        station.write_text(f'[[fixture]]\nport = "mock://"\nstage = "grbl:simgrbl://"\n{line}')
        code = main(["calibrate", "--station", str(station), "--db", f"sqlite:///{tmp_path / 'r.sqlite'}",
                     "--out", str(tmp_path), "--replug-wait", "0"])
        _, err = capsys.readouterr()
        assert code == expected, err
    station.write_text('[[fixture]]\nport = "mock://"\nstage = "grbl:simgrbl://"\nmounting_deg = "east"\n')
    assert main(["calibrate", "--station", str(station), "--db", f"sqlite:///{tmp_path / 'r.sqlite'}"]) == 2


@pytest.mark.parametrize("command", ["calibrate", "capture"])
def test_a_mistyped_grbl_port_fails_at_once_with_one_line(capsys, tmp_path, command: str) -> None:
    from bench.cli.app import main
    db = tmp_path / "r.sqlite"
    argv = {"calibrate": ["calibrate", "--port", "mock://", "--stage", "grbl:/dev/nope", "--db", f"sqlite:///{db}",
                          "--out", str(tmp_path)],
            "capture": ["capture", "--port", "mock://", "--stage", "grbl:/dev/nope", "--csv",
                        str(tmp_path / "c.csv")]}[command]
    code = main(argv)
    _, err = capsys.readouterr()
    assert code == 3
    assert len(err.strip().splitlines()) == 1 and "no such device" in err
    if command == "calibrate":
        assert ResultsStore(f"sqlite:///{db}").runs() == []  # the port never opened: no run


def test_axis_a_help_and_refusal(capsys, cli_rig, tmp_path) -> None:
    from bench.cli.app import main
    assert main(["calibrate", "--help"]) == 0
    out, _ = capsys.readouterr()
    assert "stock GRBL 1.1 has 3 axes" in " ".join(out.split())
    cli_rig()
    code, err, _runs = _calibrate(capsys, tmp_path, "--stage-axis", "A")
    assert code == 2 and "3 axes" in err


def test_grbl_errors_are_named() -> None:
    rig = make_rig()
    stage = rig.stage()
    with pytest.raises(GrblError, match="error:20"):
        stage.command("M999")
    rig.grbl.state = "Alarm"
    with pytest.raises(GrblError, match="error:9: G-code locked out during alarm"):
        stage.command("G0 X10")


def test_a_banner_after_connect_is_a_reset() -> None:
    rig = make_rig()
    stage = rig.stage()
    rig.grbl.soft_reset()
    with pytest.raises(GrblReset, match="position is lost"):
        stage.move_to(10.0)


def test_a_reboot_between_moves_is_caught_before_the_next_move_runs() -> None:
    rig = make_rig()
    stage = rig.stage()
    stage.move_to(90.0)
    rig.grbl.power_cycle()
    rig.clock.sleep(5)  # booted: it would run the next G0 from its new zero
    with pytest.raises(GrblReset):
        stage.move_to(100.0)
    assert not any(b"X100" in data for _, data in rig.written)  # never sent
    assert rig.grbl.physical_deg() == pytest.approx(90.0)


def test_alarm_mid_move_is_named() -> None:
    rig = make_rig(fast=False)
    stage = rig.stage()
    rig.hooks.append(lambda data: (rig.hooks.clear(), rig.grbl.receive(b"\x18")) if data == b"?" else None)
    with pytest.raises(GrblAlarm, match="ALARM:3"):
        stage.move_to(90.0)


def test_sleep_mid_move_ends_it() -> None:
    rig = make_rig()
    stage = rig.stage()
    rig.send("$SLP")
    with pytest.raises(GrblStateError, match="asleep"):
        stage.move_to(10.0)
