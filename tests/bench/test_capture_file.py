"""Capture files as real loggers write them (issue 31, item 5): separators, preamble, column names, units, an
accelerometer. Each file here is written from a real capture's numbers in another dress, and must give the
same rows (and, through `fit`, the same calibration) as the plain file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench.procedures.capture_file import CaptureFileError, ReadOptions, parse_accel_frame, parse_csv
from tests.conftest import run_cli as run

DATASETS = Path(__file__).resolve().parents[1] / "data" / "third_party"
PX4 = np.loadtxt(DATASETS / "px4_mag_gauss.csv", delimiter=",", skiprows=1)


def _text(header: str, sep: str, rows: np.ndarray = PX4, head: str = "") -> str:
    return head + header + "\n" + "".join(sep.join(repr(float(x)) for x in r) + "\n" for r in rows)


@pytest.mark.parametrize("sep", [",", "\t", ";", "  ", " "])
def test_every_separator_gives_the_same_rows(sep: str) -> None:
    capture = parse_csv(_text(sep.join(["x", "y", "z"]) if sep.strip() else "x y z", sep))
    assert np.array_equal(capture.field_array(), PX4)


@pytest.mark.parametrize("names", ["mx,my,mz", "mag_x,mag_y,mag_z", "magX,magY,magZ", "Bx,By,Bz", "MX,MY,MZ",
                                   "field_x,field_y,field_z"])
def test_the_names_loggers_use_are_the_field(names: str) -> None:
    capture = parse_csv(_text(names, ","))
    assert np.array_equal(capture.field_array(), PX4) and capture.field_columns == tuple(names.split(","))


def test_preamble_lines_and_a_byte_order_mark_are_skipped_and_the_preamble_reported() -> None:
    capture = parse_csv("\ufeff" + _text("mx,my,mz", ",", head="Fs,50.00\nInitialization time,60\n"))
    assert np.array_equal(capture.field_array(), PX4)
    assert capture.preamble == ((1, "Fs,50.00"), (2, "Initialization time,60"))
    assert capture.lines[0] == 4


def test_columns_name_what_the_reader_does_not_know() -> None:
    text = _text("sensor_a,sensor_b,sensor_c", ",")
    with pytest.raises(CaptureFileError, match="needs columns x and y.*--columns"):
        parse_csv(text)
    capture = parse_csv(text, options=ReadOptions(("sensor_a", "sensor_b", "sensor_c")))
    assert np.array_equal(capture.field_array(), PX4)
    with pytest.raises(CaptureFileError, match="--columns names 'sensor_d'"):
        parse_csv(text, options=ReadOptions(("sensor_a", "sensor_b", "sensor_d")))


def test_two_columns_for_one_axis_are_refused_naming_both() -> None:
    rows = np.column_stack([PX4, PX4])
    with pytest.raises(CaptureFileError, match="'x' and 'mx' are both the field's x: name the ones to use"):
        parse_csv(_text("x,y,z,mx,my,mz", ",", rows))


@pytest.mark.parametrize("head, header, unit", [
    ("# unit: G\n", "x,y,z", "G"),
    ("", "mx_G,my_G,mz_G", "G"),
    ("", "mag_x (uT),mag_y (uT),mag_z (uT)", "uT"),
    ("# unit: G\n# unit: G\n", "mx_gauss,my_gauss,mz_gauss", "G"),
])
def test_the_unit_is_stated_by_a_unit_line_or_a_column_suffix(head: str, header: str, unit: str) -> None:
    assert parse_csv(_text(header, ",", head=head)).unit == unit


# PX4's capture is in gauss; in air 1 G = 100 uT = 1e5 nT = 0.1 mT = 1e-4 T = 1000 mG = 1 Oe = 1000 / (4 pi) A/m
GAUSS_IN = {"nT": 1e5, "uT": 100.0, "mT": 0.1, "T": 1e-4, "G": 1.0, "mG": 1000.0, "Oe": 1.0,
            "A/m": 1000 / (4 * np.pi), "kA/m": 1 / (4 * np.pi)}


@pytest.mark.parametrize("suffix, unit", [("nT", "nT"), ("uT", "uT"), ("mT", "mT"), ("T", "T"), ("G", "G"),
                                          ("mG", "mG"), ("Oe", "Oe"), ("A_per_m", "A/m"), ("A/m", "A/m"),
                                          ("kA_per_m", "kA/m")])
def test_each_field_unit_suffix_is_the_files_unit_and_the_fit_is_in_it(tmp_path, capsys, suffix: str,
                                                                        unit: str) -> None:
    """mx_<unit> on PX4's readings converted to that unit: read as that unit, and the fitted field strength is
    the gauss file's times the unit's definition."""
    path = tmp_path / "g.csv"
    path.write_text(_text("x,y,z", ",", head="# unit: G\n"))
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    gauss = json.loads(out)["field_strength"]
    path.write_text(_text(",".join(f"{a}_{suffix}" for a in ("mx", "my", "mag_z")), ",", PX4 * GAUSS_IN[unit]))
    assert parse_csv(path.read_text()).unit == unit
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["unit"] == unit and record["field_strength"] == pytest.approx(gauss * GAUSS_IN[unit], rel=1e-9)


def test_a_field_column_with_a_unit_suffix_it_does_not_know_is_named() -> None:
    with pytest.raises(CaptureFileError, match="mx_furlong names the field's x with the unit 'furlong', which this "
                                               "tool does not read: use one of uT, nT, mT, T, G"):
        parse_csv(_text("mx_furlong,my_furlong,mz_furlong", ","))


@pytest.mark.parametrize("head, header, fragment", [
    ("# unit: G\n# unit: uT\n", "x,y,z", "two field units, G ('# unit: G' on line 1) and uT"),
    ("# unit: G\n", "mx_uT,my_uT,mz_uT", "two field units"),
    ("", "mx_uT,my_uT,mz_G", "different units"),
])
def test_conflicting_units_are_refused(head: str, header: str, fragment: str) -> None:
    with pytest.raises(CaptureFileError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        parse_csv(_text(header, ",", head=head))


def test_a_unit_option_against_the_files_unit_is_refused(tmp_path, capsys) -> None:
    path = tmp_path / "g.csv"
    path.write_text(_text("mx_G,my_G,mz_G", ","))
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0 and json.loads(out)["unit"] == "G", err
    code, _, err = run(capsys, "fit", str(path), "--unit", "uT")
    assert code == 2 and "--unit uT, but the file states G (column mx_G)" in err and len(err.splitlines()) == 1


def test_an_accelerometer_frame_maps_the_files_axes() -> None:
    accel = np.tile([0.1, -0.2, 0.97], (len(PX4), 1))
    text = _text("ax,ay,az,mx,my,mz", ",", np.column_stack([accel, PX4]))
    plain = parse_csv(text)
    assert np.array_equal(plain.accel_array(), accel) and plain.accel_columns == ("ax", "ay", "az")
    mapped = parse_csv(text, options=ReadOptions(accel_frame=parse_accel_frame("x,-y,-z")))
    assert np.array_equal(mapped.accel_array(), accel * [1, -1, -1])
    swapped = parse_csv(text, options=ReadOptions(accel_frame=parse_accel_frame("y,x,-z")))
    assert np.array_equal(swapped.accel_array(), np.column_stack([accel[:, 1], accel[:, 0], -accel[:, 2]]))
    for bad in ("x,y", "x,x,z", "x,y,w"):
        with pytest.raises(ValueError, match="--accel-frame"):
            parse_accel_frame(bad)


def test_a_time_column_is_read_in_seconds() -> None:
    t = np.arange(len(PX4)) * 20.0  # ms
    capture = parse_csv(_text("time_ms,mx,my,mz", ",", np.column_stack([t, PX4])))
    assert np.allclose(capture.time_s, t / 1000.0)


def test_a_decimal_comma_in_a_semicolon_file() -> None:
    text = "x;y;z\n" + "".join(";".join(f"{x:.6f}".replace(".", ",") for x in r) + "\n" for r in PX4)
    assert np.allclose(parse_csv(text).field_array(), PX4, atol=1e-6)


def test_the_documented_12000_row_fit_uses_gravity_with_no_conversion(capsys) -> None:
    """CK-Explorer's log as published (ax,ay,az,mx,my,mz): the gravity-aligned model, its frame stated, and the
    same calibration as the file converted by hand to x,y,z,pitch_deg,roll_deg (as docs/accuracy.md did)."""
    code, out, err = run(capsys, "fit", str(DATASETS / "ck_acc_mag_log.csv"), "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["model"] == "ELLIPSOID_ALIGNED"
    assert "accelerometer columns ax,ay,az" in record["report"]["gravity"]
    assert "(0, 0, -1) g" in record["report"]["accelerometer_frame"]
    raw = np.loadtxt(DATASETS / "ck_acc_mag_log.csv", delimiter=",", skiprows=1)
    from bench.algorithms.fit import align_to_gravity, fit_ellipsoid
    by_hand = align_to_gravity(fit_ellipsoid(raw[:, 3:]), raw[:, 3:], raw[:, :3])
    assert np.allclose(record["offset"], by_hand.offset, atol=1e-9)
    assert np.allclose(record["rotation"], by_hand.rotation, atol=1e-6)
    code, out, err = run(capsys, "fit", str(DATASETS / "ck_acc_mag_log.csv"))
    assert code == 0 and "gravity from the accelerometer columns ax,ay,az" in out and "--accel-frame" in out


def test_a_drift_with_a_time_column_is_said_per_minute(tmp_path, capsys) -> None:
    """PX4's tumble at 10 rows a second (a time column) with a walk of 10 % of the field along x added: fit
    says it fitted the drift and gives the rate per minute; --no-fit-drift refuses it as drift with that rate."""
    t = np.arange(len(PX4)) * 0.1
    field = 0.36  # the PX4 tumble's field strength, about (README of the data)
    walk = np.outer(t / t[-1] - 0.5, [0.10 * field, 0.0, 0.0])
    path = tmp_path / "timed.csv"
    path.write_text(_text("time_s,mx,my,mz", ",", np.column_stack([t, PX4 + walk])))
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    drift = json.loads(out)["report"]["drift"]
    assert drift["fitted"] and drift["rate_per"] == "minute" and drift["span_unit"] == "s"
    assert drift["span"] == pytest.approx(t[-1])
    code, _, err = run(capsys, "fit", str(path), "--no-fit-drift")
    assert code == 2 and "fit refused (drift)" in err and "per minute" in err and "--max-drift" in err


def test_a_file_that_states_no_unit_is_said_to_state_none(tmp_path, capsys) -> None:
    """Its numbers are shown as counts (what a raw logger writes), and the output says that no unit was stated,
    rather than letting "counts" pass for a unit the file declared; a stated one is not flagged."""
    from bench.cli import main
    turn = [math.radians(a) for a in range(0, 360, 5)]
    header_only = "x,y\n" + "".join(f"{30 * math.cos(a) + 4:.4f},{30 * math.sin(a) - 2:.4f}\n" for a in turn)
    bare, stated = tmp_path / "bare.csv", tmp_path / "stated.csv"
    bare.write_text(header_only)
    stated.write_text("# unit: uT\n" + header_only)
    assert main(["fit", str(bare)]) == 0
    out = capsys.readouterr().out
    assert "counts" in out and "the file states none" in out and "give --unit" in out, out
    assert main(["fit", str(bare), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["report"]["unit_stated"] is False
    assert main(["fit", str(stated)]) == 0
    out = capsys.readouterr().out
    assert "uT" in out and "states none" not in out, out
