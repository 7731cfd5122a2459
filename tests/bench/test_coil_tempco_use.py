"""Every consumer of a feedback reading converts with the calibration record's measured coil tempcos
(record format 3; issue 13's last item): `--coil-tempco` > the record's > the note's 0.01 %/K.

The truth is the simulator's. These boards draw each coil's field-factor tempco within 0.011..0.012 %/K
(mock keys coil_tempco_pct_per_k=0.0115, coil_tempco_tol_pct_per_k=0.0005), so the note's 0.01 %/K is
0.001..0.002 %/K off on every coil: at -40 degC (65 K from the coils' 25 degC reference) or +85 degC
(60 K) a field through the loop converted with it is off by 0.06..0.13 % of scale, while the true
tempcos leave only the loop's noise (a few 1e-5 of scale at the averaging used here).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.cli import main
from bench.procedures.measure import CoilTempcoSource, coil_tempcos_for, use_coil_tempcos
from firmware_protocol.calibration import CalibrationRecord
from firmware_protocol.messages import Axis
from mocks import simulation_for_url
from tests.conftest import open_sim

COILS = "coil_tempco_pct_per_k=0.0115&coil_tempco_tol_pct_per_k=0.0005"
# commands run in process with host and board on one simulated clock: the station's turns, the chamber's settling,
# the conversions at averaging 64 and a stream's second cost no real time (the readings are the same board's)
SIMULATED_TIME = "simulated_time=true"
NOTE_PCT_PER_K = 0.01  # AN00022 §5.5.7
# the loop's noise on one axis's mean of N readings at averaging 64 on these boards: up to 1.3e-4 of scale
# (N = 6) and 7e-5 (N = 16), found at 25 degC where no tempco acts
OWN_MAX_SCALE = 1e-4  # with the true tempcos, 16 readings: within 0.01 % of scale
NOMINAL_MIN_SCALE = 4e-4  # with the note's: at least 0.001 %/K x 60 K = 6e-4 off, less the noise of 6
PREDICTION_SCALE = 2e-4  # the note's error against (c - 0.01) x (T - 25 degC), 6 readings


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _calibrated(tmp_path, capsys, seed: int, tempcos: bool = True) -> tuple[str, list[float]]:
    """A board calibrated at 25 degC by the station (`calibrate --stage mock`), then its stored record
    given the simulator's true coil tempcos (`cal write`): the port string and those tempcos."""
    nvm = tmp_path / f"board{seed}.nvm"
    base = f"mock://?profile=typical&seed={seed}&{COILS}&{SIMULATED_TIME}&nvm_file={nvm}"
    true = list(simulation_for_url(base).params.coil_tempco_pct_per_k[:2])
    assert all(0.011 <= c <= 0.012 for c in true)  # the premise: the note's figure is 0.001..0.002 %/K off
    code, out, err = run(capsys, "calibrate", "--port", base, "--stage", "mock", "--db",
                         f"sqlite:///{tmp_path / 'results.db'}", "--out", str(tmp_path / "reports"), "--json")
    assert code == 0, err
    if tempcos:
        _store(capsys, tmp_path, base, {"coil_tempco_x_pct_per_k": true[0], "coil_tempco_y_pct_per_k": true[1]})
    return base, true


def _store(capsys, tmp_path, base: str, change: dict) -> None:
    """The board's stored record with ``change`` applied, written back."""
    code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
    assert code == 0, err
    stored = json.loads(out)
    record = {k: v for k, v in stored.items() if k not in ("storage", "format")} | change
    path = tmp_path / "record.json"
    path.write_text(json.dumps(record))
    code, out, err = run(capsys, "cal", "write", str(path), "--port", base)
    assert code == 0, err


