"""Accuracy benchmark: calibration models side by side on simulated `worst`-profile boards.

For each board it captures calibration data through the real driver (mock://, simulated
time), fits every model, then reads test headings and scores each model's heading error
against the simulator's truth. The noise floor is the error the same test readings give
when inverted with the board's *true* parameters: a model at 1.0x is as good as the
sensor's noise allows. Free-rotation models are scored after alignment on the mean
error over the known-angle points (an ellipse cannot see a constant rotation); the aligned
ellipsoid takes its rotation from gravity and its yaw from 10 level readings at a known
heading, and is scored as it stands.

    python benchmarks/accuracy.py [--boards 200] [--json-only] [--write-doc]

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

import mocks  # noqa: E402
from bench.algorithms.direction import heading_deg  # noqa: E402
from bench.algorithms.fit import (  # noqa: E402
    accel_tilt_from_level,
    align_heading_3d,
    align_to_gravity,
    fit_bidirectional,
    fit_ellipse,
    fit_ellipsoid,
    fit_reference_angle,
)
from bench.algorithms.tilt import tilt_compensated_heading_deg  # noqa: E402
from bench.procedures.measure import read_field  # noqa: E402
from benchmarks._common import ROOT, write_doc_section  # noqa: E402
from drivers import ManualClock, open_board  # noqa: E402

mocks.register()

LEVEL_MODELS = ("uncalibrated", "bidirectional", "ellipse", "reference_angle")
TILT_MODELS = ("uncalibrated", "ellipsoid_symmetric", "ellipsoid_aligned")


def _wrap(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _aligned(err: np.ndarray) -> np.ndarray:
    mean = math.degrees(math.atan2(np.mean(np.sin(np.radians(err))), np.mean(np.cos(np.radians(err)))))
    return _wrap(err - mean)


def _open(url: str):
    clock = ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    return open_board(url, clock=clock, serial_instance=port), port.simulation


def _nominal_matrix(sim) -> np.ndarray:
    """Readings (nominal A/m) = A @ (field at the board): gains and sensor directions, from the truth."""
    p = sim.params
    gains = np.array([p.sensitivity_mv_per_v_per_ka_per_m[i] * p.preamp_gain[i] / (16.0 * 100.0) for i in range(3)])
    return gains[:, None] * np.array(p.sensor_directions)


def _floor_level(sim, m: np.ndarray) -> np.ndarray:
    """Headings of level readings inverted with the true parameters."""
    p = sim.params
    a = _nominal_matrix(sim)[:2]
    w = np.array(p.soft_iron)
    hd = sim.sensor.earth_field_ned()[2]
    aw = a @ w
    rest = m - (a @ np.array(p.hard_iron_a_per_m)) - aw[:, 2] * hd
    horizontal = np.linalg.solve(aw[:, :2], rest.T).T  # (H cos psi, -H sin psi)
    return heading_deg(horizontal[:, 0], horizontal[:, 1])


def _floor_tilted(sim, m: np.ndarray, accel: np.ndarray) -> np.ndarray:
    p = sim.params
    a = _nominal_matrix(sim)
    w = np.array(p.soft_iron)
    b = np.linalg.solve(w, (np.linalg.solve(a, m.T).T - np.array(p.hard_iron_a_per_m)).T).T
    f = accel @ np.linalg.inv(np.array(p.accel_alignment)).T
    return tilt_compensated_heading_deg(b, f)


def level_board(seed: int, cal_points: int = 72, test_points: int = 72) -> dict:
    board, sim = _open(f"mock://?profile=worst&seed={seed}")
    rng = np.random.default_rng(seed)

    def read_at(psi: float) -> np.ndarray:
        sim.set_runtime("heading_deg", float(psi) % 360.0)
        return np.array(read_field(board, averaging=16).field_a_per_m)

    known = np.arange(cal_points) * 360.0 / cal_points
    cal_known = np.array([read_at(psi) for psi in known])
    free_psi = rng.uniform(0, 360, cal_points)
    cal_free = np.array([read_at(psi) for psi in free_psi])
    bidir = fit_bidirectional(read_at(0.0), read_at(180.0))
    ellipse = fit_ellipse(cal_free)
    reference = fit_reference_angle(cal_known, known)
    test_psi = (np.arange(test_points) * 360.0 / test_points + 2.5) % 360.0
    test = np.array([read_at(psi) for psi in test_psi])
    err = {
        "uncalibrated": _wrap(heading_deg(test[:, 0], test[:, 1]) - test_psi),
        "bidirectional": _aligned(_wrap(bidir.heading(test) - test_psi)),
        "ellipse": _aligned(_wrap(ellipse.heading(test) - test_psi)),
        "reference_angle": _wrap(reference.heading(test) - test_psi),
        "floor": _wrap(_floor_level(sim, test) - test_psi),
    }
    return {k: {"rms": _rms(v), "max": float(np.max(np.abs(v)))} for k, v in err.items()}


def tilted_board(seed: int, cal_points: int = 160, test_points: int = 72, test_tilt_deg: float = 30.0) -> dict:
    board, sim = _open(f"mock://?profile=worst&seed={seed}&axes=xyz&accelerometer=1")
    rng = np.random.default_rng(10_000 + seed)

    def read_at(psi: float, pitch: float, roll: float) -> tuple[np.ndarray, np.ndarray]:
        sim.set_runtime("heading_deg", float(psi) % 360.0)
        sim.set_runtime("pitch_deg", float(pitch))
        sim.set_runtime("roll_deg", float(roll))
        b = np.array(read_field(board, averaging=16).field_a_per_m)
        return b, np.array(board.read_accel(4).as_tuple())

    level_readings = [read_at(0, 0, 0) for _ in range(10)]  # level, at the reference heading 0
    level_m = np.array([r[0] for r in level_readings])
    level_f = np.array([r[1] for r in level_readings])
    tilt = accel_tilt_from_level(level_f)
    # a calibration tumble: every heading, pitch and roll (upside down included)
    cal = [read_at(rng.uniform(0, 360), rng.uniform(-85, 85), rng.uniform(-180, 180)) for _ in range(cal_points)]
    m = np.array([c[0] for c in cal])
    f = np.array([c[1] for c in cal]) @ tilt.T
    symmetric = fit_ellipsoid(m)
    aligned, accel_alignment = align_heading_3d(align_to_gravity(symmetric, m, f), level_m, level_f, 0.0,
                                                accel_tilt=tilt)
    test_att = [(rng.uniform(0, 360), rng.uniform(-test_tilt_deg, test_tilt_deg),
                 rng.uniform(-test_tilt_deg, test_tilt_deg)) for _ in range(test_points)]
    readings = [read_at(*att) for att in test_att]
    tm = np.array([r[0] for r in readings])
    tf_raw = np.array([r[1] for r in readings])
    tf = tf_raw @ tilt.T
    truth = np.array([att[0] for att in test_att])
    err = {
        "uncalibrated": _wrap(tilt_compensated_heading_deg(tm, tf) - truth),
        "ellipsoid_symmetric": _aligned(_wrap(tilt_compensated_heading_deg(symmetric.apply(tm), tf) - truth)),
        "ellipsoid_aligned": _wrap(tilt_compensated_heading_deg(aligned.apply(tm), tf_raw @ accel_alignment.T)
                                   - truth),
        "floor": _wrap(_floor_tilted(sim, tm, tf_raw) - truth),
    }
    return {k: {"rms": _rms(v), "max": float(np.max(np.abs(v)))} for k, v in err.items()}


def summarise(results: list[dict], models: tuple[str, ...]) -> dict:
    out = {}
    floors = np.array([r["floor"]["rms"] for r in results])
    out["noise_floor_rms_deg_median"] = float(np.median(floors))
    for model in models:
        rms = np.array([r[model]["rms"] for r in results])
        ratio = rms / floors
        out[model] = {"rms_deg_median": float(np.median(rms)), "max_deg_worst": float(max(r[model]["max"]
                                                                                            for r in results)),
                      "ratio_to_floor_median": float(np.median(ratio)),
                      "ratio_to_floor_p95": float(np.percentile(ratio, 95))}
    return out


def run(boards: int, progress: bool = True) -> dict:
    level, tilted = [], []
    for seed in range(1, boards + 1):
        level.append(level_board(seed))
        tilted.append(tilted_board(seed))
        if progress and seed % 10 == 0:
            print(f"accuracy: {seed}/{boards} boards", file=sys.stderr, flush=True)
    return {"boards": boards, "profile": "worst", "level": summarise(level, LEVEL_MODELS),
            "tilted_30deg": summarise(tilted, TILT_MODELS)}


def table(result: dict) -> str:
    lines = ["| case | model | median RMS (deg) | worst max (deg) | median / floor | p95 / floor |",
             "|---|---|---|---|---|---|"]
    for case, models in (("level", LEVEL_MODELS), ("tilted_30deg", TILT_MODELS)):
        s = result[case]
        lines.append(f"| {case} | noise floor (true parameters) | {s['noise_floor_rms_deg_median']:.4f} | | 1.00 | |")
        for model in models:
            r = s[model]
            lines.append(f"| {case} | {model} | {r['rms_deg_median']:.4f} | {r['max_deg_worst']:.3f} | "
                         f"{r['ratio_to_floor_median']:.2f} | {r['ratio_to_floor_p95']:.2f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boards", type=int, default=200)
    parser.add_argument("--json-only", action="store_true")
    parser.add_argument("--write-doc", action="store_true",
                        help="replace this benchmark's table in docs/accuracy.md (its marked section only)")
    args = parser.parse_args()
    result = run(args.boards, progress=not args.json_only)
    if not args.json_only:
        print(table(result))
    if args.write_doc:
        write_doc_section(ROOT / "docs" / "accuracy.md", "accuracy.py", table(result))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
