"""A heading that stays true from -40 to +85 degC (issue 13, AN00022 §5.3, §5.5.6-7).

The truth is the simulator's: each board draws its own sensitivity tempco per axis (around
-0.31 %/K) and its own coil field-factor tempco (around 0.01 %/K). The noise floor at a
temperature is the same readings inverted with the board's true parameters at that
temperature, so a score of 1.0x is as good as the sensor's noise allows.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.algorithms.direction import heading_deg
from bench.algorithms.fit import fit_reference_angle
from bench.procedures.capture import capture_turntable
from bench.procedures.measure import (
    TEMPERATURE_EVERY_S,
    UPSET_MIN_A_PER_M,
    MeasurementMode,
    coil_tempcos_from_probes,
    feedback_tracker,
    measure_field,
    read_field,
    read_heading,
)
from bench.records.calibration import ModeMismatch, calibrated_heading_deg, check_mode, record_from_fit
from firmware_protocol.calibration import CalibrationRecord
from firmware_protocol.messages import Axis
from mocks import simulation_for_url
from tests.conftest import open_sim
from tests.conftest import rms as _rms
from tests.conftest import run_cli as run
from tests.conftest import wrap_deg as _wrap

NOMINAL_TEMPCO_PCT_PER_K = -0.31
# commands run in process with host and board on one simulated clock: conversions, settling, the feedback loop's
# waits and a stream's seconds cost no real time (the readings are the same board's; the truth is its parameters)
SIMULATED_TIME = "simulated_time=true"


class _Stage:
    supports_tilt = False
    reports_position_in_motion = False
    has_work_offset = False
    connected = True
    moving = False
    position_deg = None

    def __init__(self, sim) -> None:
        self.sim = sim

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        self.sim.set_runtime("heading_deg", float(heading_deg) % 360.0)

    def connect(self) -> None:
        pass

    def travel_window(self) -> None:
        return None

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


def _feedback_floor_deg(sim, temperature_c: float, m: np.ndarray) -> np.ndarray:
    """Level feedback readings inverted with the truth at that temperature.

    A feedback reading is the host's coil factor (the reported 25 degC figure, corrected by the
    note's 0.01 %/K) over the coil's true factor at that temperature, times the field along the
    sensor's axis: hard iron and soft iron from the truth, the earth's vertical part removed.
    """
    p = sim.params
    dt = temperature_c - 25.0
    gains = np.array([(1 + 0.01 / 100 * dt) / (1 + p.coil_tempco_pct_per_k[i] / 100 * dt) for i in range(2)])
    a = gains[:, None] * np.array(p.sensor_directions)[:2]
    aw = a @ np.array(p.soft_iron)
    rest = m - a @ np.array(p.hard_iron_a_per_m) - aw[:, 2] * sim.sensor.earth_field_ned()[2]
    horizontal = np.linalg.solve(aw[:, :2], rest.T).T
    return heading_deg(horizontal[:, 0], horizontal[:, 1])


SEEDS = (1, 2, 3)
TEST_HEADINGS = (np.arange(36) * 10.0 + 5.0) % 360.0


@pytest.mark.parametrize("seed", SEEDS)
def test_boards_of_these_seeds_draw_tempcos_that_are_not_the_nominal_one(seed: int) -> None:
    sim = simulation_for_url(f"mock://?profile=typical&seed={seed}")
    tempcos = sim.params.sensitivity_tempco_pct_per_k[:2]
    assert max(abs(t - NOMINAL_TEMPCO_PCT_PER_K) for t in tempcos) > 0.01
    assert any(abs(c - 0.01) > 1e-4 for c in sim.params.coil_tempco_pct_per_k[:2])


def test_the_default_heading_with_the_stored_calibration_stays_true_at_minus_40_and_plus_85(tmp_path,
                                                                                             capsys) -> None:
    """`calibrate --stage mock` at 25 degC, then the default `heading` with the board's stored
    calibration at -40 and +85 degC, 36 headings each, on 3 seeds: worst <= 0.15 deg, median
    RMS <= 1.5x the noise floor at that temperature."""
    ratios: dict[float, list[float]] = {-40.0: [], 85.0: []}
    for seed in SEEDS:
        nvm = tmp_path / f"board{seed}.nvm"
        base = f"mock://?profile=typical&seed={seed}&{SIMULATED_TIME}&nvm_file={nvm}"
        code, out, err = run(capsys, "calibrate", "--port", base, "--stage", "mock", "--db",
                             f"sqlite:///{tmp_path / 'results.db'}", "--out", str(tmp_path / "reports"), "--json")
        assert code == 0, err
        code, out, err = run(capsys, "cal", "show", "--port", base, "--json")
        assert code == 0, err
        stored = json.loads(out)
        assert stored["measurement_mode"] == "feedback" and stored["calibration_temperature_c"] == 25.0
        sim = simulation_for_url(f"mock://?profile=typical&seed={seed}")
        for temperature in (-40.0, 85.0):
            errors, fields = [], []
            for psi in TEST_HEADINGS:
                code, out, err = run(capsys, "heading", "--port", f"{base}&temperature_c={temperature:g}"
                                     f"&heading_deg={psi:g}", "--count", "1", "--json")
                assert code == 0, err
                reading = json.loads(out)
                assert reading["mode"] == "feedback" and reading["calibration"] == "board"
                errors.append(reading["heading_deg"] - psi)
                fields.append(reading["field_a_per_m"][:2])
            err_deg = _wrap(errors)
            floor = _wrap(_feedback_floor_deg(sim, temperature, np.array(fields)) - TEST_HEADINGS)
            assert np.max(np.abs(err_deg)) <= 0.15, (seed, temperature, np.max(np.abs(err_deg)))
            ratios[temperature].append(_rms(err_deg) / _rms(floor))
    for temperature, values in ratios.items():
        assert np.median(values) <= 1.5, (temperature, values)


def _calibrate_library(board, sim, mode: MeasurementMode) -> CalibrationRecord:
    capture = capture_turntable(board, _Stage(sim), [k * 10.0 for k in range(36)], mode=mode)
    fit = fit_reference_angle(capture.field_array()[:, :2], capture.heading_deg, flags=capture.flagged)
    return record_from_fit(fit, measurement_mode=mode.value, calibration_temperature_c=board.read_temperature_c())


def _at(board, sim, temperature_c: float) -> None:
    sim.set_runtime("temperature_c", temperature_c)
    board.clock.sleep(1.5 * TEMPERATURE_EVERY_S)  # the chamber settles; the host reads the new temperature


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_a_host_correcting_with_the_nominal_tempco_visibly_fails_and_feedback_does_not(seed: int) -> None:
    url = f"mock://?profile=typical&seed={seed}&hard_iron_tol_pct=50"
    board, sim = open_sim(url)
    open_record = _calibrate_library(board, sim, MeasurementMode.OPEN_LOOP)
    feedback_record = _calibrate_library(board, sim, MeasurementMode.FEEDBACK)
    worst = {"nominal": 0.0, "feedback": 0.0}
    for temperature in (-40.0, 85.0):
        _at(board, sim, temperature)
        scale = 1 + NOMINAL_TEMPCO_PCT_PER_K / 100 * (board.read_temperature_c() - 25.0)
        for psi in TEST_HEADINGS[::3]:
            sim.set_runtime("heading_deg", float(psi))
            nominal = np.array(read_field(board).field_a_per_m) / scale
            worst["nominal"] = max(worst["nominal"],
                                   abs(float(_wrap(calibrated_heading_deg(open_record, nominal)[0] - psi))))
            closed = np.array(measure_field(board, mode=MeasurementMode.FEEDBACK).field_a_per_m)
            worst["feedback"] = max(worst["feedback"],
                                    abs(float(_wrap(calibrated_heading_deg(feedback_record, closed)[0] - psi))))
    assert worst["nominal"] > 0.3, worst  # the drawn tempco is not the data sheet's: degrees-class errors remain
    assert worst["feedback"] <= 0.15, worst


def test_feedback_tracks_from_the_previous_currents() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=2")
    first = measure_field(board, mode=MeasurementMode.FEEDBACK)  # from zero: a settling
    again = measure_field(board, mode=MeasurementMode.FEEDBACK)  # nothing moved: one reading
    sim.set_runtime("heading_deg", 10.0)
    moved = measure_field(board, mode=MeasurementMode.FEEDBACK)  # 10 degrees on: a few
    assert first.iterations >= 3 and again.iterations == 1 and moved.iterations <= 4
    assert again.converged and moved.converged
    truth = sim.true_field_at_sensors()
    for i in range(2):
        assert moved.field_a_per_m[i] == pytest.approx(truth[i], abs=0.015)
        assert moved.current_ma[i] == pytest.approx(-truth[i] / 22.0, abs=0.002)
    tracker = feedback_tracker(board)
    assert tracker.measurements == 3 and tracker.readings == first.iterations + again.iterations + moved.iterations


def test_feedback_measures_its_loop_gain_and_the_sensitivity_drops_out() -> None:
    """The bridge loses 20 % of its sensitivity: the loop's gain estimate follows, the field does not."""
    board, sim = open_sim("mock://?profile=typical&seed=8")
    sim.set_runtime("heading_deg", 30.0)
    before = np.array(measure_field(board, mode=MeasurementMode.FEEDBACK).field_a_per_m)
    assert np.all(np.abs(before - np.array(sim.true_field_at_sensors())[:2]) < 0.015)
    gain_before = feedback_tracker(board).gain[Axis.X]
    sim.set_runtime("sensitivity_scale", 0.8)
    sim.set_runtime("heading_deg", 120.0)
    after = np.array(measure_field(board, mode=MeasurementMode.FEEDBACK).field_a_per_m)
    truth = np.array(sim.true_field_at_sensors())
    assert np.all(np.abs(after - truth[:2]) < 0.015), (after, truth)
    assert feedback_tracker(board).gain[Axis.X] == pytest.approx(0.8 * gain_before, rel=0.05)
    open_loop = np.array(read_field(board).field_a_per_m)
    assert np.linalg.norm(open_loop) / np.linalg.norm(truth[:2]) < 0.85  # open loop carries the loss