def _heading_fields(capsys, url: str, *extra: str, count: int = 6) -> tuple[np.ndarray, dict]:
    code, out, err = run(capsys, "heading", "--port", url, "--count", str(count), "--averaging", "64", "--json",
                         *extra)
    assert code == 0, err
    readings = [json.loads(line) for line in out.splitlines()]
    assert all(r["mode"] == "feedback" for r in readings)
    return np.mean([r["field_a_per_m"] for r in readings], axis=0), readings[0]


def _scale_error(field: np.ndarray, url: str) -> np.ndarray:
    """Per axis, the relative scale error of the field against the simulator's true field along the sensor axes."""
    truth = np.array(simulation_for_url(url).true_field_at_sensors())[:2]
    return field / truth - 1.0


@pytest.mark.parametrize("seed", (1, 2, 3))
def test_the_default_heading_with_the_records_coil_tempcos_reads_the_true_field_at_minus_40_and_plus_85(
        tmp_path, capsys, seed: int) -> None:
    """The stored record carries the true tempcos: the default `heading` uses them (source calibration)
    and its field is within the loop's noise of the truth; the note's figure (given as the option, which
    beats the record) is off by what (c - 0.01) x (T - 25 degC) predicts."""
    base, true = _calibrated(tmp_path, capsys, seed)
    for temperature in (-40.0, 85.0):
        url = f"{base}&temperature_c={temperature:g}&heading_deg=45"
        field, first = _heading_fields(capsys, url, count=16)
        assert first["coil_tempco_source"] == "calibration" and first["calibration"] == "board"
        assert first["coil_tempco_pct_per_k"] == pytest.approx(true, abs=1e-12)
        own = _scale_error(field, url)
        assert np.all(np.abs(own) < OWN_MAX_SCALE), (temperature, own)
        field, first = _heading_fields(capsys, url, "--coil-tempco", "0.01,0.01")
        assert first["coil_tempco_source"] == "option" and first["coil_tempco_pct_per_k"] == [0.01, 0.01]
        nominal = _scale_error(field, url)
        assert np.all(np.abs(nominal) > NOMINAL_MIN_SCALE), (temperature, nominal)
        # H k_assumed(T) / k_true(T): the loop reads each axis scaled by the coils' tempco difference
        dt = temperature - 25.0
        predicted = np.array([(1 + NOTE_PCT_PER_K / 100 * dt) / (1 + c / 100 * dt) - 1 for c in true])
        assert nominal == pytest.approx(predicted, abs=PREDICTION_SCALE), (temperature, nominal, predicted)


def test_the_default_heading_with_the_records_coil_tempcos_stays_true_at_minus_40(tmp_path, capsys) -> None:
    """The issue's limit (worst of 12 headings <= 0.15 deg at -40 degC) on a board whose stored record holds
    its coils' tempcos, and the human line says where they came from."""
    base, _true = _calibrated(tmp_path, capsys, 4)
    errors = []
    for psi in np.arange(12) * 30.0 + 5.0:
        code, out, err = run(capsys, "heading", "--port", f"{base}&temperature_c=-40&heading_deg={psi:g}",
                             "--count", "1", "--json")
        assert code == 0, err
        errors.append((json.loads(out)["heading_deg"] - psi + 180.0) % 360.0 - 180.0)
    assert np.max(np.abs(errors)) <= 0.15, errors
    code, out, err = run(capsys, "heading", "--port", f"{base}&temperature_c=-40", "--count", "1")
    assert code == 0 and "feedback (coil tempco: calibration)" in out, out


def test_without_measured_tempcos_the_heading_says_nominal_and_raw_ignores_the_record(tmp_path, capsys) -> None:
    base, true = _calibrated(tmp_path, capsys, 5, tempcos=False)
    url = f"{base}&temperature_c=-40&heading_deg=45"
    field, first = _heading_fields(capsys, url)
    assert first["coil_tempco_source"] == "nominal" and first["coil_tempco_pct_per_k"] == [0.01, 0.01]
    assert np.all(np.abs(_scale_error(field, url)) > NOMINAL_MIN_SCALE)
    _store(capsys, tmp_path, base, {"coil_tempco_x_pct_per_k": true[0], "coil_tempco_y_pct_per_k": true[1]})
    field, first = _heading_fields(capsys, url, "--raw")  # no calibration at all: not its tempcos either
    assert first["coil_tempco_source"] == "nominal" and first["calibration"] == "none"


