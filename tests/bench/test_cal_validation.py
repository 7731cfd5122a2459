"""Calibrations validated before they reach a board, and bad stored ones read back safely (issue 16)."""

from __future__ import annotations

import json

import pytest

from bench.cli import main
from bench.cli.context import EXIT_BAD_CALIBRATION
from drivers import open_board
from firmware_protocol.calibration import CalibrationRecord
from tests.conftest import open_sim


def _good(**changes) -> dict:
    """A plausible 2-D calibration of board SIM-00000004 (hand-written: offset, a near-identity matrix)."""
    record = {"model": "ELLIPSE", "dims": 2, "offset": [3.0, -2.0], "matrix": [[1.02, 0.01], [0.01, 0.98]],
              "field_strength": 19.0, "board_serial": "SIM-00000004"}
    record.update(changes)
    return record


BAD = {
    "singular": _good(matrix=[[1.0, 2.0], [2.0, 4.0]]),
    "1e308": _good(matrix=[[1e308, 0.0], [0.0, 1e308]]),
    "3-D on a 2-axis board": _good(dims=3, offset=[3.0, -2.0, 1.0], model="ELLIPSOID",
                                   matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
    "another board's": _good(board_serial="SIM-00000003"),
    "implausible field": _good(field_strength=1e6),
    "soft iron no fit gives": _good(matrix=[[5.0, 0.0], [0.0, 1.0]]),
    # a fit of another logger's file in microtesla (24 uT = 19 A/m): its offsets are uT, the board reads
    # A/m, so each heading would be silently wrong by the factor 0.8 on the hard iron
    "in microtesla": _good(unit="uT", offset=[3.0, -2.0], field_strength=24.0),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_calibrations_are_refused_before_writing(tmp_path, capsys, name: str) -> None:
    nvm = tmp_path / "b.nvm"
    port = f"mock://?profile=typical&seed=4&nvm_file={nvm}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(BAD[name]))
    code = main(["cal", "write", str(path), "--port", port])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    with open_board(port) as board:
        assert board.cal_read() is None  # nothing reached the board


def test_force_writes_another_boards_calibration_marked_forced(tmp_path, capsys) -> None:
    port = f"mock://?profile=typical&seed=4&nvm_file={tmp_path / 'b.nvm'}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(BAD["another board's"]))
    assert main(["cal", "write", str(path), "--port", port, "--force"]) == 0
    with open_board(port) as board:
        stored = board.cal_read()
    assert stored is not None and CalibrationRecord.unpack(stored[1]).forced
    capsys.readouterr()
    assert main(["heading", "--port", port, "--count", "1", "--json", "--open-loop"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["calibration"] == "board" and "warning" in err and "SIM-00000003" in err


def test_a_good_calibration_is_written(tmp_path, capsys) -> None:
    port = f"mock://?profile=typical&seed=4&nvm_file={tmp_path / 'b.nvm'}"
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_good()))
    assert main(["cal", "write", str(path), "--port", port]) == 0


@pytest.mark.parametrize("matrix", [[[1.0, 2.0], [2.0, 4.0]], [[1e300, 0.0], [0.0, 1.0]]])
def test_a_structurally_bad_stored_record_gives_one_line_and_its_exit_code(tmp_path, capsys, matrix) -> None:
    """Written past the checks (another tool, an old version), read back: never exit 70, never +nan."""
    board, sim = open_sim("mock://?profile=typical&seed=4")
    record = CalibrationRecord.from_json_dict(_good())
    raw = record.pack()
    # the matrix entries are packed as float64 after the header; rebuild the record with a bad matrix
    import dataclasses
    bad = dataclasses.replace(record)
    object.__setattr__(bad, "matrix", ((matrix[0][0], matrix[0][1], 0.0), (matrix[1][0], matrix[1][1], 0.0),
                                       (0.0, 0.0, 1.0)))
    board.cal_write(bad.pack(), bad.format)
    assert raw != bad.pack()
    from bench.cli.context import StoredCalibrationError, board_record
    with pytest.raises(StoredCalibrationError, match="cannot be used") as info:
        board_record(board)
    assert info.value.exit_code == EXIT_BAD_CALIBRATION == 8


def test_heading_refuses_a_calibration_file_in_another_unit_than_the_boards(tmp_path, capsys) -> None:
    path = tmp_path / "gauss.json"
    path.write_text(json.dumps(_good(unit="G", offset=[0.03, -0.02], field_strength=0.36, board_serial="")))
    code = main(["heading", "--port", "mock://?profile=typical&seed=4", "--cal", str(path), "--count", "1"])
    out, err = capsys.readouterr()
    assert code == 2 and not out and len(err.strip().splitlines()) == 1, (out, err)
    assert "in G, but the board's readings are in A/m" in err, err
