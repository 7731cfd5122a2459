"""A station with a power switch: a board that stops answering mid-run is power-cycled, identified again and its
run completed or recorded as ERROR, within the station's deadline on the simulated clock; after the write, a power
cycle proves the board keeps its calibration (its boot counter moved, the record is the same)."""

from __future__ import annotations

import json

import pytest

from bench.cli import main
from bench.station.limits import load_limits
from bench.station.outcome import CalibrationState, Verdict
from bench.station.power import SimulationPowerSwitch
from bench.station.station import StationSettings, calibrate_board
from drivers import ManualClock
from firmware_protocol import storage
from firmware_protocol.calibration import CalibrationRecord
from mocks.stage import SimulatedStage
from tests.conftest import open_sim

BOARD = "mock://?profile=typical&seed=7"
# the CLI's in-process runs: host and board on one simulated clock (the hung board's reply timeouts, the power-off
# and the boot wait pass at once); the same board and the same hang as the twins on a ManualClock above
SIMULATED = "&simulated_time=true"
SETTINGS = StationSettings(deadline_s=600.0)


def _station(url: str, power: str | None = "same", settings: StationSettings = SETTINGS, switch=None,
             link: str = "serial"):
    clock = ManualClock()
    board, sim = open_sim(url, clock=clock, link=link)
    if switch is None and power == "same":
        switch = SimulationPowerSwitch(sim)
    steps: list[tuple[str, int, int, str, int]] = []
    start = clock.monotonic()
    outcome = calibrate_board(board, SimulatedStage(sim), load_limits(), settings,
                              progress=lambda s, d, t, n: steps.append((s, d, t, n, sim.commands)), power=switch)
    return outcome, sim, steps, clock.monotonic() - start


def _row(outcome, name: str):
    return next(r for r in outcome.run.measurements if r.name == name)


def _commands_in(step: str, link: str = "serial") -> tuple[int, int]:
    """The board's command counts over the ``step`` of a clean run of the same board (the twin of a faulted one)."""
    _, _, steps, _ = _station(BOARD, power=None, link=link)
    counts = [c for s, _, _, _, c in steps if s == step]
    return min(counts), max(counts)


def test_a_board_that_hangs_mid_capture_is_power_cycled_and_its_run_completes_within_the_deadline(link) -> None:
    first, last = _commands_in("capture", link)
    hang = (first + last) // 2
    outcome, sim, steps, elapsed_s = _station(BOARD + f"&hang_after={hang}", link=link)
    run = outcome.run
    assert run.verdict in (Verdict.PASS, Verdict.MARGINAL), run.error
    assert elapsed_s < SETTINGS.deadline_s
    notes = [n for s, _, _, n, _ in steps if s == "capture"]
    assert "no answer: power-cycling through mock" in notes
    assert sim.boot_counter == 3  # booted, brought back mid-capture, cycled after the write
    assert _row(outcome, "power_recoveries").value == 1.0
    assert _row(outcome, "calibration_kept_over_power_cycle").value == 1.0
    names = [r.name for r in run.measurements]
    assert len(names) == len(set(names))  # the capture ran again: no figure counted twice
    held = storage.active_record(sim.nvm.read(0, storage.STORAGE_SIZE))
    assert held is not None and CalibrationRecord.unpack(held.data).to_json_dict() == run.calibration
    assert run.calibration_state is CalibrationState.NEW


def test_the_same_hang_without_a_power_switch_is_an_error_not_a_hang() -> None:
    first, last = _commands_in("capture")
    outcome, sim, _, elapsed_s = _station(BOARD + f"&hang_after={(first + last) // 2}", power=None)
    assert outcome.run.verdict is Verdict.ERROR and outcome.run.failed_step == "capture"
    assert "no reply" in outcome.run.error
    assert sim.hung and sim.boot_counter == 1
    assert elapsed_s < SETTINGS.deadline_s
    assert "power_recoveries" not in [r.name for r in outcome.run.measurements]