def test_a_record_that_measured_one_coil_leaves_the_other_at_the_notes_figure(tmp_path, capsys) -> None:
    base, true = _calibrated(tmp_path, capsys, 6, tempcos=False)
    _store(capsys, tmp_path, base, {"coil_tempco_x_pct_per_k": true[0]})
    url = f"{base}&temperature_c=85&heading_deg=45"
    field, first = _heading_fields(capsys, url, count=16)
    assert first["coil_tempco_source"] == "calibration" and first["coil_tempco_pct_per_k"] == [true[0], 0.01]
    error = _scale_error(field, url)
    assert abs(error[0]) < OWN_MAX_SCALE and abs(error[1]) > NOMINAL_MIN_SCALE, error


def _record_json(tmp_path, **tempcos: float) -> str:
    record = {"model": "REFERENCE_ANGLE", "dims": 3 if "coil_tempco_z_pct_per_k" in tempcos else 2,
              "offset": [0.0, 0.0, 0.0], "matrix": np.eye(3).tolist(), "field_strength": 18.0,
              "measurement_mode": "feedback", "calibration_temperature_c": 25.0, **tempcos}
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(record))
    return str(path)


def test_a_record_with_a_coil_tempco_for_an_axis_the_board_lacks_is_refused_in_one_line(tmp_path, capsys) -> None:
    cal = _record_json(tmp_path, coil_tempco_x_pct_per_k=0.011, coil_tempco_y_pct_per_k=0.011,
                       coil_tempco_z_pct_per_k=0.011)
    code, out, err = run(capsys, "heading", "--port", "mock://?profile=typical&seed=2", "--cal", cal, "--count", "1")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "coil tempcos for axes xyz but the board has axes xy" in err and out == ""


def test_a_board_without_a_temperature_sensor_applies_no_coil_tempco_and_says_so(tmp_path, capsys) -> None:
    cal = _record_json(tmp_path, coil_tempco_x_pct_per_k=0.011, coil_tempco_y_pct_per_k=0.011)
    code, out, err = run(capsys, "heading", "--port", "mock://?temperature_sensor=false", "--cal", cal,
                         "--count", "1", "--json")
    assert code == 0, err
    reading = json.loads(out)
    assert reading["coil_tempco_source"] == "none" and reading["coil_tempco_pct_per_k"] is None


def test_the_precedence_of_the_library_call(tmp_path) -> None:
    """coil_tempcos_for: option > the record's (per coil, the note's where it left one null) > nominal."""
    board, _sim = open_sim("mock://?profile=typical&seed=1&axes=xyz")
    info = board.info
    record = CalibrationRecord.from_json_dict(json.loads(open(_record_json(
        tmp_path, coil_tempco_x_pct_per_k=0.0111, coil_tempco_y_pct_per_k=0.0092)).read()))
    assert record.dims == 2  # so z is the note's figure
    got = coil_tempcos_for(info, record)
    assert got.source is CoilTempcoSource.CALIBRATION and got.pct_per_k == (0.0111, 0.0092, 0.01)
    assert got.measured() == {"x": 0.0111, "y": 0.0092}  # z not: a record made from it would not claim it
    got = coil_tempcos_for(info, record, {Axis.X: 0.012, Axis.Y: 0.013, Axis.Z: 0.014})
    assert got.source is CoilTempcoSource.OPTION and got.pct_per_k == (0.012, 0.013, 0.014)
    got = coil_tempcos_for(info, None)
    assert got.source is CoilTempcoSource.NOMINAL and got.pct_per_k == (0.01, 0.01, 0.01) and got.measured() == {}
    assert use_coil_tempcos(board, record).as_dict() == {"coil_tempco_pct_per_k": [0.0111, 0.0092, 0.01],
                                                         "coil_tempco_source": "calibration"}


