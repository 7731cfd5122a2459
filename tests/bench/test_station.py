"""The production station end to end: verdicts, limits, stages, results databases, reports."""

from __future__ import annotations

import io
import json
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli import EXIT_USAGE, main
from bench.cli.station_cmds import EXIT_BOARD_FAILED
from bench.station.limits import Judgement, LimitsError, load_limits
from bench.station.outcome import EXIT_ERROR
from bench.station.results import ResultsError, ResultsStore, cpk, parse_db_url
from bench.station.stages import ManualStage, StageError
from tests.bench.cli.test_cli import _control, mock_process

# the in-process station runs: host and board on one simulated clock (conversions, settling and the mock stage's
# turns pass at once; the same boards, readings and verdicts as in real time)
SIM = "simulated_time=true"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _last_json(out: str) -> dict:
    return json.loads([line for line in out.splitlines() if line.startswith("{")][-1])


def test_typical_board_passes_writes_a_calibration_it_then_uses(tmp_path, capsys, db_url) -> None:
    nvm = tmp_path / "board.nvm"
    port = f"mock://?profile=typical&seed=3&{SIM}&nvm_file={nvm}"
    code, out, err = run(capsys, "calibrate", "--port", port, "--stage", "mock", "--db", db_url, "--out",
                         str(tmp_path / "reports"), "--json", "--station-id", "line-1", "--operator", "ana")
    assert code == 0, err
    run_data = _last_json(out)
    assert run_data["verdict"] in ("PASS", "MARGINAL") and run_data["failed_limits"] == []
    assert Path(run_data["report_html"]).read_text().count("data:image/png;base64,") == 2
    names = {m["name"] for m in run_data["measurements"]}
    assert {"offset_x_mv_per_v", "verify_max_error_deg", "hard_iron_pct", "coil_response_y_ratio"} <= names
    verify_limit = load_limits().get("verify_max_error_deg").high
    for heading in (33.0, 187.0):
        code, out, err = run(capsys, "heading", "--port", port + f"&heading_deg={heading}", "--count", "1", "--json")
        assert code == 0, err
        reading = json.loads(out)
        assert reading["calibration"] == "board"
        assert abs((reading["heading_deg"] - heading + 180) % 360 - 180) < verify_limit
    code, out, err = run(capsys, "results", "--db", db_url, "--json")
    assert code == 0, err
    results = json.loads(out)
    assert results["summary"]["runs"] == 1 and results["runs"][0]["station_id"] == "line-1"
    stored = results["runs"][0]
    assert stored["operator"] == "ana" and stored["limits_version"] == "default-1"
    assert stored["calibration"]["model"] == "REFERENCE_ANGLE" and stored["fit"]["field_strength"] > 10
    assert stored["measurement_count"] == len(stored["measurements"])


@pytest.mark.parametrize("port, failed", [
    (f"mock://?profile=typical&flip_coil=dead&{SIM}", "flip_effect_x_a_per_m"),
    (f"mock://?profile=worst&hard_iron_tol_pct=95&seed=4&{SIM}", "hard_iron_pct"),
])
def test_broken_boards_fail_and_name_the_limit(tmp_path, capsys, port: str, failed: str) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code, out, _ = run(capsys, "calibrate", "--port", port, "--stage", "mock", "--db", db, "--out", str(tmp_path))
    assert code == EXIT_BOARD_FAILED
    assert "FAIL" in out and failed in out
    runs = ResultsStore(db).runs()
    assert runs[0]["verdict"] == "FAIL" and failed in runs[0]["failed_limits"]
    assert runs[0]["calibration"] == {}  # nothing was written into a failing board


