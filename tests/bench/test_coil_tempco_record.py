"""Issue 13's last item as a user meets it: each coil's own tempco measured in a chamber run and stored in the
board's calibration, so the DEFAULT `heading` with the stored calibration keeps `worst` tilted boards at the
noise floor from -40 to +85 degC.

Truth is the simulator's: the true coil tempcos (`mock --describe`) and the noise floor, the same readings
inverted with the board's true parameters at that temperature (the benchmark's floor_tilted).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.algorithms.fit import accel_tilt_from_level, align_heading_3d, align_to_gravity, fit_ellipsoid
from bench.procedures.measure import MeasurementMode, measure_field
from bench.records.calibration import accel_from_pitch_roll, record_from_fit
from benchmarks.temperature import floor_tilted
from tests.conftest import open_sim
from tests.conftest import rms as _rms
from tests.conftest import run_cli as run
from tests.conftest import wrap_deg as _wrap

SEEDS = (4, 18, 28)  # `worst` tilted boards the benchmark finds furthest from the floor with the note's 0.01 %/K
TILT_DEG = 30.0
ATTITUDES = 36
LIMIT_RATIO = 1.5  # the issue's: median RMS heading error within 1.5x the noise floor
# the commands run in process: host and board on one simulated clock (the chamber's settling, the conversions and
# the feedback loop's waits cost no real time; the readings and the truth are the same board's)
SIMULATED_TIME = "simulated_time=true"


def _calibrate_3d_at_25(url: str, seed: int, path) -> None:
    """The tilted calibration at 25 degC in feedback mode, as the benchmark makes it (a 160-attitude tumble,
    the ellipsoid aligned to gravity and to a known heading), saved as a calibration file."""
    board, sim = open_sim(url)
    rng = np.random.default_rng(10_000 + seed)

    def read_at(psi: float, pitch: float, roll: float) -> tuple[np.ndarray, np.ndarray]:
        for key, value in (("heading_deg", psi % 360.0), ("pitch_deg", pitch), ("roll_deg", roll)):
            sim.set_runtime(key, float(value))
        field = measure_field(board, averaging=16, mode=MeasurementMode.FEEDBACK).field_a_per_m
        return np.array(field), np.array(board.read_accel(4).as_tuple())

    level = [read_at(0.0, 0.0, 0.0) for _ in range(10)]
    level_m, level_f = np.array([r[0] for r in level]), np.array([r[1] for r in level])
    tilt = accel_tilt_from_level(level_f)
    cal = [read_at(rng.uniform(0, 360), rng.uniform(-85, 85), rng.uniform(-180, 180)) for _ in range(160)]
    m = np.array([c[0] for c in cal])
    f = np.array([c[1] for c in cal]) @ tilt.T
    aligned, accel_alignment = align_heading_3d(align_to_gravity(fit_ellipsoid(m), m, f), level_m, level_f, 0.0,
                                                accel_tilt=tilt)
    record = record_from_fit(aligned, accel_alignment=accel_alignment, measurement_mode="feedback",
                             calibration_temperature_c=board.read_temperature_c(),
                             board_serial=board.info.serial_number)
    board.close()
    path.write_text(json.dumps(record.to_json_dict()))


def _headings(capsys, url: str, temperature_c: float, attitudes: list, *extra: str) -> tuple[np.ndarray, list]:
    """`heading --count 1 --json` at each attitude and temperature (the port string sets both)."""
    errors, readings = [], []
    for psi, pitch, roll in attitudes:
        code, out, err = run(capsys, "heading", "--port", f"{url}&temperature_c={temperature_c:g}&heading_deg={psi:g}"
                             f"&pitch_deg={pitch:g}&roll_deg={roll:g}", "--count", "1", "--json", *extra)
        assert code == 0, err
        reading = json.loads(out)
        assert reading["mode"] == "feedback" and reading["calibration"] == "board"
        errors.append(reading["heading_deg"] - psi)
        readings.append(reading)
    return _wrap(errors), readings


def _floor(url: str, temperature_c: float, readings: list, attitudes: list, host_tempcos: dict) -> np.ndarray:
    _, sim = open_sim(url)
    m = np.array([r["field_a_per_m"] for r in readings])
    accel = accel_from_pitch_roll(np.array([r["pitch_deg"] for r in readings]),
                                  np.array([r["roll_deg"] for r in readings]))
    truth = np.array([a[0] for a in attitudes])
    return _wrap(floor_tilted(sim, MeasurementMode.FEEDBACK, temperature_c, m, accel, host_tempcos) - truth)


def test_the_default_heading_with_tempcos_from_a_chamber_run_in_the_record_keeps_worst_tilted_boards_true(
        tmp_path, capsys) -> None:
    """Calibrate at 25 degC, store each coil's tempco from a chamber run in the record (`cal coil-tempco
    --chamber mock --stage mock`), then the default `heading` at -40 and +85 degC, tilted within +/-30 deg:
    median RMS <= 1.5x the floor, the stored tempcos within 0.0002 %/K of the true ones. The same boards with
    the note's 0.01 %/K for every coil (`heading --coil-tempco 0.01,0.01,0.01`) exceed 1.5x at -40 degC on at
    least one (the test can fail)."""
    ratios: dict[str, dict[float, list[float]]] = {"record": {-40.0: [], 85.0: []}, "nominal": {-40.0: []}}
    for seed in SEEDS:
        url = (f"mock://?profile=worst&seed={seed}&axes=xyz&accelerometer=1&{SIMULATED_TIME}"
               f"&nvm_file={tmp_path / f'b{seed}.nvm'}")
        cal = tmp_path / f"cal{seed}.json"
        _calibrate_3d_at_25(url, seed, cal)
        code, _, err = run(capsys, "cal", "write", str(cal), "--port", url)
        assert code == 0, err
        code, out, err = run(capsys, "cal", "coil-tempco", "--port", url, "--chamber", "mock", "--stage", "mock",
                             "--json")
        assert code == 0, err
        code, out, err = run(capsys, "cal", "show", "--port", url, "--json")
        stored = json.loads(out)
        code, out, err = run(capsys, "--json", "mock", "--describe", url)
        true = json.loads(out)
        assert stored["format"] == 3 and stored["dims"] == 3
        for axis in "xyz":
            assert abs(true[f"coil_tempco_{axis}_pct_per_k"] - 0.01) > 9e-4  # the premise: `worst`, at the limit
            assert stored[f"coil_tempco_{axis}_pct_per_k"] == pytest.approx(true[f"coil_tempco_{axis}_pct_per_k"],
                                                                           abs=2e-4), (seed, axis)
        host = {i: stored[f"coil_tempco_{a}_pct_per_k"] for i, a in enumerate("xyz")}
        rng = np.random.default_rng(20_000 + seed)
        attitudes = [((k * 360.0 / ATTITUDES + 5.0) % 360.0, round(rng.uniform(-TILT_DEG, TILT_DEG), 2),
                      round(rng.uniform(-TILT_DEG, TILT_DEG), 2)) for k in range(ATTITUDES)]
        for temperature in (-40.0, 85.0):
            errors, readings = _headings(capsys, url, temperature, attitudes)
            assert readings[0]["coil_tempco_source"] == "calibration"
            assert readings[0]["coil_tempco_pct_per_k"] == pytest.approx([host[0], host[1], host[2]], abs=1e-9)
            floor = _floor(url, temperature, readings, attitudes, host)
            ratios["record"][temperature].append(_rms(errors) / _rms(floor))
            if temperature != -40.0:
                continue  # the note's figure is furthest off at -40 degC (65 K from the calibration)
            errors, readings = _headings(capsys, url, temperature, attitudes, "--coil-tempco", "0.01,0.01,0.01")
            floor = _floor(url, temperature, readings, attitudes, {})
            ratios["nominal"][temperature].append(_rms(errors) / _rms(floor))
    for temperature, values in ratios["record"].items():
        assert np.median(values) <= LIMIT_RATIO, (temperature, ratios)
    assert max(max(v) for v in ratios["nominal"].values()) > LIMIT_RATIO, ratios