# --- stream + apply -------------------------------------------------------------------------------------

def _stream(capsys, tmp_path, url: str, name: str) -> tuple[dict, str]:
    csv = tmp_path / name
    code, out, err = run(capsys, "stream", "--port", url, "--seconds", "1", "--averaging", "16", "--csv", str(csv),
                         "--json")
    assert code == 0, err
    return json.loads(out), str(csv)


def test_a_stream_converts_with_the_records_coil_tempcos_and_apply_refuses_another_coil_scale(tmp_path,
                                                                                              capsys) -> None:
    """At -40 degC a feedback stream of a still board, converted with its record's tempcos (stated in the
    file), reads the true field; `apply` with that record takes it, and refuses a stream converted with
    the note's figure (one line naming both), which is off by the coils' 65 K x 0.001..0.002 %/K."""
    from bench.procedures.capture import read_csv
    base, true = _calibrated(tmp_path, capsys, 7)
    url = f"{base}&temperature_c=-40&heading_deg=45"
    data, csv = _stream(capsys, tmp_path, url, "own.csv")
    assert data["mode"] == "feedback" and data["samples_lost"] == 0
    assert data["coil_tempco_source"] == "calibration" and data["coil_tempco_pct_per_k"] == pytest.approx(true)
    stream = read_csv(csv)
    assert stream.metadata["coil_tempco_source"] == "calibration"
    assert float(stream.metadata["coil_tempco_x_pct_per_k"]) == pytest.approx(true[0], abs=1e-6)
    assert float(stream.metadata["coil_tempco_y_pct_per_k"]) == pytest.approx(true[1], abs=1e-6)
    own = _scale_error(stream.field_array().mean(axis=0), url)
    assert np.all(np.abs(own) < OWN_MAX_SCALE), own

    code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
    cal = tmp_path / "board.json"
    cal.write_text(json.dumps({k: v for k, v in json.loads(out).items() if k != "storage"}))
    code, out, err = run(capsys, "apply", csv, "--cal", str(cal), "--json")
    assert code == 0 and err == "", err
    headings = [json.loads(line)["heading_deg"] for line in out.splitlines()]
    assert abs((np.median(headings) - 45.0 + 180.0) % 360.0 - 180.0) <= 0.15

    # the same board, streamed with no record in it: the note's 0.01 %/K, as the file says
    code, out, err = run(capsys, "cal", "erase", "--port", base)
    assert code == 0, err
    data, csv = _stream(capsys, tmp_path, url, "nominal.csv")
    assert data["coil_tempco_source"] == "nominal"
    nominal = _scale_error(read_csv(csv).field_array().mean(axis=0), url)
    assert np.all(np.abs(nominal) > NOMINAL_MIN_SCALE), nominal
    code, out, err = run(capsys, "apply", csv, "--cal", str(cal))
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert "(nominal)" in err and f"{true[0]:.6f}" in err and "cal write" in err


def test_apply_warns_but_applies_where_the_coil_scales_differ_only_at_25_degc(tmp_path, capsys) -> None:
    """At 25 degC a coil's tempco does nothing: a stream converted with the note's figure agrees with a
    record's measured tempcos to within 0.001 % of scale there, so apply applies it, with a warning."""
    url = f"mock://?profile=typical&seed=8&heading_deg=45&{SIMULATED_TIME}"
    data, csv = _stream(capsys, tmp_path, url, "s.csv")
    cal = _record_json(tmp_path, coil_tempco_x_pct_per_k=0.0115, coil_tempco_y_pct_per_k=0.0115)
    code, out, err = run(capsys, "apply", csv, "--cal", cal)
    assert code == 0 and out and "warning" in err and len(err.strip().splitlines()) == 1, err


