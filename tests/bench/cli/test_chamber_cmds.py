"""compass-bench chamber and cal coil-tempco as a user runs them: each coil's tempco measured in a chamber run and
stored in the board's calibration, held against the simulator's true coil tempcos (`mock --describe`)."""

from __future__ import annotations

import json

import pytest

from bench.cli import main

# in-process commands on simulated time (host and board on one clock): the chamber's settling at each temperature,
# the station's turns and the conversions cost no real time; the simulator process below keeps real time
SIMULATED_TIME = "simulated_time=true"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def truth(capsys, url: str) -> dict:
    code, out, err = run(capsys, "--json", "mock", "--describe", url)
    assert code == 0, err
    return json.loads(out)


def test_chamber_prints_each_coils_tempco_within_0_0002_of_the_truth(capsys) -> None:
    url = f"mock://?profile=worst&seed=28&axes=xyz&accelerometer=1&{SIMULATED_TIME}"
    code, out, err = run(capsys, "chamber", "--port", url, "--chamber", "mock", "--stage", "mock", "--json")
    assert code == 0, err
    result = json.loads(out)
    true = truth(capsys, url)
    assert result["axes"] == ["x", "y", "z"]
    for axis, found in zip(result["axes"], result["coil_tempco_pct_per_k"], strict=True):
        assert abs(true[f"coil_tempco_{axis}_pct_per_k"] - 0.01) > 9e-4  # the premise: not the note's figure
        assert found == pytest.approx(true[f"coil_tempco_{axis}_pct_per_k"], abs=2e-4), axis
    assert result["temperature_span_k"] == pytest.approx(125.0, abs=1.0)
    code, out, err = run(capsys, "chamber", "--port", url, "--chamber", "mock", "--stage", "mock")
    assert code == 0 and "store them: compass-bench cal coil-tempco --coil-tempco 0.01" in out


def test_cal_coil_tempco_stores_a_chamber_runs_tempcos_in_the_board_as_a_new_generation(tmp_path, capsys) -> None:
    nvm = tmp_path / "b.nvm"
    url = f"mock://?profile=worst&seed=4&{SIMULATED_TIME}&nvm_file={nvm}"
    code, _, err = run(capsys, "calibrate", "--port", url, "--stage", "mock", "--db", f"sqlite:///{tmp_path / 'r.db'}",
                       "--out", str(tmp_path / "reports"), "--json")
    assert code == 0, err
    code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
    before = json.loads(out)
    assert before.get("coil_tempco_x_pct_per_k") is None and before["format"] == 2  # the station made format 2
    code, out, err = run(capsys, "cal", "coil-tempco", "--port", url, "--chamber", "mock", "--stage", "mock", "--json")
    assert code == 0, err
    written = json.loads(out)
    assert written["format"] == 3 and written["source"] == "chamber"
    assert written["generation"] == before["storage"]["generation"] + 1
    code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
    stored = json.loads(out)
    true = truth(capsys, url)
    for axis in "xy":
        assert stored[f"coil_tempco_{axis}_pct_per_k"] == pytest.approx(true[f"coil_tempco_{axis}_pct_per_k"],
                                                                       abs=2e-4)
    # the calibration itself is the one the station made: only the tempcos were added
    for key in ("offset", "matrix", "rotation", "created_unix_s", "calibration_temperature_c", "measurement_mode"):
        assert stored[key] == before[key], key
    code, out, err = run(capsys, "cal", "coil-tempco", "--port", url, "--coil-tempco", "0.0095,0.0105", "--json")
    assert code == 0, err
    code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
    assert json.loads(out)["coil_tempco_x_pct_per_k"] == 0.0095 and json.loads(out)["coil_tempco_y_pct_per_k"] == 0.0105


