"""`fit` and `apply` on the captures users make: what was kept out, why a fit was refused, which unit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.cli import EXIT_USAGE, main
from tests.bench.test_fit import DATASETS


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _px4() -> np.ndarray:
    return np.loadtxt(DATASETS / "px4_mag_gauss.csv", delimiter=",", skiprows=1)


def _write(path, m: np.ndarray, meta: str = "") -> None:
    rows = [",".join(repr(float(x)) for x in r) for r in m]
    path.write_text(meta + "x,y,z\n" + "\n".join(rows) + "\n")


def test_glitches_are_kept_out_named_by_line_and_marked_by_apply(tmp_path, capsys) -> None:
    clean = _px4()
    m = clean.copy()
    # the glitches a bus makes: two all-zero rows and three readings at 3x the field (PX4's offset about (-0.19,
    # 0.05, -0.58) G, field 0.36 G: its published figures)
    zero_rows, spikes = [10, 120], [30, 77, 200]
    m[zero_rows] = 0.0
    m[spikes] = np.array([-0.19, 0.05, -0.58]) + 3 * 0.36 * np.array([[1, 0, 0], [0, -1, 0], [0, 0.6, 0.8]])
    path, cal = tmp_path / "glitchy.csv", tmp_path / "cal.json"
    _write(path, m, "# unit: G\n# a comment line, not metadata\n")
    code, out, err = run(capsys, "fit", str(path), "--json", "--out", str(cal))
    assert code == 0, err
    record = json.loads(out)
    report = record["report"]
    assert record["unit"] == "G" and report["n_excluded"] == 5 and record["n_points"] == len(m) - 5
    by_row = {e["row"]: e for e in report["excluded"]}
    assert {r: by_row[r]["reason"] for r in zero_rows + spikes} == {10: "zero_reading", 120: "zero_reading",
                                                                   30: "outlier", 77: "outlier", 200: "outlier"}
    assert all(by_row[r]["line"] == r + 4 for r in by_row)  # two # lines and the header come first
    assert record["offset"][:3] == pytest.approx([-0.18, 0.05, -0.58], abs=0.02)

    code, out, err = run(capsys, "apply", str(path), "--cal", str(cal), "--json")
    assert code == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    marked = {i: r["excluded"] for i, r in enumerate(rows) if r["excluded"] is not None}
    assert marked == {10: "zero_reading", 120: "zero_reading", 30: "outlier", 77: "outlier", 200: "outlier"}


def test_the_coverage_printed_is_the_coverage_judged(capsys) -> None:
    path = DATASETS / "bazhin_mag_counts.csv"
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    record = json.loads(out)
    gate = next(g for g in record["report"]["gates"] if g["name"] == "coverage")
    assert record["coverage"] == gate["value"] and gate["passed"]
    code, out, err = run(capsys, "fit", str(path))
    assert code == 0, err
    assert f"coverage {gate['value']:.0%} (needs {gate['threshold']:.0%})" in out


def test_a_capture_without_a_unit_is_in_counts_and_unit_states_it(tmp_path, capsys) -> None:
    code, out, _ = run(capsys, "fit", str(DATASETS / "bazhin_mag_counts.csv"))
    assert code == 0 and "counts" in out and "A/m" not in out
    path = tmp_path / "g.csv"
    _write(path, _px4(), "# unit: G\n")
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    assert json.loads(out)["unit"] == "G"
    code, out, err = run(capsys, "fit", str(path), "--json", "--unit", "uT")  # two declarations that disagree
    assert code == EXIT_USAGE and "--unit uT, but the file states G" in err
    code, out, err = run(capsys, "fit", str(DATASETS / "px4_mag_gauss.csv"), "--json", "--unit", "G")
    assert code == 0 and json.loads(out)["unit"] == "G", err
    code, _, err = run(capsys, "fit", str(path), "--unit", "furlongs")
    assert code == EXIT_USAGE and len(err.strip().splitlines()) == 1


def _refusal(capsys, *argv: str) -> dict:
    code, out, err = run(capsys, "fit", *argv, "--json")
    assert code == EXIT_USAGE
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    data = json.loads(out)
    assert data["refused"] is True and data["gate"]["cause"] == data["cause"]
    return data


def test_refusals_name_the_true_cause_in_json(tmp_path, capsys) -> None:
    m = _px4()
    # readings are gauss (PX4's unit test), the field there about 0.36 G
    path = tmp_path / "g.csv"
    _write(path, m, "# unit: G\n")
    assert _refusal(capsys, str(path), "--expected-field", "48")["cause"] == "wrong_unit"  # 48 A/m given as gauss
    assert _refusal(capsys, str(path), "--expected-field", "0.5")["cause"] == "field_far_from_expected"
    code, _, _ = run(capsys, "fit", str(path), "--expected-field", "0.36")
    assert code == 0
    code, _, err = run(capsys, "fit", str(path), "--expected-field", "0.2", "--expected-field-kind", "horizontal")
    assert code == EXIT_USAGE and "accelerometer" in err and len(err.strip().splitlines()) == 1
    # raw counts compared with a field in a physical unit
    assert _refusal(capsys, str(DATASETS / "bazhin_mag_counts.csv"), "--expected-field", "48")["cause"] == "wrong_unit"

    # a hemisphere of the tumble: directions from PX4's published centre
    u = m - np.array([-0.18, 0.05, -0.58])
    half = tmp_path / "half.csv"
    _write(half, m[u[:, 2] > 0])
    data = _refusal(capsys, str(half))
    assert data["cause"] == "partial_coverage"
    assert {g["name"] for g in data["gates"]} >= {"points", "still fraction"}
    still = tmp_path / "still.csv"
    s = m.copy()
    s[::2] = s[5]
    _write(still, s)
    assert _refusal(capsys, str(still))["cause"] == "still_board"
    zeros = tmp_path / "zeros.csv"
    z = m.copy()
    z[::4] = 0.0
    _write(zeros, z)
    assert _refusal(capsys, str(zeros))["cause"] == "zero_rows"


def test_field_kind_follows_the_capture(tmp_path, capsys) -> None:
    psi = np.radians(np.arange(0, 360, 10.0))
    path = tmp_path / "turn.csv"
    path.write_text("# unit: A/m\nx,y\n" + "\n".join(f"{19 * np.cos(p) + 3},{-19 * np.sin(p) - 1}" for p in psi))
    code, out, err = run(capsys, "fit", str(path), "--expected-field", "19", "--json")
    assert code == 0, err
    gate = next(g for g in json.loads(out)["report"]["gates"] if g["name"] == "field strength deviation")
    assert gate["passed"]
    code, _, err = run(capsys, "fit", str(path), "--expected-field", "48", "--expected-field-kind", "total")
    assert code == EXIT_USAGE and "horizontal" in err


def test_capture_writes_its_unit_and_source(tmp_path, capsys) -> None:
    csv_path = tmp_path / "cap.csv"
    code, _, err = run(capsys, "capture", "--port", "mock://?profile=typical&seed=4", "--stage", "mock", "--csv",
                       str(csv_path), "--json")
    assert code == 0, err
    head = csv_path.read_text().splitlines()[:6]
    assert "# unit: A/m" in head and "# source: compass-bench capture" in head
    code, out, err = run(capsys, "fit", str(csv_path), "--json")
    assert code == 0, err
    assert json.loads(out)["unit"] == "A/m"


def test_apply_refuses_a_calibration_made_for_another_sensors_readings(tmp_path, capsys) -> None:
    """PX4's log is in gauss (|B| about 0.36), Bazhin's in raw counts (|B| about 200, the field strength its fit
    reports): either file's calibration applied to the other gives headings that look fine and are wrong."""
    px4_cal, bz_cal = tmp_path / "px4.json", tmp_path / "bz.json"
    assert run(capsys, "fit", str(DATASETS / "px4_mag_gauss.csv"), "--out", str(px4_cal))[0] == 0
    assert run(capsys, "fit", str(DATASETS / "bazhin_mag_counts.csv"), "--out", str(bz_cal))[0] == 0
    code, out, err = run(capsys, "apply", str(DATASETS / "bazhin_mag_counts.csv"), "--cal", str(px4_cal))
    assert code == EXIT_USAGE and out == ""
    assert "made for other data" in err and "times the calibration's" in err and len(err.strip().splitlines()) == 1
    # each file under its own calibration is applied
    assert run(capsys, "apply", str(DATASETS / "bazhin_mag_counts.csv"), "--cal", str(bz_cal))[0] == 0
    assert run(capsys, "apply", str(DATASETS / "px4_mag_gauss.csv"), "--cal", str(px4_cal))[0] == 0


def test_apply_refuses_a_file_whose_stated_unit_is_not_the_calibrations(tmp_path, capsys) -> None:
    cal = tmp_path / "px4.json"
    gauss = tmp_path / "px4_G.csv"
    _write(gauss, _px4(), "# unit: G\n")
    assert run(capsys, "fit", str(gauss), "--out", str(cal))[0] == 0
    microtesla = tmp_path / "px4_uT.csv"
    _write(microtesla, _px4() * 100.0, "# unit: uT\n")  # the same readings, 1 G = 100 uT
    code, out, err = run(capsys, "apply", str(microtesla), "--cal", str(cal))
    assert code == EXIT_USAGE and "in uT" in err and "is in G" in err