def test_grbl_turntable_and_board_in_one_simulator_process(tmp_path, capsys) -> None:
    with mock_process("--pty", "--grbl", "--grbl-speed", "3600", "--grbl-accel", "36000",
                      "mock://?profile=typical&seed=5", count=3) as lines:
        port, control = lines[0], lines[1].split(" ", 1)[1]
        grbl = lines[2]
        assert grbl.startswith("grbl: /dev/")
        db = f"sqlite:///{tmp_path / 'r.sqlite'}"
        code, out, err = run(capsys, "calibrate", "--port", port, "--stage", "grbl:" + grbl.split(" ", 1)[1], "--db",
                             db, "--out", str(tmp_path), "--json")
        assert code == 0, err
        assert _last_json(out)["verdict"] in ("PASS", "MARGINAL")
        from drivers.grbl import GrblStage
        turntable = GrblStage(grbl.split(" ", 1)[1])
        turntable.move_to(250.0)  # the turntable holds the board: it, not the control endpoint, sets the heading
        turntable.close()
        assert json.loads(_control(control, "truth")[3:])["heading_deg"] == pytest.approx(250.0)
        code, out, err = run(capsys, "heading", "--port", port, "--count", "1", "--json")
        assert code == 0, err
        reading = json.loads(out)
        assert reading["calibration"] == "board" and abs(reading["heading_deg"] - 250.0) < 0.5


def test_grbl_for_turns_a_simulator_in_another_process_and_the_station_runs_on_it(tmp_path, capsys) -> None:
    """`mock --grbl-for CONTROL` (issue 33, item 4): a simulated GRBL on a pty of its own turns the board of
    another simulator process through that one's control endpoint; the whole station runs over the two ptys."""
    from drivers.grbl import GrblStage
    fast = ("--grbl-speed", "3600", "--grbl-accel", "36000")
    with mock_process("--pty", "mock://?profile=typical&seed=5") as lines:
        port, control = lines[0], lines[1].split(" ", 1)[1]
        assert _control(control, "set heading_deg 100") == "ok"
        with mock_process("--grbl-for", control, *fast) as (grbl, turning):
            assert grbl.startswith("/dev/") and turning == f"turning: {control}"
            turntable = GrblStage(grbl)
            assert turntable.query_status().mpos_deg == pytest.approx(0.0)  # GRBL counts from where the table is
            turntable.move_to(20.0)
            turntable.close()
            assert json.loads(_control(control, "truth")[3:])["heading_deg"] == pytest.approx(120.0, abs=0.01)
        assert _control(control, "set heading_deg 0") == "ok"  # the fixture mounted at 0: GRBL's 0 is north
        with mock_process("--grbl-for", control, *fast) as (grbl, _):
            db = f"sqlite:///{tmp_path / 'r.sqlite'}"
            code, out, err = run(capsys, "calibrate", "--port", port, "--stage", "grbl:" + grbl, "--db", db,
                                 "--out", str(tmp_path), "--json")
            assert code == 0, err
            assert _last_json(out)["verdict"] in ("PASS", "MARGINAL")
            turntable = GrblStage(grbl)
            turntable.move_to(250.0)  # the simulator's own truth follows the table of the other process
            turntable.close()
            assert json.loads(_control(control, "truth")[3:])["heading_deg"] == pytest.approx(250.0, abs=0.01)
            code, out, err = run(capsys, "heading", "--port", port, "--count", "1", "--json")
            assert code == 0, err
            assert abs(json.loads(out)["heading_deg"] - 250.0) < 0.5  # the station's calibration, in the board


@pytest.mark.parametrize(("argv", "says"), [
    (["mock", "--grbl-for", "nowhere"], "expected HOST:PORT"),
    (["mock", "--grbl-for", "127.0.0.1:9", "--pty"], "drop --pty"),
])
def test_grbl_for_bad_input_is_one_line(capsys, argv: list[str], says: str) -> None:
    code, _, err = run(capsys, *argv)
    assert code == EXIT_USAGE and says in err and len(err.strip().splitlines()) == 1, err


