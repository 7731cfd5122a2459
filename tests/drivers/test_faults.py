"""Faults injected in the simulator, and the host keeping right: never a wrong value, nothing lost."""

from __future__ import annotations

import json

import pytest

from bench.algorithms.fit import fit_ellipse
from bench.cli import EXIT_TIMEOUT, main
from bench.procedures.capture import capture_free
from bench.procedures.measure import MeasurementMode, read_field
from drivers import CompassTimeoutError
from firmware_protocol.messages import Axis
from tests.conftest import open_sim


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_heading_through_a_lossy_line(capsys) -> None:
    # simulated time (host and board on one clock in process): the reply timeouts a lost byte costs pass at once
    port = "mock://?profile=ideal&heading_deg=200&byte_drop_rate=0.001&byte_corrupt_rate=0.001&seed=3&simulated_time=true"
    code, out, err = run(capsys, "heading", "--port", port, "--count", "200", "--json", "--interval", "0")
    assert code == 0, err
    readings = [json.loads(line)["heading_deg"] for line in out.splitlines()]
    assert len(readings) == 200
    assert max(abs(h - 200.0) for h in readings) < 0.05


def test_lossy_line_gives_exactly_the_values_of_a_clean_one(clock) -> None:
    faulty, sim = open_sim("mock://?profile=typical&seed=4&byte_drop_rate=0.001&byte_corrupt_rate=0.001")
    clean, _ = open_sim("mock://?profile=typical&seed=4")
    for k in range(300):
        assert faulty.read_flipped(averaging=2) == clean.read_flipped(averaging=2), k
    assert sim.bytes_damaged > 10 and faulty.transport.stats.retries > 3


def test_board_resetting_itself_is_caught_and_its_state_reapplied(link) -> None:
    board, sim = open_sim("mock://?profile=typical&seed=9&reset_every=25&noise_a_per_m=0", link=link)
    board.set_compensation(Axis.Y, 1200)
    first = read_field(board).field_a_per_m
    for _ in range(60):
        reading = read_field(board).field_a_per_m
        assert reading == pytest.approx(first, abs=0.01)  # the compensation is back after every reset
    assert board.resets_detected >= 2 and sim.boot_counter > 2


def test_stalled_replies_within_and_beyond_the_deadline() -> None:
    board, _ = open_sim("mock://?profile=ideal&stall_ms=100")
    board.read_raw()  # 100 ms is inside the 250 ms slack
    slow, _ = open_sim("mock://?profile=ideal&stall_ms=5000", identify=False)  # longer than all five attempts
    with pytest.raises(CompassTimeoutError, match="no reply within"):
        slow.identify()


def test_stalled_board_from_the_command_line(capsys) -> None:
    code, _, err = run(capsys, "info", "--port", "mock://?stall_ms=2000&simulated_time=true", "--timeout", "0.05")
    assert code == EXIT_TIMEOUT and len(err.strip().splitlines()) == 1


def test_unprompted_flip_is_re_measured_and_never_enters_the_capture() -> None:
    """The sensor flips unprompted during one flip pair of a capture: that pair is flipped and
    measured again, so the capture holds the board's true readings (the same seed without the upset)
    and nothing had to be flagged."""
    from mocks.stage import SimulatedStage
    board, sim = open_sim("mock://?profile=typical&seed=2&upset_flip_after=41")
    twin, twin_sim = open_sim("mock://?profile=typical&seed=2")
    capture = capture_free(board, 40, stage=SimulatedStage(sim), mode=MeasurementMode.OPEN_LOOP)
    truth = capture_free(twin, 40, stage=SimulatedStage(twin_sim), mode=MeasurementMode.OPEN_LOOP)
    assert sim.sensor.conversions > twin_sim.sensor.conversions  # the upset pair was measured again
    assert sum(capture.flagged) == 0
    assert capture.field_array() == pytest.approx(truth.field_array(), abs=0.2)
    fit = fit_ellipse(capture.field_array(), flags=capture.flagged)
    assert fit.n_excluded == 0


@pytest.mark.parametrize("upset_at", [5, 41, 77])
def test_an_unprompted_flip_in_feedback_is_flagged_or_harmless(upset_at: int) -> None:
    """Nulled, the sensor sits at its zero point, where its magnetisation does not matter; caught
    mid-settling, the collapsed residual makes the flip offset jump, and the reading is flagged."""
    board, sim = open_sim(f"mock://?profile=typical&seed=2&upset_flip_after={upset_at}")
    from bench.procedures.capture import tumble_attitudes
    from mocks.stage import SimulatedStage
    capture = capture_free(board, 40, stage=SimulatedStage(sim), mode=MeasurementMode.FEEDBACK)
    m = capture.field_array()
    for i, (heading, _, _) in enumerate(tumble_attitudes(40, 0.0, 0)):
        sim.set_runtime("heading_deg", heading)
        if not capture.flagged[i]:
            assert m[i] == pytest.approx(sim.true_field_at_sensors()[:2], abs=0.03), i


def test_strong_magnet_saturates_and_is_flagged() -> None:
    board, _ = open_sim("mock://?profile=typical&magnet_a_per_m=3000&upset_field_a_per_m=1e6")
    reading = read_field(board)
    assert reading.clipped and reading.flagged


@pytest.mark.parametrize("port", ["mock://?profile=typical&seed=31&unplug_after=50&replug_after=0.5",
                                  "mock-i2c://?profile=typical&seed=32&unplug_after=400&replug_after=0.5"])
def test_station_resumes_a_fixture_when_its_port_returns(tmp_path, capsys, port: str) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code, out, err = run(capsys, "calibrate", "--port", port, "--stage", "mock", "--db", db, "--out",
                         str(tmp_path), "--json")
    assert code == 0, err
    assert ("device disconnected" in err or "no acknowledge" in err) and "is back: resuming" in err
    from bench.station.results import ResultsStore
    runs = ResultsStore(db).runs()
    # every run that started is recorded: the one the unplug ended (ERROR, its step named), then the whole one
    assert [r["verdict"] for r in runs[:-1]] == ["ERROR"] * (len(runs) - 1) and len(runs) >= 2
    assert all(r["failed_step"] and r["calibration_state"] in ("none", "unknown") for r in runs[:-1])
    assert runs[-1]["verdict"] in ("PASS", "MARGINAL") and runs[-1]["calibration_state"] == "new"


def test_i2c_faults_never_give_a_wrong_reading() -> None:
    url = "mock://?profile=typical&seed=6"
    faulty, _ = open_sim(url + "&nack_rate=0.02&bit_flip_rate=0.0005", link="i2c")
    clean, _ = open_sim(url, link="i2c")
    for _ in range(100):
        assert faulty.read_flipped(averaging=2) == clean.read_flipped(averaging=2)


def test_fault_keys_are_validated(capsys) -> None:
    for url, fragment in [("mock://?byte_drop_rate=2", "byte_drop_rate"), ("mock://?reset_every=-1", "reset_every"),
                          ("mock-i2c://?stall_ms=5", "serial link only")]:
        code, _, err = run(capsys, "info", "--port", url)
        assert code == 2 and fragment in err
