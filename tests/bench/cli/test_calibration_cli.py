"""The calibration record, and capture -> fit -> store -> heading through the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.cli import EXIT_USAGE, main
from firmware_protocol.calibration import RECORD_SIZE, CalibrationRecord, CalibrationRecordError
from mocks import simulation_for_url


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


RECORD = CalibrationRecord(model="ELLIPSOID_ALIGNED", dims=3, offset=(1.5, -2.25, 0.125),
                           matrix=((1.01, 0.02, -0.003), (0.02, 0.97, 0.01), (-0.003, 0.01, 1.02)),
                           rotation=((0.9998, -0.02, 0.0), (0.02, 0.9998, 0.0), (0.0, 0.0, 1.0)),
                           heading_offset_deg=0.75, declination_deg=4.34, field_strength=47.9, residual_rms=0.0012,
                           coverage=0.94, n_points=160, created_unix_s=1797350400.123456, unit="A/m",
                           created_by="compass-bench test", board_serial="SIM-00000007")


def test_record_is_lossless_between_bytes_and_json() -> None:
    data = RECORD.pack()
    assert len(data) == RECORD_SIZE
    assert CalibrationRecord.unpack(data) == RECORD
    assert CalibrationRecord.from_json_dict(json.loads(json.dumps(RECORD.to_json_dict()))) == RECORD
    none = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)))
    assert CalibrationRecord.unpack(none.pack()).declination_deg is None


@pytest.mark.parametrize("change, fragment", [
    ({"model": "MAGIC"}, "model"),
    ({"dims": 4}, "dims"),
    ({"offset": [1, "a", 3]}, "offset"),
    ({"matrix": [[1, 0], [0]]}, "matrix"),
    ({"declination_deg": 200}, "declination"),
    ({"unit": "furlongs/s"}, "unit"),
    ({"surprise": 1}, "unknown key"),
    ({"format": 9}, "format"),
    ({"n_points": 1.5}, "n_points"),
])
def test_malformed_calibrations_are_named(change: dict, fragment: str) -> None:
    data = RECORD.to_json_dict()
    data.update(change)
    with pytest.raises(CalibrationRecordError, match=fragment):
        CalibrationRecord.from_json_dict(data)


def test_truncated_record_bytes_are_refused() -> None:
    with pytest.raises(CalibrationRecordError, match="bytes"):
        CalibrationRecord.unpack(RECORD.pack()[:-1])


def test_capture_fit_store_and_use(tmp_path, capsys) -> None:
    nvm = tmp_path / "board.nvm"
    port = f"mock://?profile=typical&seed=12&nvm_file={nvm}"
    csv_path, cal_path = tmp_path / "cap.csv", tmp_path / "cal.json"
    code, out, err = run(capsys, "capture", "--port", port, "--stage", "mock", "--csv", str(csv_path), "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["rows"] == 36 and summary["fit_model"] == "REFERENCE_ANGLE"
    assert (tmp_path / "cap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, err = run(capsys, "fit", str(csv_path), "--json", "--out", str(cal_path))
    assert code == 0, err
    record = json.loads(out)
    assert record["model"] == "REFERENCE_ANGLE" and record["report"]["gates"]
    code, _, err = run(capsys, "cal", "write", str(cal_path), "--port", port)
    assert code == 0, err
    code, out, err = run(capsys, "cal", "show", "--port", port, "--json")
    assert code == 0, err
    assert json.loads(out)["model"] == "REFERENCE_ANGLE"

    truth = simulation_for_url(port.split("&nvm_file")[0])
    for heading in (17.0, 161.0, 289.0):
        sim_port = port + f"&heading_deg={heading}"
        code, out, err = run(capsys, "heading", "--port", sim_port, "--count", "2", "--json")
        assert code == 0, err
        for line in out.splitlines():
            reading = json.loads(line)
            assert reading["calibration"] == "board"
            assert abs((reading["heading_deg"] - heading + 180) % 360 - 180) < 0.1
        code, out, err = run(capsys, "heading", "--port", sim_port, "--count", "1", "--json", "--raw")
        assert code == 0, err
        raw = json.loads(out)
        assert raw["calibration"] == "none"
    assert np.linalg.norm(truth.params.hard_iron_a_per_m) > 0.5  # a board that needed it

    code, out, err = run(capsys, "heading", "--port", port, "--count", "1", "--json", "--cal", str(cal_path))
    assert code == 0, err
    assert json.loads(out)["calibration"] == f"file {cal_path}"
    code, _, err = run(capsys, "cal", "erase", "--port", port)
    assert code == 0, err
    code, out, err = run(capsys, "cal", "show", "--port", port, "--json")
    assert code == 0, err
    assert json.loads(out)["calibration"] is None


def test_apply_adds_true_heading_with_a_declination(tmp_path, capsys) -> None:
    csv_path = tmp_path / "c.csv"
    psi = np.arange(0, 360, 10.0)
    rows = ["x,y,heading_deg"] + [f"{20 * math.cos(math.radians(p)) + 3},{-20 * math.sin(math.radians(p)) - 1},{p}"
                                  for p in psi]
    csv_path.write_text("\n".join(rows) + "\n")
    cal = tmp_path / "cal.json"
    code, _, err = run(capsys, "fit", str(csv_path), "--out", str(cal), "--json")
    assert code == 0, err
    code, out, err = run(capsys, "apply", str(csv_path), "--cal", str(cal), "--declination", "4.5", "--json")
    assert code == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 36
    for p, row in zip(psi, lines):
        assert abs((row["heading_deg"] - p + 180) % 360 - 180) < 1e-6
        assert row["true_heading_deg"] == pytest.approx((p + 4.5) % 360, abs=1e-6)
    code, out, err = run(capsys, "apply", str(csv_path), "--cal", str(cal), "--lat", "53.55", "--lon", "10",
                         "--date", "2026-12-14", "--json")
    assert code == 0, err
    first = json.loads(out.splitlines()[0])
    assert first["true_heading_deg"] == pytest.approx(4.34, abs=0.05)


def test_a_level_capture_of_a_three_axis_board_is_fitted_in_x_and_y(tmp_path, capsys) -> None:
    """A turntable turn of an xyz board (level: no tumble) is a 2-D fit of x and y; the summary and its
    diagram are made from those (it was an internal error: the 3-column readings against a 2-D offset).
    The fitted field is the simulated earth's horizontal one (its own field and dip), within 5 %."""
    port = f"mock://?profile=typical&seed=12&axes=xyz&accelerometer=1&nvm_file={tmp_path / 'board.nvm'}"
    env = simulation_for_url(port).env
    horizontal = env.earth_field_a_per_m * math.cos(math.radians(env.inclination_deg))
    code, out, err = run(capsys, "capture", "--port", port, "--stage", "mock", "--csv", str(tmp_path / "c.csv"),
                         "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["rows"] == 36 and summary["fit_model"] == "REFERENCE_ANGLE"
    assert summary["field_strength"] == pytest.approx(horizontal, rel=0.05)
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_fitted_record_names_the_board_its_capture_came_from(tmp_path, capsys) -> None:
    """fit keeps the capture's board (its coils' tempcos and hard iron are that board's): the record names
    the simulator's serial number, and cal write onto another simulated board is refused naming both."""
    port = f"mock://?profile=typical&seed=12&nvm_file={tmp_path / 'a.nvm'}"
    other = f"mock://?profile=typical&seed=13&nvm_file={tmp_path / 'b.nvm'}"
    serials = [simulation_for_url(p).params.serial_number for p in (port, other)]
    csv_path, cal_path = tmp_path / "cap.csv", tmp_path / "cal.json"
    code, out, err = run(capsys, "capture", "--port", port, "--stage", "mock", "--csv", str(csv_path), "--json")
    assert code == 0, err
    code, out, err = run(capsys, "fit", str(csv_path), "--json", "--out", str(cal_path))
    assert code == 0 and json.loads(out)["board_serial"] == serials[0], err
    code, out, err = run(capsys, "cal", "write", str(cal_path), "--port", other)
    assert code == EXIT_USAGE and f"made for board {serials[0]}, not {serials[1]}" in err
    assert len(err.strip().splitlines()) == 1
    code, out, err = run(capsys, "cal", "write", str(cal_path), "--port", port)
    assert code == 0, err


def test_fit_on_a_real_capture_from_the_command_line(capsys) -> None:
    from tests.bench.test_fit import _datasets_dir
    path = _datasets_dir() / "bazhin_mag_counts.csv"
    code, out, err = run(capsys, "fit", str(path), "--unit", "counts", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["model"] == "ELLIPSOID" and record["unit"] == "counts"
    code, _, err = run(capsys, "fit", str(path), "--expected-field", "1000", "--json")
    assert code == EXIT_USAGE and "field strength deviation" in err


@pytest.mark.parametrize("content, fragment", [
    ("", "empty file"),
    ("a,b\n1,2\n", "needs columns x and y"),
    ("x,y\n1,2\n3\n", "line 3: 1 fields"),
    ("x,y\n1,abc\n", "line 2: y='abc' is not a number"),
    ("x,y\n1,nan\n", "not finite"),
    ("x,y\n", "no readings"),
    ("x,y,pitch_deg\n1,2,3\n", "pitch_deg and roll_deg come together"),
    ("x,y,flagged\n1,2,maybe\n", "flagged='maybe'"),
    ("x,y\n" + "\n".join(f"{math.cos(a)},{math.sin(a)}" for a in np.linspace(0, 1, 40)) + "\n", "coverage"),
])
def test_bad_capture_files_get_one_line(tmp_path, capsys, content: str, fragment: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    code, _, err = run(capsys, "fit", str(path))
    assert code == EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], err


@pytest.mark.parametrize("argv, fragment", [
    (["fit", "/nonexistent/cap.csv"], "no such file"),
    (["heading", "--port", "mock://", "--cal", "/nonexistent.json"], "no such file"),
    (["cal", "write", "--port", "mock://"], "needs the calibration file"),
    (["budget"], "at least one error source"),
    (["budget", "--tilt-deg", "5"], "--tilt-deg needs --inclination-deg too"),
    (["budget", "--inclination-deg", "67"], "--inclination-deg needs --tilt-deg too"),
    (["budget", "--adc-bits", "12"], "--adc-bits needs --signal-fs-pct too"),
    (["budget", "--signal-fs-pct", "150", "--adc-bits", "12"], "--signal-fs-pct 150"),
    (["declination", "--lat", "95", "--lon", "0"], "latitude"),
    (["declination", "--lat", "10", "--lon", "0", "--date", "2040-01-01"], "life span"),
    (["capture", "--port", "mock://", "--csv", "/tmp/x.csv"], "--stage"),
    (["capture", "--port", "/dev/null", "--stage", "mock", "--csv", "/nonexistent-dir/x.csv"], "does not exist"),
])
def test_calibration_commands_bad_input(capsys, argv: list[str], fragment: str) -> None:
    code, _, err = run(capsys, *argv)
    assert code == EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], err


def test_bad_calibration_file_for_heading(tmp_path, capsys) -> None:
    path = tmp_path / "cal.json"
    path.write_text("{not json")
    code, _, err = run(capsys, "heading", "--port", "mock://", "--cal", str(path), "--count", "1")
    assert code == EXIT_USAGE and "not JSON" in err
    path.write_text(json.dumps({"model": "ELLIPSE"}))
    code, _, err = run(capsys, "heading", "--port", "mock://", "--cal", str(path), "--count", "1")
    assert code == EXIT_USAGE and "lacks 'dims'" in err


def test_budget_and_declination_json(capsys) -> None:
    code, out, err = run(capsys, "budget", "--offset-pct", "1", "--ds-pct", "10", "--beta-deg", "1", "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["terms"]["sensitivity"] == pytest.approx(2.73, abs=0.005)
    code, out, err = run(capsys, "declination", "--lat", "-80", "--lon", "240", "--date", "2027.5", "--alt-km",
                         "100", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["declination_deg"] == pytest.approx(67.93, abs=0.01)
    assert {"inclination_deg", "total_intensity_nt", "horizontal_intensity_nt"} <= data.keys()


# --- record format 3: each compensation coil's own field-factor tempco ---------------------------------

def _circle_fit():
    from bench.algorithms.fit import fit_ellipse
    psi = np.radians(np.arange(0.0, 360.0, 10.0))
    return fit_ellipse(np.column_stack([6.0 + 18.8 * np.cos(psi), -3.5 - 18.8 * np.sin(psi)]))


def test_record_from_fit_holds_the_measured_coil_tempcos_in_format_3() -> None:
    import struct

    from bench.records.calibration import record_from_fit
    fit = _circle_fit()
    record = record_from_fit(fit, measurement_mode="feedback", coil_tempco_pct_per_k={"x": 0.0102, "y": 0.0098},
                             now=0.0)
    data = record.pack()
    assert record.format == 3 and len(data) == 388  # PROTOCOL.md 5.1: x at 364, y at 372, z at 380 (NaN: null)
    assert struct.unpack_from("<H", data, 0) == (3,)
    x, y, z = struct.unpack_from("<ddd", data, 364)
    assert (x, y) == (0.0102, 0.0098) and math.isnan(z)
    assert record.measured_coil_tempcos() == {"x": 0.0102, "y": 0.0098}
    for none in (None, {}):
        plain = record_from_fit(fit, measurement_mode="feedback", coil_tempco_pct_per_k=none, now=0.0)
        assert plain.format == 2 and plain.pack() == b"\x02\x00" + data[2:364]  # format 2, byte for byte
    with pytest.raises(CalibrationRecordError, match="open_loop record"):
        record_from_fit(fit, coil_tempco_pct_per_k={"x": 0.01})  # open loop: the coils play no part
    with pytest.raises(CalibrationRecordError, match="axis 'q'"):
        record_from_fit(fit, measurement_mode="feedback", coil_tempco_pct_per_k={"q": 0.01})


def _tempco_record(serial: str) -> dict:
    """A plausible 2-D feedback calibration of that board with measured coil tempcos (hand-written)."""
    return {"model": "ELLIPSE", "dims": 2, "offset": [3.0, -2.0], "matrix": [[1.02, 0.01], [0.01, 0.98]],
            "field_strength": 19.0, "board_serial": serial, "measurement_mode": "feedback",
            "calibration_temperature_c": 25.0, "coil_tempco_x_pct_per_k": 0.0104, "coil_tempco_y_pct_per_k": 0.0096}


def test_a_board_slot_holding_format_3_is_written_and_read_through_the_cli(tmp_path, capsys) -> None:
    from drivers import open_board
    nvm = tmp_path / "board.nvm"
    port = f"mock://?profile=typical&seed=4&nvm_file={nvm}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_tempco_record("SIM-00000004")))
    code, _, err = run(capsys, "cal", "write", str(path), "--port", port)
    assert code == 0, err
    with open_board(port) as board:
        stored = board.cal_read()
    assert stored is not None and stored[0] == 3 and len(stored[1]) == 388  # the slot header says format 3
    code, out, err = run(capsys, "cal", "show", "--port", port, "--json")
    assert code == 0, err
    shown = json.loads(out)
    assert shown["format"] == 3 and shown["coil_tempco_x_pct_per_k"] == 0.0104
    assert shown["coil_tempco_y_pct_per_k"] == 0.0096 and shown["coil_tempco_z_pct_per_k"] is None


def test_a_slot_whose_format_disagrees_with_its_record_is_refused_in_one_line(tmp_path, capsys) -> None:
    from drivers import open_board
    nvm = tmp_path / "board.nvm"
    port = f"mock://?profile=typical&seed=4&nvm_file={nvm}"
    record = CalibrationRecord.from_json_dict(_tempco_record("SIM-00000004"))
    with open_board(port) as board:
        board.cal_write(record.pack(), 2)  # a writer that labels a format 3 record as format 2
    code, out, err = run(capsys, "cal", "show", "--port", port, "--json")
    assert code != 0 and len(err.strip().splitlines()) == 1, err
    assert "slot says record format 2 but the record says 3" in err


def test_a_forced_format_3_record_keeps_its_coil_tempcos(tmp_path, capsys) -> None:
    from drivers import open_board
    port = f"mock://?profile=typical&seed=4&nvm_file={tmp_path / 'board.nvm'}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_tempco_record("SIM-00000003")))  # another board's: written only with --force
    code, _, err = run(capsys, "cal", "write", str(path), "--port", port, "--force")
    assert code == 0, err
    with open_board(port) as board:
        stored = board.cal_read()
    assert stored is not None and stored[0] == 3
    record = CalibrationRecord.unpack(stored[1])
    assert record.forced and record.measured_coil_tempcos() == {"x": 0.0104, "y": 0.0096}


def test_cal_show_names_the_coil_tempcos_for_people(tmp_path, capsys) -> None:
    port = f"mock://?profile=typical&seed=4&nvm_file={tmp_path / 'board.nvm'}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_tempco_record("SIM-00000004")))
    assert run(capsys, "cal", "write", str(path), "--port", port)[0] == 0
    code, out, err = run(capsys, "cal", "show", "--port", port)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == ("coil tempcos (measured, record format 3): x +0.01040 %/K, "
                                            "y +0.00960 %/K")
    plain = dict(_tempco_record("SIM-00000004"), coil_tempco_x_pct_per_k=None, coil_tempco_y_pct_per_k=None)
    path.write_text(json.dumps(plain))
    assert run(capsys, "cal", "write", str(path), "--port", port)[0] == 0
    code, out, err = run(capsys, "cal", "show", "--port", port)
    assert out.strip().splitlines()[-1] == "coil tempcos: not measured, the note's 0.01 %/K per coil (record format 2)"
    half = dict(_tempco_record("SIM-00000004"), coil_tempco_y_pct_per_k=None)
    path.write_text(json.dumps(half))
    assert run(capsys, "cal", "write", str(path), "--port", port)[0] == 0
    code, out, err = run(capsys, "cal", "show", "--port", port)
    assert out.strip().splitlines()[-1] == ("coil tempcos (measured, record format 3): x +0.01040 %/K; "
                                            "y not measured: the note's 0.01 %/K")
    from bench.records.calibration import coil_tempco_text
    assert coil_tempco_text(RECORD) == ""  # open loop: the coils play no part, nothing to say


def test_the_host_heading_of_each_stored_record_in_the_vectors_is_the_vectors_heading() -> None:
    """vectors/heading.json (PROTOCOL.md §9) holds records as a board stores them and readings in milli-A/m:
    the host reads each record back and gives the committed headings (the C fixed-point code is held to the
    same file within 0.05 deg; rounding the readings to 1 milli-A/m moves a heading by far less)."""
    from pathlib import Path

    import firmware_protocol
    from bench.records.calibration import calibrated_heading_deg
    cases = json.loads((Path(firmware_protocol.__file__).with_name("vectors") / "heading.json").read_text())
    assert len(cases) >= 4
    for case in cases:
        record = CalibrationRecord.unpack(bytes.fromhex(case["record"]))
        assert record.measurement_mode == "open_loop"  # what a board's own heading can use (PROTOCOL.md 5.1)
        got = calibrated_heading_deg(record, np.array(case["readings_milli"]) / 1000.0)
        diff = (got - np.array(case["heading_deg"]) + 180.0) % 360.0 - 180.0
        assert np.max(np.abs(diff)) < 0.01, case["name"]


def test_a_format_3_record_larger_than_a_boards_slot_is_refused_and_the_old_one_kept(tmp_path, capsys) -> None:
    """PROTOCOL.md 5.1: a format 3 record needs a cal_capacity of 388; a board with less keeps what it had."""
    from drivers import open_board
    port = f"mock://?profile=typical&seed=4&cal_capacity=380&nvm_file={tmp_path / 'board.nvm'}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(dict(_tempco_record("SIM-00000004"), coil_tempco_x_pct_per_k=None,
                                    coil_tempco_y_pct_per_k=None)))  # format 2, 364 bytes: fits
    assert run(capsys, "cal", "write", str(path), "--port", port)[0] == 0
    with open_board(port) as board:
        before = board.cal_read()
    path.write_text(json.dumps(_tempco_record("SIM-00000004")))  # format 3, 388 bytes
    code, _, err = run(capsys, "cal", "write", str(path), "--port", port)
    assert code != 0 and len(err.strip().splitlines()) == 1 and "388 bytes" in err and "380" in err, err
    with open_board(port) as board:
        assert board.cal_read() == before and before is not None and before[0] == 2


def test_capture_interrupted_while_drawing_says_the_readings_are_kept(tmp_path, capsys, monkeypatch) -> None:
    """Ctrl-C after the turn, while the Lissajous diagram is drawn (matplotlib takes seconds to load): the CSV
    holds the whole turn and the message says so, and how to draw the diagram (it said only 'interrupted')."""
    import bench.cli.cal_cmds as cal_cmds

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cal_cmds, "_capture_report", interrupted)
    csv_path = tmp_path / "cap.csv"
    code, out, err = run(capsys, "capture", "--port", f"mock://?seed=4&nvm_file={tmp_path / 'b.nvm'}",
                         "--stage", "mock", "--csv", str(csv_path))
    assert code == 130
    rows = [line for line in csv_path.read_text().splitlines() if line and not line.startswith("#")][1:]
    assert len(rows) == 36  # the mock stage's default turn: 36 steps of 10 deg
    assert f"the capture's 36 readings are in {csv_path}" in err and f"--png {tmp_path / 'cap.png'}" in err
    assert not (tmp_path / "cap.png").exists()