@pytest.mark.parametrize(("argv", "says"), [
    (["cal", "coil-tempco"], "one of the two"),
    (["cal", "coil-tempco", "--coil-tempco", "0.01,0.01", "--chamber", "mock"], "one of the two"),
    (["cal", "coil-tempco", "--coil-tempco", "0.01"], "one tempco in %/K per axis (x,y)"),
    (["cal", "coil-tempco", "--coil-tempco", "0.01,inf"], "one tempco in %/K per axis (x,y)"),
    (["cal", "coil-tempco", "--coil-tempco", "0.01,0.01", "--stage", "mock"], "--stage goes with --chamber"),
    (["cal", "coil-tempco", "--chamber", "oven"], "unknown chamber; expected one of mock, mock-control:..."),
    (["cal", "show", "--coil-tempco", "0.01,0.01"], "go with cal coil-tempco"),
    (["cal", "coil-tempco", "--coil-tempco", "0.01,0.01"], "holds no calibration: calibrate it first"),
    (["chamber", "--chamber", "mock-control:nohost"], "expected mock-control:HOST:PORT"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, argv: list[str], says: str) -> None:
    code, out, err = run(capsys, *argv, "--port", "mock://?profile=typical&seed=2")
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(("url", "argv", "says"), [
    ("mock://?profile=typical&temperature_sensor=false", ["chamber", "--chamber", "mock"], "no temperature sensor"),
    ("mock://?profile=typical&temperature_sensor=false", ["cal", "coil-tempco", "--coil-tempco", "0.01,0.01"],
     "no temperature sensor"),
])
def test_a_board_without_a_temperature_sensor_is_refused_with_that_cause(capsys, url, argv, says) -> None:
    code, out, err = run(capsys, *argv, "--port", url)
    assert code == 2 and says.split()[-1] in err and "temperature sensor" in err, err
    assert len(err.strip().splitlines()) == 1


def test_an_open_loop_calibration_takes_no_coil_tempco(tmp_path, capsys) -> None:
    url = f"mock://?profile=typical&seed=5&{SIMULATED_TIME}&nvm_file={tmp_path / 'b.nvm'}"
    code, _, err = run(capsys, "calibrate", "--port", url, "--stage", "mock", "--db", f"sqlite:///{tmp_path / 'r.db'}",
                       "--out", str(tmp_path / "reports"), "--json", "--open-loop")
    assert code == 0, err
    code, out, err = run(capsys, "cal", "coil-tempco", "--port", url, "--coil-tempco", "0.01,0.01")
    assert code == 2 and "open_loop mode" in err and "feedback loop only" in err, err


def test_calibrate_with_a_chamber_run_writes_a_record_with_each_coils_tempco(tmp_path, capsys) -> None:
    """calibrate --chamber mock: the chamber run before the capture, the capture converted with its tempcos, the
    record written (format 3) holding them, within 0.0002 %/K of the simulator's true ones."""
    url = f"mock://?profile=typical&seed=3&{SIMULATED_TIME}&nvm_file={tmp_path / 'b.nvm'}"
    code, out, err = run(capsys, "calibrate", "--port", url, "--stage", "mock", "--chamber", "mock", "--db",
                         f"sqlite:///{tmp_path / 'r.db'}", "--out", str(tmp_path / "reports"), "--json")
    assert code == 0, err
    assert json.loads(out)["verdict"] == "PASS"
    code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
    stored = json.loads(out)
    true = truth(capsys, url)
    assert stored["format"] == 3 and stored["measurement_mode"] == "feedback"
    for axis in "xy":
        assert abs(true[f"coil_tempco_{axis}_pct_per_k"] - 0.01) > 4e-4  # the premise: 0.01 would be refused below
        assert stored[f"coil_tempco_{axis}_pct_per_k"] == pytest.approx(true[f"coil_tempco_{axis}_pct_per_k"],
                                                                       abs=2e-4), axis
    code, out, err = run(capsys, "calibrate", "--port", url, "--stage", "mock", "--coil-tempco", "0.0095,0.0105",
                         "--db", f"sqlite:///{tmp_path / 'r.db'}", "--out", str(tmp_path / "reports"), "--json")
    assert code == 0, err
    code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
    stored = json.loads(out)
    assert (stored["coil_tempco_x_pct_per_k"], stored["coil_tempco_y_pct_per_k"]) == (0.0095, 0.0105)


@pytest.mark.parametrize(("url", "argv", "says"), [
    ("mock://?profile=typical", ["--chamber", "mock", "--open-loop"], "drop --open-loop"),
    ("mock://?profile=typical", ["--chamber", "mock", "--coil-tempco", "0.01,0.01"], "give one"),
    ("mock://?profile=typical", ["--chamber", "oven"], "unknown chamber"),
    ("mock://?profile=typical", ["--coil-tempco", "0.01,0.01", "--boards", "2"], "one board's figures"),
    ("mock://?profile=typical", ["--coil-tempco", "0.01,0.01,0.01"], "one tempco in %/K per axis (x,y)"),
    ("mock://?profile=typical&temperature_sensor=false", ["--coil-tempco", "0.01,0.01"], "no temperature sensor"),
])
def test_calibrate_refuses_coil_tempcos_it_cannot_use(tmp_path, capsys, url: str, argv: list[str], says: str) -> None:
    code, out, err = run(capsys, "calibrate", "--port", url, "--stage", "mock", *argv, "--db",
                         f"sqlite:///{tmp_path / 'r.db'}", "--out", str(tmp_path / "reports"))
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err


def test_chamber_through_a_simulator_processs_control_endpoint(capsys) -> None:
    """--chamber mock-control:HOST:PORT: the simulator process's temperature set through its control endpoint
    (PROTOCOL.md §8), the board read over its pty; without a stage the board stays as it stands."""
    from tests.bench.cli.test_cli import mock_process
    url = "mock://?profile=worst&seed=4&heading_deg=45"
    with mock_process("--pty", url) as (port, control):
        address = control.split(" ", 1)[1]
        code, out, err = run(capsys, "chamber", "--port", port, "--chamber", f"mock-control:{address}", "--json")
        assert code == 0, err
        result = json.loads(out)
        code, answer, _ = run(capsys, "--json", "mock", "--describe", url)
    true = json.loads(answer)
    assert result["headings_deg"] == [None] and result["chamber"] == f"mock-control:{address}"
    for axis, found in zip(result["axes"], result["coil_tempco_pct_per_k"], strict=True):
        assert found == pytest.approx(true[f"coil_tempco_{axis}_pct_per_k"], abs=2e-4), axis
