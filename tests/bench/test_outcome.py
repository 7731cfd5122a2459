"""The outcome model: verdicts, exit codes, yield and first-pass yield, aborted runs recorded."""

from __future__ import annotations

import json

import pytest

from bench.cli import EXIT_USAGE, main
from bench.station.outcome import (
    EXIT_ABORTED,
    EXIT_ERROR,
    EXIT_FAIL,
    EXIT_PASS,
    AbortSwitch,
    Verdict,
    worst,
    worst_exit_code,
)
from bench.station.results import ResultsStore, summarise


def test_exit_codes_are_the_worst_verdict() -> None:
    assert worst_exit_code([]) == EXIT_PASS == 0
    assert worst_exit_code([Verdict.PASS, Verdict.MARGINAL]) == 0
    assert worst_exit_code([Verdict.PASS, Verdict.FAIL, Verdict.MARGINAL]) == EXIT_FAIL == 1
    assert worst_exit_code([Verdict.FAIL, Verdict.ERROR]) == EXIT_ERROR == 7
    assert worst_exit_code([Verdict.ERROR, Verdict.ABORTED, Verdict.PASS]) == EXIT_ABORTED == 130
    assert worst([Verdict.MARGINAL, Verdict.PASS]) is Verdict.MARGINAL


def _run(serial: str, verdict: str, run_id: int) -> dict:
    return {"id": run_id, "board_serial": serial, "verdict": verdict, "measurements": {}, "failed_limits": []}


def test_yield_counts_judged_runs_and_first_pass_yield_boards() -> None:
    runs = [_run("A", "FAIL", 1), _run("A", "PASS", 2),  # A passed on its second try
            _run("B", "ERROR", 3), _run("B", "MARGINAL", 4),  # a station error is not B's first pass
            _run("C", "ABORTED", 5), _run("D", "PASS", 6)]
    s = summarise(runs)
    assert s["runs"] == 6 and s["judged"] == 4 and s["passed"] == 3 and s["failed"] == 1
    assert s["yield"] == pytest.approx(3 / 4)
    assert s["boards"] == 3 and s["first_pass_yield"] == pytest.approx(2 / 3)  # A failed first; B and D passed
    assert s["errors"] == 1 and s["aborted"] == 1


def test_too_few_steps_is_bad_input_not_a_failed_board(tmp_path, capsys) -> None:
    code = main(["calibrate", "--port", "mock://", "--stage", "mock", "--steps", "3", "--db",
                 f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "--steps 3" in err and len(err.strip().splitlines()) == 1


def test_an_abort_is_recorded_with_its_step_and_the_verdict_printed(tmp_path, capsys, monkeypatch) -> None:
    """An abort requested mid-capture (as the first Ctrl-C does) ends the run at the next progress event."""
    from bench.station import station
    calls = {"n": 0}
    real = station.capture_turntable

    def capture_then_ctrl_c(board, stage, angles, averaging, progress, **kwargs):
        def tick(done, total, note):
            calls["n"] += 1
            if calls["n"] == 5:
                switch.request()
            progress(done, total, note)
        return real(board, stage, angles, averaging=averaging, progress=tick, **kwargs)

    switch = AbortSwitch()
    monkeypatch.setattr(station, "capture_turntable", capture_then_ctrl_c)
    monkeypatch.setattr("bench.cli.station_cmds.AbortSwitch", lambda: switch)
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code = main(["calibrate", "--port", "mock://?profile=typical&seed=3", "--stage", "mock", "--db", db,
                 "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert code == EXIT_ABORTED
    printed = json.loads(out.strip().splitlines()[-1])
    assert printed["verdict"] == "ABORTED" and printed["failed_step"] == "capture"
    stored = ResultsStore(db).runs()
    outcome = [(r["verdict"], r["failed_step"], r["calibration_state"]) for r in stored]
    assert outcome == [("ABORTED", "capture", "none")]


def test_schema_3_adds_the_outcome_columns(tmp_path) -> None:
    import sqlite3

    from bench.station.results import MIGRATIONS, SCHEMA_VERSION
    path = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    for _, _, statements in MIGRATIONS[:2]:
        for statement in statements:
            conn.execute(statement.format(serial="INTEGER"))
    conn.execute("INSERT INTO runs (run_uuid, board_serial, firmware_version, software_version, station_id, operator,"
                 " fixture, port, started_utc, finished_utc, limits_version, verdict, failed_limits, error, fit_json,"
                 " calibration_json, capture_csv, complete) VALUES ('u', 'S', 'f', 's', 'st', 'o', '1', 'p', 't',"
                 " 't', 'v', 'PASS', '[]', '', '{}', '{}', '', 1)")
    conn.execute("INSERT INTO schema_version VALUES (2)")
    conn.commit()
    conn.close()
    store = ResultsStore(f"sqlite:///{path}")
    assert store.schema_version == SCHEMA_VERSION >= 3
    old = store.runs()[0]
    assert old["verdict"] == "PASS" and old["failed_step"] == "" and old["calibration_state"] == ""


def test_a_measurement_the_board_cannot_make_is_not_measured_not_passed(tmp_path, capsys) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code = main(["calibrate", "--port", "mock://?profile=typical&seed=3&temperature_sensor=false", "--stage", "mock",
                 "--db", db, "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert code == 0
    printed = json.loads(out.strip().splitlines()[-1])
    temperature = [m for m in printed["measurements"] if m["name"] == "temperature_c"]
    assert temperature == [{"name": "temperature_c", "value": None, "unit": "degC", "low": 0.0, "high": 60.0,
                            "verdict": "NOT_MEASURED"}]
    stored = ResultsStore(db).runs()[0]["measurements"]["temperature_c"]
    assert stored["verdict"] == "NOT_MEASURED" and stored["value"] is None
    assert "temperature_c" not in summarise(ResultsStore(db).runs())["parameters"]