# --- verification and the station -------------------------------------------------------------------------

def test_verify_uses_the_records_coil_tempcos(tmp_path, capsys) -> None:
    """`verify` at -40 degC with the board's stored record: its tempcos, said so; with the true tempcos the
    verification holds the issue's 0.15 deg."""
    base, true = _calibrated(tmp_path, capsys, 9)
    code, out, err = run(capsys, "verify", "--port", f"{base}&temperature_c=-40", "--stage", "mock", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["mode"] == "feedback" and data["coil_tempco_source"] == "calibration"
    assert data["coil_tempco_pct_per_k"] == pytest.approx(true, abs=1e-12)
    assert max(abs(p["error_deg"]) for p in data["points"]) <= 0.15, data["points"]


def test_the_station_keeps_the_boards_coil_tempcos_and_verifies_with_them(tmp_path, capsys) -> None:
    """A board whose record holds its coils' tempcos is calibrated again at 50 degC (the default limits
    take 0..60 degC): the capture converts with them (stated in the run's capture), the new record holds
    them, and the run verifies with them."""
    base, true = _calibrated(tmp_path, capsys, 10)
    code, out, err = run(capsys, "calibrate", "--port", f"{base}&temperature_c=50", "--stage", "mock", "--db",
                         f"sqlite:///{tmp_path / 'results.db'}", "--out", str(tmp_path / "reports"), "--json")
    assert code == 0, err
    run_record = json.loads(out)
    assert run_record["verdict"] == "PASS", run_record
    held = run_record["calibration"]
    assert held["calibration_temperature_c"] == 50.0
    from bench.station.results import ResultsStore
    store = ResultsStore(f"sqlite:///{tmp_path / 'results.db'}", must_exist=True)
    row = next(r for r in store.runs() if r["run_uuid"] == run_record["run_uuid"])
    capture = store.capture_csv(row["id"])
    store.close()
    assert "# coil_tempco_source: calibration" in capture and f"# coil_tempco_y_pct_per_k: {true[1]:.6f}" in capture
    assert [held["coil_tempco_x_pct_per_k"], held["coil_tempco_y_pct_per_k"]] == pytest.approx(true, abs=1e-12)
    code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
    stored = json.loads(out)
    assert stored["format"] == 3 and stored["coil_tempco_x_pct_per_k"] == pytest.approx(true[0], abs=1e-12)


def test_the_station_capture_states_its_coil_tempcos_and_fit_keeps_them(tmp_path, capsys) -> None:
    """`capture` on a board whose record holds coil tempcos converts with them and says so in the file;
    `fit` of that file makes a record holding them (capture and record share one coil scale)."""
    base, true = _calibrated(tmp_path, capsys, 11)
    csv = tmp_path / "cap.csv"
    code, out, err = run(capsys, "capture", "--port", f"{base}&temperature_c=60", "--stage", "mock", "--steps", "36",
                         "--csv", str(csv), "--json")
    assert code == 0, err
    assert json.loads(out)["coil_tempco_source"] == "calibration"
    text = csv.read_text()
    assert "# coil_tempco_source: calibration" in text and f"# coil_tempco_x_pct_per_k: {true[0]:.6f}" in text
    code, out, err = run(capsys, "fit", str(csv), "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["format"] == 3 and record["calibration_temperature_c"] == pytest.approx(60.0, abs=0.1)
    assert [record["coil_tempco_x_pct_per_k"], record["coil_tempco_y_pct_per_k"]] == pytest.approx(true, abs=1e-6)


def test_the_users_chain_chamber_run_into_the_record_then_the_default_heading(tmp_path, capsys) -> None:
    """As a user runs it: calibrate at 25 degC, `cal coil-tempco --chamber mock` measures each coil's tempco
    into the stored record, then the default `heading` at -40 degC uses them: its field is within the
    chamber run's accuracy (about 1e-4 %/K, x 65 K) and the noise of the simulator's truth, where the
    record without them (the note's 0.01 %/K) is 0.001..0.002 %/K x 65 K off."""
    base, true = _calibrated(tmp_path, capsys, 12, tempcos=False)
    url = f"{base}&temperature_c=-40&heading_deg=45"
    field, first = _heading_fields(capsys, url)
    assert first["coil_tempco_source"] == "nominal"
    assert np.all(np.abs(_scale_error(field, url)) > NOMINAL_MIN_SCALE)
    code, out, err = run(capsys, "cal", "coil-tempco", "--port", base, "--chamber", "mock", "--stage", "mock", "--json")
    assert code == 0, err
    field, first = _heading_fields(capsys, url, count=16)
    assert first["coil_tempco_source"] == "calibration"
    assert first["coil_tempco_pct_per_k"] == pytest.approx(true, abs=2e-4)
    error = _scale_error(field, url)
    assert np.all(np.abs(error) < OWN_MAX_SCALE + 2e-4 * 65 / 100), error


def test_heading_with_cal_file_uses_the_files_coil_tempcos_not_the_boards(tmp_path, capsys) -> None:
    """`--cal FILE` is the calibration at hand: its tempcos, not those of the record stored in the board."""
    base, true = _calibrated(tmp_path, capsys, 13)
    code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
    stored = {k: v for k, v in json.loads(out).items() if k not in ("storage", "format")}
    other = tmp_path / "other.json"
    other.write_text(json.dumps(stored | {"coil_tempco_x_pct_per_k": 0.0105, "coil_tempco_y_pct_per_k": 0.0095}))
    code, out, err = run(capsys, "heading", "--port", base, "--cal", str(other), "--count", "1", "--json")
    assert code == 0, err
    reading = json.loads(out)
    assert reading["calibration"] == f"file {other}" and reading["coil_tempco_source"] == "calibration"
    assert reading["coil_tempco_pct_per_k"] == [0.0105, 0.0095] != pytest.approx(true)


def test_heading_with_another_boards_cal_file_says_whose_it_is(tmp_path, capsys) -> None:
    """Board 13's record (its offsets, its coils' tempcos) given with --cal to board 14: used, as asked, but
    with one warning naming both boards' serial numbers (the simulators' own), as for a stored record of
    another board; board 13's own file on board 13 gets none."""
    base, _ = _calibrated(tmp_path, capsys, 13)
    code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
    own = tmp_path / "own.json"
    own.write_text(json.dumps({k: v for k, v in json.loads(out).items() if k not in ("storage", "format")}))
    other_board = f"mock://?profile=typical&seed=14&{COILS}&{SIMULATED_TIME}"
    serials = [simulation_for_url(url).params.serial_number for url in (base, other_board)]
    code, out, err = run(capsys, "heading", "--port", other_board, "--cal", str(own), "--count", "1")
    assert code == 0 and err.count("\n") == 1 and "warning" in err
    assert f"made for board {serials[0]}, not {serials[1]}" in err
    code, out, err = run(capsys, "heading", "--port", base, "--cal", str(own), "--count", "1")
    assert code == 0 and err == ""


def test_a_3d_record_sets_the_z_coils_tempco_too() -> None:
    """A tilted board's z coil matters most (its field is twice the horizontal one at 67 deg dip): a 3-D
    record holding all three true tempcos (`worst` seed 28: each coil 0.001 %/K off the note's) gives
    the loop's field at -40 degC on x, y and z within the noise of the truth; the note's does not."""
    from bench.procedures.measure import feedback_tracker, temperature_moved
    from bench.station.chamber import SimulationChamber
    board, sim = open_sim("mock://?profile=worst&seed=28&axes=xyz&accelerometer=1&heading_deg=45")
    true = sim.params.coil_tempco_pct_per_k
    assert all(abs(c - NOTE_PCT_PER_K) > 9e-4 for c in true)  # the premise
    record = CalibrationRecord(model="ELLIPSOID", dims=3, offset=(0.0, 0.0, 0.0), matrix=np.eye(3).tolist(),
                               measurement_mode="feedback", coil_tempco_x_pct_per_k=true[0],
                               coil_tempco_y_pct_per_k=true[1], coil_tempco_z_pct_per_k=true[2])
    chamber = SimulationChamber(sim, board.clock)
    chamber.set_temperature_c(-40.0)
    chamber.wait_settled()
    temperature_moved(board)
    truth = np.array(sim.true_field_at_sensors())
    fields = {}
    for name, rec in (("record", record), ("nominal", None)):
        source = use_coil_tempcos(board, rec).source
        assert source is (CoilTempcoSource.CALIBRATION if rec else CoilTempcoSource.NOMINAL)
        tracker = feedback_tracker(board)
        fields[name] = np.mean([tracker.measure(averaging=64).field_a_per_m for _ in range(16)], axis=0) / truth - 1
    assert np.all(np.abs(fields["record"]) < OWN_MAX_SCALE), fields
    assert np.all(np.abs(fields["nominal"]) > NOMINAL_MIN_SCALE), fields


def test_a_continuous_capture_states_its_coil_tempcos_and_measures_its_loop_gain_with_them() -> None:
    """A turn recorded while the table turns (bench/procedures/turn.py), at -40 degC: its fields are the bridge signal
    over a loop gain measured with a coil step, so they are in the scale of the coil factor the host
    assumed, H k_assumed(T) / k_true(T). The same turn with the record's (true) tempcos and with the note's
    differs per axis by k_true(T) / k_0.01(T), 0.1 % here; the file states which it used."""
    from bench.procedures.measure import MeasurementMode
    from bench.procedures.turn import capture_continuous
    from tests.drivers.test_grbl import make_rig
    rig = make_rig(url=f"mock://?profile=typical&seed=14&{COILS}&temperature_c=-40")
    true = rig.sim.params.coil_tempco_pct_per_k[:2]
    stage = rig.stage(connect=False)
    record = CalibrationRecord(model="REFERENCE_ANGLE", dims=2, offset=(0.0, 0.0), matrix=np.eye(2).tolist(),
                               measurement_mode="feedback", coil_tempco_x_pct_per_k=true[0],
                               coil_tempco_y_pct_per_k=true[1])
    fields = {}
    for name, rec in (("record", record), ("nominal", None)):
        use_coil_tempcos(rig.board, rec)
        capture, _turn = capture_continuous(rig.board, stage, 0.0, 360.0, mode=MeasurementMode.FEEDBACK)
        assert capture.metadata["coil_tempco_source"] == ("calibration" if rec else "nominal")
        stated = [float(capture.metadata[f"coil_tempco_{a}_pct_per_k"]) for a in "xy"]
        assert stated == pytest.approx(true if rec else [NOTE_PCT_PER_K] * 2, abs=1e-6)
        stage.move_to(0.0)
        fields[name] = (np.array(capture.heading_deg), capture.field_array())
    angles = fields["nominal"][0]
    record_fields = np.column_stack([np.interp(angles, *[fields["record"][0], fields["record"][1][:, i]],
                                               period=360.0) for i in range(2)])
    nominal_fields = fields["nominal"][1]
    scale = np.sum(record_fields * nominal_fields, axis=0) / np.sum(nominal_fields ** 2, axis=0) - 1.0
    dt = -40.0 - 25.0
    predicted = np.array([(1 + c / 100 * dt) / (1 + NOTE_PCT_PER_K / 100 * dt) - 1 for c in true])
    assert np.all(np.abs(predicted) > 6e-4)  # the premise: 0.001..0.002 %/K x 65 K
    assert scale == pytest.approx(predicted, abs=1e-4), (scale, predicted)