def test_grbl_for_without_a_simulator_there_says_so(capsys) -> None:
    import socket
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    code, _, err = run(capsys, "mock", "--grbl-for", f"127.0.0.1:{free}")
    assert code != 0 and "cannot connect" in err and len(err.strip().splitlines()) == 1, err


def test_manual_stage_prompts_and_can_be_aborted() -> None:
    out = io.StringIO()
    stage = ManualStage(out, io.StringIO("\n\nq\n"))
    stage.move_to(0.0)
    stage.move_to(90.0)
    assert "turn the fixture to 90.0 deg" in out.getvalue()
    with pytest.raises(StageError, match="aborted"):
        stage.move_to(180.0)


def test_several_fixtures_at_once_one_of_them_unplugged(tmp_path, capsys) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code, out, err = run(capsys, "calibrate", "--fixture", f"mock://?profile=typical&seed=11&{SIM}=mock",
                         "--fixture", f"mock://?profile=typical&seed=12&{SIM}=mock", "--fixture", "/dev/ttyNOPE-7=mock",
                         "--db", db, "--out", str(tmp_path), "--json")
    assert code == EXIT_ERROR  # the missing fixture is a station error, the worst of the three ...
    assert "ttyNOPE-7" in err
    runs = ResultsStore(db).runs()
    assert sorted(r["board_serial"] for r in runs) == ["SIM-0000000B", "SIM-0000000C"]  # ... the others ran
    assert {r["fixture"] for r in runs} == {"1", "2"}
    assert (tmp_path / "station-summary.html").exists()


def test_station_file(tmp_path, capsys) -> None:
    station = tmp_path / "station.toml"
    db = tmp_path / "s.sqlite"
    station.write_text(f'station_id = "line-9"\ndb = "sqlite:///{db}"\n'
                       f'[[fixture]]\nport = "mock://?profile=typical&seed=21&{SIM}"\nstage = "mock"\n')
    code, out, err = run(capsys, "calibrate", "--station", str(station), "--out", str(tmp_path), "--json")
    assert code == 0, err
    assert ResultsStore(f"sqlite:///{db}").runs()[0]["station_id"] == "line-9"


def test_verify_alone_on_a_calibrated_board(tmp_path, capsys) -> None:
    port = f"mock://?profile=typical&seed=8&{SIM}&nvm_file={tmp_path / 'b.nvm'}"
    code, out, err = run(capsys, "verify", "--port", port, "--stage", "mock")
    assert code != 0 and "no calibration" in err
    code, _, err = run(capsys, "calibrate", "--port", port, "--stage", "mock", "--db",
                       f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path))
    assert code == 0, err
    code, out, _ = run(capsys, "verify", "--port", port, "--stage", "mock", "--json")
    data = json.loads(out)
    assert code == 0 and data["verdict"] in ("PASS", "MARGINAL") and len(data["points"]) == 8


