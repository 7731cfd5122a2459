"""Stop means stop (issue 29): a run that ends while the GRBL turntable turns stops it (feed hold, then a soft reset
once held) and says so; the simulated controller then reports Hold, Idle or the Alarm a reset leaves, with MPos
no longer changing, read from the controller itself."""

from __future__ import annotations

import pytest

from bench.procedures.turn import CaptureKind
from bench.station.limits import load_limits
from bench.station.outcome import AbortSwitch, Verdict
from bench.station.station import StationSettings, calibrate_board
from tests.drivers.test_grbl import make_rig


def _status(rig) -> tuple[str, float]:
    """The controller's own status report: its state and its X machine position."""
    text = rig.rt(b"?").decode()
    report = next(line for line in text.splitlines() if line.startswith("<"))
    fields = report.strip("<>").split("|")
    mpos = next(f for f in fields if f.startswith(("MPos:", "WPos:")))
    return fields[0].split(":")[0], float(mpos.split(":")[1].split(",")[0])


@pytest.mark.parametrize("how", ["ctrl-c", "second ctrl-c"])
def test_ctrl_c_mid_turn_stops_the_table_within_1_s(how: str) -> None:
    rig = make_rig()
    abort = AbortSwitch()
    asked: list[float] = []

    def progress(step: str, done: int, total: int, note: str) -> None:
        if step == "capture" and "turning" in note and done > 30 and not asked:
            asked.append(rig.clock.monotonic())
            if how == "second ctrl-c":
                raise KeyboardInterrupt  # "Ctrl-C again to stop at once": raised where the run is
            abort.request()
    outcome = calibrate_board(rig.board, rig.stage(connect=False), load_limits(),
                              StationSettings(capture=CaptureKind.CONTINUOUS), progress=progress, abort=abort)
    assert asked, "the turn never reported progress"
    assert outcome.run.verdict is Verdict.ABORTED, outcome.run.error
    assert "the turntable was moving: stopped (feed hold, then reset)" in outcome.run.error
    resets = [t for t, data in rig.written if b"\x18" in data and t >= asked[0]]
    holds = [t for t, data in rig.written if b"!" in data and t >= asked[0]]
    assert holds and resets and holds[0] <= resets[0] <= asked[0] + 1.0, (asked, holds, resets)
    state, mpos = _status(rig)
    rig.clock.sleep(0.5)
    state_later, mpos_later = _status(rig)
    assert state in ("Hold", "Idle", "Alarm") and state_later in ("Hold", "Idle", "Alarm"), (state, state_later)
    assert mpos_later == mpos, (mpos, mpos_later)


def test_without_the_stop_the_table_would_turn_on() -> None:
    """The test above can fail: a turn left alone goes on (the controller reports Run, MPos moving)."""
    rig = make_rig()
    stage = rig.stage()
    stage.begin_move(300.0)
    rig.clock.sleep(0.2)
    state, mpos = _status(rig)
    rig.clock.sleep(0.5)
    state_later, mpos_later = _status(rig)
    assert state == state_later == "Run" and mpos_later != mpos


def _drop_next_ok(rig) -> list[bytes]:
    """The line eats the controller's next 'ok' (a noisy cable, a USB hiccup): it never reaches the host."""
    dropped: list[bytes] = []
    real = rig.grbl.read_output

    def read_output() -> bytes:
        data = real()
        if not dropped and b"ok\r\n" in data:
            dropped.append(b"ok\r\n")
            data = data.replace(b"ok\r\n", b"", 1)
        return data
    rig.grbl.read_output = read_output
    return dropped


def test_a_lost_ok_is_recovered_within_one_command_and_a_real_error_is_reported_as_itself() -> None:
    rig = make_rig()
    stage = rig.stage()
    dropped = _drop_next_ok(rig)
    stage.command("G21")  # its ok is lost: a sync point brings the driver back in step within this command
    assert dropped, "the line did not lose the ok"
    assert any("back in step" in line for line in rig.log), rig.log
    stage.command("G90")  # the next command gets its own ok
    stage.move_to(45.0)  # and a move works end to end
    state, mpos = _status(rig)
    assert state == "Idle" and abs(mpos - 45.0) < 0.01
    from drivers.grbl import GrblError
    with pytest.raises(GrblError) as raised:
        stage.command("G5 X1")  # unsupported: GRBL 1.1 answers error:20 (unsupported or invalid g-code command)
    assert raised.value.code == 20, raised.value
    stage.command("G90")  # and still in step after it
