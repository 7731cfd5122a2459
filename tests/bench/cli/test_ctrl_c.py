"""Ctrl-C at randomly chosen progress events of calibrate leaves the board, the database and the
report consistent each time, and the verdict is printed (issue 16)."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from bench.station.outcome import EXIT_ABORTED
from bench.station.results import ResultsStore
from firmware_protocol.calibration import CalibrationRecord
from tests.killharness import count_events, run_killed


def _board_record(nvm: Path) -> bytes | None:
    import serial

    import mocks
    from drivers import ManualClock, open_board
    mocks.register()
    url = f"mock://?profile=typical&seed=6&nvm_file={nvm}"
    clock = ManualClock()
    with open_board(url, clock=clock, serial_instance=serial.serial_for_url(url, clock=clock)) as board:
        stored = board.cal_read()
    return None if stored is None else stored[1]


@pytest.mark.parametrize("kills", [6, pytest.param(20, marks=pytest.mark.slow)])
def test_ctrl_c_at_random_progress_events_of_calibrate(kills: int, tmp_path) -> None:
    """6 events in the default run (a run each, in a child process: a fork of this one, the CLI imported
    already), the issue's 20 in the slow tier."""
    nvm, out = tmp_path / "board.nvm", tmp_path / "reports"
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    # simulated time (host and board on one clock in the child): the kill points are progress events, not moments,
    # so the runs are the same; the stage's moves and the conversions cost no real time
    argv = ["calibrate", "--port", f"mock://?profile=typical&seed=6&simulated_time=true&nvm_file={nvm}", "--stage",
            "mock", "--db", db, "--out", str(out)]
    # one whole run first (here, in process: the forks below start with everything imported): the board then holds
    # a record to be kept or restored
    events = count_events(argv, forked=True)
    assert events > 40
    rng = random.Random(16)
    chosen = sorted(rng.sample(range(1, events + 1), kills))
    for event in chosen:
        before = _board_record(nvm)
        n_before = len(ResultsStore(db).runs())
        done = run_killed(argv, event, forked=True)  # a forked child: the real SIGINT, no interpreter start
        runs = ResultsStore(db).runs()
        assert len(runs) == n_before + 1, (event, "every run that started is recorded, once")
        run = runs[-1]
        # a Ctrl-C while the run is being recorded keeps its verdict (issue 29): the exit code is the record's
        exits = {"PASS": 0, "MARGINAL": 0, "FAIL": 1, "ERROR": 7, "ABORTED": EXIT_ABORTED}  # README, "Exit codes"
        assert done.returncode == exits[run["verdict"]], (event, done.stderr[-500:])
        assert run["measurement_count"] == len(run["measurements"])
        assert run["verdict"] in done.stdout, (event, "the verdict is printed")
        if run["verdict"] == "ABORTED":
            assert run["failed_step"], event
        # the board holds what the record says
        held = _board_record(nvm)
        if run["calibration_state"] == "new":
            assert held is not None and CalibrationRecord.unpack(held).to_json_dict() == run["calibration"], event
        else:
            assert run["calibration_state"] in ("old", "restored"), (event, run["calibration_state"])
            assert held == before, (event, run["calibration_state"])
        # the report of that run was written
        report = out / f"{run['board_serial']}-{run['run_uuid'][:8]}.html"
        assert report.exists() and run["verdict"] in report.read_text(), event


def test_a_missing_report_is_regenerated_from_the_database(tmp_path, capsys) -> None:
    from bench.cli import main
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    out = tmp_path / "reports"
    assert main(["calibrate", "--port", "mock://?profile=typical&seed=6&simulated_time=true", "--stage", "mock",
                 "--db", db, "--out", str(out)]) == 0
    (html,) = out.glob("*.html")
    original = html.read_text()
    html.unlink()
    capsys.readouterr()
    assert main(["results", "--db", db, "--board-reports", str(out)]) == 0
    again = html.read_text()
    run = ResultsStore(db).runs()[0]
    assert run["verdict"] in again and run["board_serial"] in again
    assert again.count("data:image/png;base64,") == original.count("data:image/png;base64,") == 2