def test_results_filters_and_csv_export(tmp_path, capsys) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    code, _, err = run(capsys, "calibrate", "--port", f"mock://?profile=typical&seed={{n}}&{SIM}", "--stage", "mock",
                       "--boards", "3", "--db", db, "--out", str(tmp_path))
    assert code == 0, err
    code, _, _ = run(capsys, "calibrate", "--port", f"mock://?flip_coil=dead&{SIM}", "--stage", "mock", "--db", db,
                     "--out", str(tmp_path))
    assert code == EXIT_BOARD_FAILED
    code, out, err = run(capsys, "results", "--db", db, "--verdict", "FAIL", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert len(data["runs"]) == 1 and data["summary"]["yield"] == 0.0
    csv_path = tmp_path / "runs.csv"
    code, out, err = run(capsys, "results", "--db", db, "--csv", str(csv_path), "--json")
    assert code == 0, err
    summary = json.loads(out)["summary"]
    assert summary["runs"] == 4 and summary["yield"] == pytest.approx(0.75)
    assert summary["parameters"]["offset_x_mv_per_v"]["cpk"] is not None
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 5 and "verify_max_error_deg" in lines[0]


def test_cpk() -> None:
    values = [9.0, 10.0, 11.0]
    assert cpk(values, 4.0, 16.0) == pytest.approx(2.0)  # mean 10, sigma 1: (16 - 10) / 3
    assert cpk(values, None, None) is None


@pytest.mark.parametrize("text, fragment", [
    ("", "needs a version"),
    ('version = "x"\n', r"needs a \[limits\.NAME\]"),
    ('version = "x"\n[limits.hard_iron_pct]\nunit = "A/m"\n', "needs low, high or both"),
    ('version = "x"\n[limits.hard_iron_pct]\nlow = 2\nhigh = 1\n', "low 2 is above high 1"),
    ('version = "x"\n[limits.hard_iron_pct]\nlow = "one"\n', "not a finite number"),
    ('version = "x"\n[limits.hard_iron_pct]\nlow = 1\nbogus = 2\n', "unknown key 'bogus'"),
    ('version = "x"\n[limits.hard_iron_pc]\nhigh = 60\n', "no such measurement.*did you mean 'hard_iron_pct'"),
    ('version = "x"\n[limits.a\n', "not valid TOML"),
])
def test_bad_limits_files_are_named(tmp_path, text: str, fragment: str) -> None:
    path = tmp_path / "limits.toml"
    path.write_text(text)
    with pytest.raises(LimitsError, match=fragment):
        load_limits(path)


def test_limit_verdicts() -> None:
    limit = load_limits().get("offset_x_mv_per_v")
    assert limit.judge(0.0) is Judgement.PASS
    assert limit.judge(1.4) is Judgement.MARGINAL
    assert limit.judge(1.6) is Judgement.FAIL
    assert limit.judge(float("nan")) is Judgement.FAIL


@pytest.mark.parametrize("url, fragment", [
    ("mysql://x/y", "use sqlite:///FILE"),
    ("sqlite://host/x", "sqlite:///relative"),
    ("postgresql://", "postgresql://user@host"),
])
def test_bad_database_urls(url: str, fragment: str) -> None:
    with pytest.raises(ResultsError, match=fragment):
        parse_db_url(url)


def test_station_bad_input_one_line(tmp_path, capsys) -> None:
    for argv, fragment in [
        (["calibrate", "--port", "mock://"], "--stage"),
        (["calibrate"], "needs a board"),
        (["calibrate", "--fixture", "nostage"], "PORT=STAGE"),
        (["calibrate", "--port", "mock://", "--stage", "mock", "--db", "mysql://x"], "use sqlite"),
        (["calibrate", "--port", "mock://", "--stage", "turbo"], "expected mock, manual or grbl:PORT"),
        (["calibrate", "--port", "mock://", "--stage", "mock", "--limits", str(tmp_path / "none.toml")],
         "no such file"),
        (["results", "--db", "postgresql://nobody@127.0.0.1:1/x"], "cannot connect"),
    ]:
        code, _, err = run(capsys, *argv, "--out", str(tmp_path)) if argv[0] == "calibrate" else run(capsys, *argv)
        assert code == EXIT_USAGE, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], (argv, err)


def test_schema_migrates_from_version_1(tmp_path) -> None:
    import sqlite3

    from bench.station.results import MIGRATIONS, SCHEMA_VERSION
    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    for statement in MIGRATIONS[0][2]:
        conn.execute(statement.format(serial="INTEGER"))
    conn.execute("INSERT INTO schema_version VALUES (1)")
    conn.commit()
    conn.close()
    store = ResultsStore(f"sqlite:///{path}")
    assert store.schema_version == SCHEMA_VERSION