def test_an_open_loop_reading_after_feedback_carries_no_coil_field() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=5&noise_a_per_m=0")
    sim.set_runtime("heading_deg", 60.0)
    before = read_field(board).field_a_per_m
    measure_field(board, mode=MeasurementMode.FEEDBACK)
    assert any(board.get_state().dac_codes[:2])
    after = read_field(board).field_a_per_m
    assert board.get_state().dac_codes[:2] == (0, 0)
    assert np.allclose(before, after, atol=0.01)


def test_a_record_of_one_mode_is_refused_for_readings_of_the_other() -> None:
    # PROTOCOL.md R5.1-mode
    record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(0.0, 0.0, 0.0), matrix=((1, 0), (0, 1)),
                               measurement_mode="feedback", calibration_temperature_c=25.0)
    check_mode(record, "feedback")
    with pytest.raises(ModeMismatch) as excinfo:
        check_mode(record, "open_loop")
    text = str(excinfo.value)
    assert "feedback" in text and "open_loop" in text and "\n" not in text


def test_heading_refuses_a_stored_record_made_in_the_other_mode(tmp_path, capsys) -> None:
    nvm = tmp_path / "board.nvm"
    base = f"mock://?profile=typical&seed=11&{SIMULATED_TIME}&nvm_file={nvm}"
    code, _, err = run(capsys, "calibrate", "--port", base, "--stage", "mock", "--db",
                       f"sqlite:///{tmp_path / 'r.db'}", "--out", str(tmp_path / "reports"), "--json", "--open-loop")
    assert code == 0, err
    code, out, err = run(capsys, "heading", "--port", base, "--count", "1", "--json")
    assert code == 2 and out == ""
    line = err.strip()
    assert "\n" not in line and "open_loop" in line and "feedback" in line
    code, out, err = run(capsys, "heading", "--port", base, "--count", "1", "--json", "--open-loop")
    assert code == 0, err
    assert json.loads(out)["mode"] == "open_loop" and json.loads(out)["calibration"] == "board"
    code, out, err = run(capsys, "verify", "--port", base, "--stage", "mock", "--json")
    assert code == 2 and "open_loop" in err and "feedback" in err
    code, out, err = run(capsys, "verify", "--port", base, "--stage", "mock", "--json", "--open-loop")
    assert code == 0, err
    assert json.loads(out)["mode"] == "open_loop"