def test_a_board_that_loses_power_mid_write_is_cycled_and_the_write_done_again() -> None:
    outcome, sim, steps, elapsed_s = _station(BOARD + "&power_cut_at_byte=40")
    run = outcome.run
    assert run.verdict in (Verdict.PASS, Verdict.MARGINAL), run.error
    assert elapsed_s < SETTINGS.deadline_s
    assert "no answer: power-cycling through mock" in [n for s, _, _, n, _ in steps if s == "write"]
    assert sim.boot_counter == 3
    held = storage.active_record(sim.nvm.read(0, storage.STORAGE_SIZE))
    assert held is not None and CalibrationRecord.unpack(held.data).to_json_dict() == run.calibration


def test_a_switch_on_the_wrong_outlet_ends_the_run_as_error_within_the_deadline() -> None:
    first, last = _commands_in("capture")
    _, elsewhere = open_sim("mock://?profile=ideal")
    outcome, sim, _, elapsed_s = _station(BOARD + f"&hang_after={(first + last) // 2}",
                                          switch=SimulationPowerSwitch(elsewhere, clock=None))
    run = outcome.run
    assert run.verdict is Verdict.ERROR and run.failed_step == "capture"
    assert "power-cycled through mock, the board does not answer" in run.error
    assert elapsed_s < SETTINGS.deadline_s
    assert sim.hung and elsewhere.boot_counter == 2


class _Inert:
    """A switch wired to nothing: it says yes and nothing happens."""

    name = "inert"

    def on(self) -> None:
        pass

    def off(self) -> None:
        pass

    def cycle(self, off_s: float = 1.0) -> None:
        pass


def test_a_switch_that_does_not_cycle_the_board_is_found_out_by_the_boot_counter() -> None:
    outcome, sim, _, _ = _station(BOARD, switch=_Inert())
    run = outcome.run
    assert run.verdict is Verdict.ERROR and run.failed_step == "write"
    assert "did not power-cycle the board: its boot counter stayed 1" in run.error
    assert run.calibration_state is CalibrationState.NONE  # what it wrote was taken back out
    assert storage.active_record(sim.nvm.read(0, storage.STORAGE_SIZE)) is None


class _ForgetfulBoard(SimulationPowerSwitch):
    """The board's storage does not survive power-off (a dead retention cap, an NVM that is really RAM)."""

    def on(self) -> None:
        self.simulation.nvm.erase(0, storage.STORAGE_SIZE)
        super().on()


def test_a_board_that_loses_its_calibration_over_a_power_cycle_fails() -> None:
    clock = ManualClock()
    board, sim = open_sim(BOARD, clock=clock)
    outcome = calibrate_board(board, SimulatedStage(sim), load_limits(), SETTINGS, power=_ForgetfulBoard(sim))
    run = outcome.run
    assert run.verdict is Verdict.FAIL and run.failed_step == "write"
    assert run.error == "write: the board lost the calibration over a power cycle (its storage does not keep it)"
    assert _row(outcome, "calibration_kept_over_power_cycle").verdict.value == "FAIL"


def test_a_run_past_the_station_deadline_is_an_error() -> None:
    outcome, _, _, elapsed_s = _station(BOARD + "&stall_ms=400", power=None,
                                        settings=StationSettings(deadline_s=20.0))
    assert outcome.run.verdict is Verdict.ERROR
    assert "took longer than the station's deadline of 20 s" in outcome.run.error
    assert elapsed_s < 20.0 + 10.0  # ended at the next step after the deadline, not at the end of the run


def _assert_recovered_once(code: int, capsys) -> None:
    """calibrate --json ended well, power-cycled the board once and found its record kept."""
    out, err = capsys.readouterr()
    assert code == 0, err
    run = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    figures = {m["name"]: m["value"] for m in run["measurements"]}
    assert figures["power_recoveries"] == 1 and figures["calibration_kept_over_power_cycle"] == 1