def _kill_run(db: str, out_dir: Path, boards: int, at_event: int) -> None:
    """SIGKILL at a progress event (bench/common/progress.py's kill hook), not after a wall-clock delay: the
    moment is the same on a loaded machine."""
    import os
    env = {**os.environ, "COMPASS_KILL_AT_EVENT": str(at_event), "COMPASS_KILL_SIGNAL": "KILL"}
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "calibrate", "--port",
                           f"mock://?profile=typical&seed={{n}}&{SIM}", "--stage", "mock", "--boards", str(boards),
                           "--db", db, "--out", str(out_dir), "--json"], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL, env=env, timeout=300)
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.parametrize(("db_url", "attempts"), [
    ("sqlite", 2),
    ("postgresql", 1),  # the first kill point only (progress event 128); all four: the slow tier
    pytest.param("sqlite", 4, marks=pytest.mark.slow),
    pytest.param("postgresql", 4, marks=pytest.mark.slow),
], indirect=["db_url"])
def test_sigkill_at_random_moments_loses_no_completed_record(tmp_path, db_url, attempts: int) -> None:
    """Killed station runs (each a child process): two on SQLite and one on PostgreSQL in the default run, four on
    each in the slow tier (the same kill points: the default's are the slow tier's first)."""
    rng = random.Random(1)
    for _attempt in range(attempts):  # a board is some 55 events: past the first, before the twelfth
        _kill_run(db_url, tmp_path, 12, rng.randint(60, 400))
    store = ResultsStore(db_url)
    runs = store.runs()
    assert runs, "no board finished before the kills: the test did not exercise anything"
    for r in runs:  # every stored run is whole: all its measurements, its capture, its calibration
        if r["verdict"] == "ABORTED" and "closed as ABORTED by the next start" in r["error"]:
            continue  # a killed run's in-progress row, closed by the next start (issue 29): no figures claimed
        assert r["measurement_count"] == len(r["measurements"]) > 10
        assert r["calibration"]["model"] == "REFERENCE_ANGLE"
        rows = [line for line in store.capture_csv(r["id"]).splitlines() if not line.startswith("#")]
        assert rows[0].startswith("x,y,heading_deg")  # after its "# key: value" lines (the coil tempcos)
    cur = store.conn.cursor()
    cur.execute("SELECT verdict, measurement_count FROM runs WHERE complete <> 1")
    left = cur.fetchall()  # the last kill's run stays "in progress" until the next start closes it (issue 29)
    assert len(left) <= 1 and all(v == "IN_PROGRESS" and n == 0 for v, n in left), left
    assert all(r["stale"] for r in store.in_progress())
    cur.execute("SELECT COUNT(*) FROM measurements m WHERE NOT EXISTS (SELECT 1 FROM runs r WHERE r.id = m.run_id)")
    assert cur.fetchone()[0] == 0





def test_a_limits_files_fit_table_sets_the_stations_fit_gates(tmp_path, capsys) -> None:
    """[fit] in the station's limits file moves the fit's gates there too: a residual gate no real turn meets
    fails the board at the fit, naming the gate; a [fit] key that is no gate is refused naming it."""
    from bench.station.limits import DEFAULT_LIMITS_FILE
    path = tmp_path / "limits.toml"
    path.write_text(DEFAULT_LIMITS_FILE.read_text() + "\n[fit]\nmax_residual_rms = 1e-9\n")
    assert load_limits(path).fit.max_residual_rms == 1e-9 and load_limits().fit.max_residual_rms == 0.05
    code, out, err = run(capsys, "calibrate", "--port", f"mock://?profile=typical&seed=3&{SIM}", "--stage", "mock",
                         "--limits", str(path), "--out", str(tmp_path / "reports"), "--json",
                         "--db", f"sqlite:///{tmp_path / 'r.db'}")
    run_data = _last_json(out)
    assert run_data["verdict"] == "FAIL" and "fit refused (residual)" in run_data["error"], err
    path.write_text(DEFAULT_LIMITS_FILE.read_text() + "\n[fit]\nmax_axis_ration = 3\n")
    with pytest.raises(LimitsError, match="fit.max_axis_ration: no such gate .did you mean 'max_axis_ratio'"):
        load_limits(path)