def test_a_format_1_record_counts_as_open_loop_and_is_refused_in_feedback(tmp_path, capsys) -> None:
    cal = tmp_path / "old.json"
    record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, -2.0, 0.0), matrix=((1, 0), (0, 1)), format=1,
                               field_strength=20.0)
    cal.write_text(json.dumps(record.to_json_dict()))
    code, _, err = run(capsys, "heading", "--port", "mock://?profile=typical", "--cal", str(cal), "--count", "1")
    assert code == 2 and "open_loop" in err and "feedback" in err
    code, out, err = run(capsys, "heading", "--port", "mock://?profile=typical", "--cal", str(cal), "--count", "1",
                         "--open-loop", "--json")
    assert code == 0, err


def test_a_feedback_capture_carries_the_currents_and_fit_and_apply_keep_its_mode(tmp_path, capsys) -> None:
    csv = tmp_path / "cap.csv"
    port = f"mock://?profile=typical&seed=6&temperature_c=40&{SIMULATED_TIME}"
    code, out, err = run(capsys, "capture", "--port", port, "--stage", "mock", "--csv", str(csv), "--json")
    assert code == 0, err
    assert json.loads(out)["mode"] == "feedback"
    lines = csv.read_text().splitlines()
    assert "# measurement_mode: feedback" in lines
    header = next(line for line in lines if not line.startswith("#")).split(",")
    assert {"current_x_ma", "current_y_ma", "temperature_c"} <= set(header)
    code, out, err = run(capsys, "fit", str(csv), "--out", str(tmp_path / "cal.json"), "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["measurement_mode"] == "feedback"
    assert record["calibration_temperature_c"] == pytest.approx(40.0, abs=0.01)
    code, out, err = run(capsys, "apply", str(csv), "--cal", str(tmp_path / "cal.json"), "--json")
    assert code == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    assert max(abs(float(_wrap(r["heading_deg"] - r["reference_heading_deg"]))) for r in rows) < 0.1
    open_csv = tmp_path / "open.csv"
    code, out, err = run(capsys, "capture", "--port", port, "--stage", "mock", "--csv", str(open_csv), "--json",
                         "--open-loop")
    assert code == 0 and json.loads(out)["mode"] == "open_loop"
    assert "current_x_ma" not in open_csv.read_text() and "# measurement_mode: open_loop" in open_csv.read_text()
    code, _, err = run(capsys, "apply", str(open_csv), "--cal", str(tmp_path / "cal.json"))
    assert code == 2 and "feedback" in err and "open_loop" in err


def test_read_heading_reports_its_mode_and_the_coil_currents() -> None:
    board, _ = open_sim("mock://?profile=typical&seed=3&heading_deg=200")
    closed = read_heading(board).as_dict()
    assert closed["mode"] == "feedback" and len(closed["current_ma"]) == 2
    assert math.isclose(closed["heading_deg"], 200.0, abs_tol=15.0)  # uncalibrated: hard iron, dS, beta
    assert read_heading(board, mode=MeasurementMode.OPEN_LOOP).as_dict()["mode"] == "open_loop"
    assert read_heading(board, flip=False).as_dict()["mode"] == "open_loop"


def test_a_feedback_stream_carries_the_currents_and_apply_uses_it(tmp_path, capsys) -> None:
    """The stream holds the currents a reading at rest nulled the field with; every row's field is the
    feedback field, the currents beside it; `apply` of the stream under a feedback calibration gives the
    heading, and an open-loop stream under it is refused."""
    nvm = tmp_path / "b.nvm"
    base = f"mock://?profile=typical&seed=13&{SIMULATED_TIME}&nvm_file={nvm}"
    csv = tmp_path / "cap.csv"
    code, _, err = run(capsys, "capture", "--port", base, "--stage", "mock", "--csv", str(csv), "--json")
    assert code == 0, err
    code, _, err = run(capsys, "fit", str(csv), "--out", str(tmp_path / "cal.json"), "--json")
    assert code == 0, err
    stream = tmp_path / "s.csv"
    port = f"{base}&heading_deg=123&temperature_c=70"
    code, out, err = run(capsys, "stream", "--port", port, "--seconds", "0.3", "--averaging", "4", "--csv",
                         str(stream), "--json")
    assert code == 0, err
    assert json.loads(out)["mode"] == "feedback"
    truth = simulation_for_url("mock://?profile=typical&seed=13&heading_deg=123&temperature_c=70")
    text = stream.read_text().splitlines()
    header = next(line for line in text if not line.startswith("#")).split(",")
    rows = np.array([[float(v) for v in line.split(",")] for line in text[len(text) - 50:]])
    for i, a in enumerate("xy"):
        assert "current_" + a + "_ma" in header
        assert np.mean(rows[:, header.index(f"{a}_field_a_per_m")]) == pytest.approx(
            truth.true_field_at_sensors()[i], abs=0.02)
        assert np.all(np.abs(rows[:, header.index(f"current_{a}_ma")] + truth.true_field_at_sensors()[i] / 22.0)
                      < 0.01)
    code, out, err = run(capsys, "apply", str(stream), "--cal", str(tmp_path / "cal.json"), "--json")
    assert code == 0, err
    headings = np.array([json.loads(line)["heading_deg"] for line in out.splitlines()])
    assert np.max(np.abs(_wrap(headings - 123.0))) < 0.3  # one sample each, averaging 4, at 70 degC
    code, out, err = run(capsys, "stream", "--port", port, "--seconds", "0.2", "--csv", str(stream), "--json",
                         "--open-loop")
    assert code == 0 and json.loads(out)["mode"] == "open_loop"
    code, _, err = run(capsys, "apply", str(stream), "--cal", str(tmp_path / "cal.json"))
    assert code == 2 and "open_loop" in err and "feedback" in err


def test_feedback_on_a_board_without_a_temperature_sensor_uses_the_reported_coil_factor(capsys) -> None:
    board, sim = open_sim("mock://?profile=typical&seed=4&temperature_sensor=false&heading_deg=40")
    r = measure_field(board, mode=MeasurementMode.FEEDBACK)
    assert r.temperature_c is None and r.converged
    assert np.allclose(r.field_a_per_m, sim.true_field_at_sensors()[:2], atol=0.015)
    code, out, err = run(capsys, "heading", "--port", "mock://?profile=typical&seed=4&temperature_sensor=false",
                         "--count", "1", "--json")
    assert code == 0, err
    assert json.loads(out)["mode"] == "feedback"



def test_the_loop_gain_follows_the_bridge_sensitivity_over_temperature() -> None:
    """A still board in a chamber: no current step re-measures the loop gain at -40 degC (the field
    moved by the coil's 0.01 %/K only), yet the gain the loop divides its residual by follows the
    bridge, whose sensitivity is 20 % higher there: the true ratio within its tempco's spread."""
    board, sim = open_sim("mock://?profile=typical&seed=8")
    sim.set_runtime("heading_deg", 30.0)
    measure_field(board, mode=MeasurementMode.FEEDBACK)
    tracker = feedback_tracker(board)
    at_25 = {a: tracker.gain[a] for a in (Axis.X, Axis.Y)}
    sim.set_runtime("temperature_c", -40.0)
    board.clock.sleep(600.0)  # the chamber settles while the host waits
    measure_field(board, mode=MeasurementMode.FEEDBACK)
    for i, a in enumerate((Axis.X, Axis.Y)):
        true_ratio = 1 + sim.params.sensitivity_tempco_pct_per_k[i] / 100 * (-40.0 - 25.0)
        assert true_ratio > 1.15  # the premise: a gain left at its 25 degC value would be this far off
        assert tracker.gain[a] / at_25[a] == pytest.approx(true_ratio, abs=0.035), (a, true_ratio)


@pytest.mark.parametrize("mode", [MeasurementMode.OPEN_LOOP, MeasurementMode.FEEDBACK])
def test_an_idle_spell_in_which_the_temperature_moved_is_not_taken_for_an_upset(mode: MeasurementMode) -> None:
    """The bridge offset drifts up to 3 µV/V per kelvin (`worst`: at the limit): 60 K move it by far more
    than an upset's threshold. A host that waited through it re-takes its reference; nothing flipped
    unprompted in the simulation, so nothing may be flagged."""
    board, sim = open_sim("mock://?profile=worst&seed=3")
    p = sim.params
    drift_a_per_m = abs(p.offset_drift_uv_per_v_per_k[0]) / 1000 * 60.0 / p.sensitivity_mv_per_v_per_ka_per_m[0] * 1000
    assert drift_a_per_m > 10 * UPSET_MIN_A_PER_M  # the premise: the offset moved by an upset's size and more
    sim.set_runtime("heading_deg", 30.0)
    first = measure_field(board, mode=mode)
    assert first.upset == ()
    sim.set_runtime("temperature_c", 85.0)
    board.clock.sleep(600.0)
    for psi in (30.0, 40.0, 50.0):
        sim.set_runtime("heading_deg", psi)
        r = measure_field(board, mode=mode)
        assert r.upset == () and not r.flagged, (psi, r.upset)


def test_a_chamber_run_measures_each_coils_own_tempco_and_the_loop_uses_it() -> None:
    """What the 0.01 %/K leaves (each coil's own tempco, `worst`: at ±0.001 %/K of it) measured in situ:
    the board still in a chamber from -40 to +85 degC, its field through the loop against the earth's,
    which does not drift. Against the simulator's true coil tempcos, and then the field at -40 degC."""
    from benchmarks.temperature import chamber_coil_tempcos, set_temperature
    board, sim = open_sim("mock://?profile=worst&seed=28&axes=xyz&accelerometer=1")
    stage = _Stage(sim)
    found = chamber_coil_tempcos(board, sim, stage)
    true = sim.params.coil_tempco_pct_per_k
    assert sorted(found) == [0, 1, 2]
    for i in range(3):
        assert abs(true[i] - 0.01) > 9e-4  # the premise: the nominal figure is 0.001 %/K off
        assert found[i] == pytest.approx(true[i], abs=2e-4), (i, found[i], true[i])
    stage.move_to(45.0)
    set_temperature(board, sim, -40.0)
    tracker = feedback_tracker(board)
    measured = np.mean([tracker.measure(averaging=64).field_a_per_m for _ in range(4)], axis=0)
    tracker.coil_tempco_pct_per_k = {}  # back to the note's 0.01 %/K for every coil
    nominal = np.mean([tracker.measure(averaging=64).field_a_per_m for _ in range(4)], axis=0)
    truth = np.array(sim.true_field_at_sensors())
    assert np.all(np.abs(measured - truth) / np.abs(truth) < 2.5e-4), (measured, truth)
    assert np.all(np.abs(nominal - truth) / np.abs(truth) > 4.5e-4), (nominal, truth)  # 65 K x 0.001 %/K


def test_coil_tempcos_from_probes_need_field_and_a_temperature_span() -> None:
    t = np.array([-40.0, 0.0, 40.0, 85.0])
    field = np.column_stack([20.0 * (1 + 0.002 / 100 * (t - 25.0)), np.full(4, 1.0)])  # x drifts +0.002 %/K
    x, y = coil_tempcos_from_probes(t, field)
    assert x == pytest.approx(0.01 - 0.002, abs=1e-9)  # the loop read +0.002 %/K: the coil's is 0.008 %/K
    assert y is None  # 1 A/m: too little field to tell
    assert coil_tempcos_from_probes(t[:2] * 0.1, field[:2]) == (None, None)  # 4 K: too little span


def test_heading_with_each_coils_own_tempco_reads_the_true_field_at_minus_40(capsys) -> None:
    """`heading --coil-tempco X,Y`: the figures a chamber run gives (here the simulator's true ones) in
    place of the note's 0.01 %/K; the field through the loop at -40 degC comes out true, where the
    nominal figure leaves the coils' 65 K x 0.001 %/K (`worst`: at the limit)."""
    url = "mock://?profile=worst&seed=28&temperature_c=-40&heading_deg=45"
    sim = simulation_for_url(url)
    truth = np.array(sim.true_field_at_sensors())[:2]
    own = ",".join(f"{c:.6f}" for c in sim.params.coil_tempco_pct_per_k[:2])
    fields = {}
    for name, extra in (("nominal", []), ("own", ["--coil-tempco", own])):
        code, out, err = run(capsys, "heading", "--port", url, "--raw", "--count", "6", "--averaging", "64",
                             "--json", *extra)
        assert code == 0, err
        readings = [json.loads(line) for line in out.splitlines()]
        assert all(r["mode"] == "feedback" for r in readings)
        fields[name] = np.mean([r["field_a_per_m"] for r in readings], axis=0)
    assert readings[0]["coil_tempco_pct_per_k"] == pytest.approx(sim.params.coil_tempco_pct_per_k[:2], abs=1e-6)
    assert np.all(np.abs(fields["own"] - truth) / np.abs(truth) < 2.5e-4), (fields, truth)
    assert np.all(np.abs(fields["nominal"] - truth) / np.abs(truth) > 4.5e-4), (fields, truth)


@pytest.mark.parametrize("argv, said", [
    (["--coil-tempco", "0.01"], "one tempco in %/K per axis (x,y)"),
    (["--coil-tempco", "0.01,nan"], "one tempco in %/K per axis (x,y)"),
    (["--coil-tempco", "0.01,0.5"], "within ±0.1"),
    (["--coil-tempco", "0.01,0.1001"], "within ±0.1"),
    (["--coil-tempco", "0.01,0.01", "--open-loop"], "drop --open-loop / --no-flip, or drop --coil-tempco"),
])
def test_heading_refuses_a_coil_tempco_it_cannot_use(capsys, argv: list[str], said: str) -> None:
    code, out, err = run(capsys, "heading", "--port", "mock://?profile=typical&seed=2", "--count", "1", *argv)
    assert code == 2 and said in err and len(err.strip().splitlines()) == 1, err


def test_the_coil_tempco_option_takes_what_a_calibration_record_may_hold(capsys) -> None:
    """One limit, PROTOCOL.md §5.1's: a record may hold up to ±0.1 %/K, so the option takes 0.1 too."""
    from firmware_protocol.calibration import CalibrationRecord
    CalibrationRecord(model="ELLIPSE", dims=2, offset=(0.0, 0.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                      measurement_mode="feedback", coil_tempco_x_pct_per_k=0.1)  # valid: no exception
    code, out, err = run(capsys, "heading", "--port", "mock://?profile=typical&seed=2", "--raw", "--count", "1",
                         "--json", "--coil-tempco", "0.1,-0.1")
    assert code == 0, err
    assert json.loads(out)["coil_tempco_pct_per_k"] == [0.1, -0.1]


def test_heading_refuses_a_coil_tempco_on_a_board_without_a_temperature_sensor(capsys) -> None:
    code, out, err = run(capsys, "heading", "--port", "mock://?temperature_sensor=false", "--count", "1",
                         "--coil-tempco", "0.01,0.01")
    assert code == 2 and "temperature sensor" in err and len(err.strip().splitlines()) == 1, err


def test_tilted_worst_boards_reach_the_floor_at_minus_40_with_each_coils_own_tempco(monkeypatch) -> None:
    """The Done-when's "tilted boards median <= 1.5x their floor" on three of the `worst` tilted boards
    the benchmark finds furthest from it: with the note's 0.01 %/K for every coil they are above it
    (the coils' own tempcos, at ±0.001 %/K), with the tempcos a chamber run measured they are within
    it. The floor is the same readings inverted with the simulator's true parameters at -40 degC."""
    import benchmarks.temperature as bt
    monkeypatch.setattr(bt, "TEMPERATURES_C", (-40.0,))
    ratios: dict[str, list[float]] = {"feedback": [], "feedback_ramp": []}
    for seed in (4, 18, 28):
        result = bt.tilted_board("worst", seed, variants=("feedback", "feedback_ramp"))
        for variant, per_t in result.items():
            rms, worst, floor = per_t[-40.0]
            ratios[variant].append(rms / floor)
            assert worst <= 0.3, (seed, variant, worst)
    assert np.median(ratios["feedback"]) > 1.5, ratios
    assert np.median(ratios["feedback_ramp"]) <= 1.5, ratios