def test_calibrate_cli_with_power_mock_recovers_a_hung_board(tmp_path, capsys) -> None:
    first, last = _commands_in("capture")
    port = BOARD + f"&hang_after={(first + last) // 2}" + SIMULATED
    code = main(["calibrate", "--port", port, "--stage", "mock", "--power", "mock", "--power-off", "0.05",
                 "--db", f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path / "reports"), "--json"])
    _assert_recovered_once(code, capsys)


@pytest.mark.parametrize(("argv", "says"), [
    (["--power", "plug:1"], "--power 'plug:1': unknown power switch"),
    (["--power", "mock-control:localhost"], "expected mock-control:HOST:PORT"),
    (["--deadline", "0"], "--deadline 0: must be a positive number"),
    (["--power-off", "-1"], "--power-off -1: must be within 0..600"),
])
def test_bad_power_flags_are_one_line(tmp_path, capsys, argv: list[str], says: str) -> None:
    code = main(["calibrate", "--port", BOARD, "--stage", "mock", "--db", f"sqlite:///{tmp_path / 'r.sqlite'}",
                 "--out", str(tmp_path / "reports"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err, err


def test_station_file_gives_a_fixture_its_power_switch_and_the_deadline(tmp_path, capsys) -> None:
    first, last = _commands_in("capture")
    station = tmp_path / "station.toml"
    station.write_text(f'station_id = "line-2"\ndeadline_s = 600\n[[fixture]]\nname = "A"\n'
                       f'port = "{BOARD}&hang_after={(first + last) // 2}{SIMULATED}"\nstage = "mock"\n'
                       'power = "mock"\n')
    code = main(["calibrate", "--station", str(station), "--power-off", "0", "--db",
                 f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path / "reports"), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    run = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    assert {m["name"]: m["value"] for m in run["measurements"]}["power_recoveries"] == 1
    station.write_text('[[fixture]]\nport = "mock://"\nstage = "mock"\npower = 3\n')
    assert main(["calibrate", "--station", str(station), "--out", str(tmp_path / "reports")]) == 2
    assert "[[fixture]] 1 power must be a string" in capsys.readouterr().err


def test_a_simulator_process_that_hangs_is_power_cycled_through_its_control_endpoint(tmp_path, capsys) -> None:
    """Real processes and real time: the board on a pty, a simulated GRBL turning it, the switch on the
    simulator's control endpoint; the hang comes at the same command as in the in-process twin."""
    from tests.bench.cli.test_cli import _control, mock_process
    _, _, steps, _ = _station(BOARD, power=None, settings=StationSettings(capture_steps=20))
    counts = [c for s, _, _, _, c in steps if s == "capture"]
    hang = (min(counts) + max(counts)) // 2
    # a table that turns a step's 18 deg in 0.05 s (0.63 s with --grbl-fast): the power cycle is under test, not the
    # turning, and the capture is step by step, so the table's speed changes no reading
    fast = ("--grbl-speed", "3600", "--grbl-accel", "36000")
    with mock_process("--pty", "--grbl", *fast, BOARD + f"&hang_after={hang}", count=3) as lines:
        port, control, grbl = lines[0], lines[1].split(" ", 1)[1], lines[2].split(" ", 1)[1]
        code = main(["calibrate", "--port", port, "--stage", f"grbl:{grbl}", "--stage-reply-timeout", "5",
                     "--power", f"mock-control:{control}", "--power-off", "0.2", "--steps", "20",
                     "--capture", "steps",  # the twin's capture, command for command (GRBL's default streams)
                     "--db", f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path / "reports"), "--json"])
        _assert_recovered_once(code, capsys)
        state = json.loads(_control(control, "power state")[3:])
        assert state == {"powered": True, "hung": False, "boot_counter": 3}
