"""Temperature benchmark: heading error from -40 to +85 degC, open loop beside feedback (issue 13).

Each simulated board (the `typical` and the `worst` profile, tempcos drawn per axis and coil)
is calibrated at 25 degC in each measurement mode, through the real driver on simulated
time, then scored at -40, -20, 0, 25, 50, 70 and 85 degC at 36 headings: level (x, y) and,
on a three-axis board with an accelerometer, tilted with pitch and roll within +/-30 deg.
Each score is held against the noise floor at that temperature: the same readings inverted
with the board's *true* parameters at that temperature (bridge sensitivity S(T) open loop,
coil field factor k(T) and the host's temperature-corrected k in feedback).

Three ways of measuring: open loop; feedback with a calibration record that holds no coil tempco
(the host uses the note's 0.01 %/K for every coil: a board calibrated without a chamber); and
feedback with each coil's own tempco, measured before the calibration by a chamber run (the board
still at two headings, its field through the loop at -40..+85 degC against the earth's, which does
not drift; bench.station.chamber.chamber_run) and carried by the calibration record (format 3). Both
feedback variants set the loop from the record with ``use_coil_tempcos``, as the default
`heading` with the board's stored calibration does.

    python benchmarks/temperature.py [--boards 50] [--json-only] [--write-doc]

``--boards`` is per profile (the issue's figure, 50, is the default). The last line printed
is one JSON object with every figure. ``--write-doc`` puts the table into docs/accuracy.md between
this benchmark's markers and touches nothing else of the file (the prose around it is written by hand).
"""

from __future__ import annotations

import argparse
import json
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
    fit_ellipsoid,
    fit_reference_angle,
)
from bench.algorithms.kmz52 import COIL_TEMPCO_PCT_PER_K  # noqa: E402
from bench.algorithms.tilt import tilt_compensated_heading_deg  # noqa: E402
from bench.procedures.capture import capture_turntable  # noqa: E402
from bench.procedures.measure import (  # noqa: E402
    MeasurementMode,
    coil_factor_at_a_per_m_per_ma,
    feedback_tracker,
    measure_field,
    read_field,
    use_coil_tempcos,
)
from bench.records.calibration import calibrated_heading_deg, record_from_fit  # noqa: E402
from bench.station.chamber import SOAK_S, SimulationChamber, chamber_run  # noqa: E402
from benchmarks._common import ROOT, write_doc_section  # noqa: E402
from drivers import ManualClock, open_board  # noqa: E402
from mocks.stage import SimulatedStage  # noqa: E402

mocks.register()

TEMPERATURES_C = (-40.0, -20.0, 0.0, 25.0, 50.0, 70.0, 85.0)
# How the host measures: open loop, feedback with the note's 0.01 %/K for every coil, and feedback
# with each coil's own tempco measured beforehand in the chamber (bench.station.chamber; the earth's field as
# reference)
VARIANTS = ("open_loop", "feedback", "feedback_ramp")
MODE_OF = {"open_loop": MeasurementMode.OPEN_LOOP, "feedback": MeasurementMode.FEEDBACK,
           "feedback_ramp": MeasurementMode.FEEDBACK}
HEADINGS = 36
TILT_DEG = 30.0
MODE_LABELS = {"open_loop": "open loop", "feedback": "feedback, record without coil tempcos (0.01 %/K)",
               "feedback_ramp": "feedback, record with chamber-run coil tempcos"}


def _wrap(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _open(url: str):
    clock = ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    return open_board(url, clock=clock, serial_instance=port), port.simulation


def _measure(board, mode: MeasurementMode, averaging: int) -> np.ndarray:
    if mode is MeasurementMode.FEEDBACK:
        return np.array(measure_field(board, averaging=averaging, mode=mode).field_a_per_m)
    return np.array(read_field(board, averaging=averaging).field_a_per_m)


CHAMBER_STEP_S = SOAK_S  # a climate chamber takes minutes to settle at a new temperature (simulated time)


def set_temperature(board, sim, temperature_c: float) -> None:
    """The chamber reaches the temperature while the host waits; its next temperature reading sees it."""
    chamber = SimulationChamber(sim, board.clock, soak_s=CHAMBER_STEP_S)
    chamber.set_temperature_c(temperature_c)
    chamber.wait_settled()


def reading_matrix(sim, mode: MeasurementMode, temperature_c: float, host_tempcos: dict | None = None
                   ) -> np.ndarray:
    """Readings (A/m as the host reports them) = A @ (field at the board), from the truth at a temperature
    (feedback: ``host_tempcos`` the coil tempcos the host corrects with, {axis index: %/K}; else 0.01 %/K)."""
    p = sim.params
    dt = temperature_c - 25.0
    if mode is MeasurementMode.FEEDBACK:
        measured_t = round(temperature_c * 1000) / 1000  # the board's sensor reports millidegrees
        host = host_tempcos or {}
        gains = np.array([coil_factor_at_a_per_m_per_ma(p.coil_field_factor_a_per_m_per_ma[i], measured_t,
                                                        host.get(i, COIL_TEMPCO_PCT_PER_K))
                          / (p.coil_field_factor_a_per_m_per_ma[i] * (1 + p.coil_tempco_pct_per_k[i] / 100 * dt))
                          if p.coil_field_factor_a_per_m_per_ma[i] > 0 else 1.0 for i in range(3)])
    else:
        gains = np.array([p.sensitivity_mv_per_v_per_ka_per_m[i] * (1 + p.sensitivity_tempco_pct_per_k[i] / 100 * dt)
                          * sim.env.sensitivity_scale * p.preamp_gain[i] / (16.0 * 100.0) for i in range(3)])
    return gains[:, None] * np.array(p.sensor_directions)


def floor_level(sim, mode: MeasurementMode, temperature_c: float, m: np.ndarray, host_tempcos: dict | None = None
                ) -> np.ndarray:
    """Headings of level readings inverted with the true parameters at that temperature."""
    p = sim.params
    a = reading_matrix(sim, mode, temperature_c, host_tempcos)[:2]
    aw = a @ np.array(p.soft_iron)
    rest = m - (a @ np.array(p.hard_iron_a_per_m)) - aw[:, 2] * sim.sensor.earth_field_ned()[2]
    horizontal = np.linalg.solve(aw[:, :2], rest.T).T  # (H cos psi, -H sin psi)
    return heading_deg(horizontal[:, 0], horizontal[:, 1])


def floor_tilted(sim, mode: MeasurementMode, temperature_c: float, m: np.ndarray, accel: np.ndarray,
                 host_tempcos: dict | None = None) -> np.ndarray:
    p = sim.params
    a = reading_matrix(sim, mode, temperature_c, host_tempcos)
    b = np.linalg.solve(np.array(p.soft_iron), (np.linalg.solve(a, m.T).T - np.array(p.hard_iron_a_per_m)).T).T
    f = accel @ np.linalg.inv(np.array(p.accel_alignment)).T
    return tilt_compensated_heading_deg(b, f)


def chamber_coil_tempcos(board, sim, stage: SimulatedStage) -> dict:
    """Each coil's own tempco, {axis index: %/K}, from the library's chamber run before the calibration
    (bench.station.chamber.chamber_run: the board still at two headings, its field through the loop at -40..+85
    degC, the earth's field the reference); the board's feedback loop uses them from then on."""
    result = chamber_run(board, SimulationChamber(sim, board.clock, soak_s=CHAMBER_STEP_S), stage)
    found = result.measured()
    feedback_tracker(board).coil_tempco_pct_per_k = found
    return {int(a): c for a, c in found.items()}


AXIS_NAMES = "xyz"


def _in_record(host_tempcos: dict, dims: int) -> dict | None:
    """The chamber run's tempcos as the record takes them ({'x': %/K, ...}; a level record has no z)."""
    return {AXIS_NAMES[i]: c for i, c in host_tempcos.items() if i < dims} or None


def _loop_from_record(board, record) -> dict:
    """The board's feedback loop converts with the record's coil tempcos from now on, as the default `heading`
    with the stored calibration does; {axis index: %/K} for the floor (empty: the note's 0.01 %/K)."""
    use_coil_tempcos(board, record)
    return {AXIS_NAMES.index(a): c for a, c in record.measured_coil_tempcos().items()}


def _open_for(variant: str, url: str):
    """The board and simulation for one variant; ``feedback_ramp`` after its chamber run ({} otherwise)."""
    board, sim = _open(url)
    stage = SimulatedStage(sim)
    host_tempcos = chamber_coil_tempcos(board, sim, stage) if variant == "feedback_ramp" else {}
    return board, sim, stage, host_tempcos


def level_board(profile: str, seed: int, averaging: int = 16, variants: tuple[str, ...] = VARIANTS) -> dict:
    """{variant: {temperature: (rms, max, floor rms)}} for one level board."""
    out: dict = {}
    for variant in variants:
        mode = MODE_OF[variant]
        board, sim, stage, host_tempcos = _open_for(variant, f"mock://?profile={profile}&seed={seed}")
        angles = [k * 360.0 / HEADINGS for k in range(HEADINGS)]
        capture = capture_turntable(board, stage, angles, averaging=averaging, mode=mode)
        fit = fit_reference_angle(capture.field_array()[:, :2], capture.heading_deg, flags=capture.flagged)
        record = record_from_fit(fit, measurement_mode=mode.value, calibration_temperature_c=25.0,
                                 coil_tempco_pct_per_k=_in_record(host_tempcos, 2))
        host_tempcos = _loop_from_record(board, record)
        test_psi = (np.arange(HEADINGS) * 360.0 / HEADINGS + 5.0) % 360.0
        per_t = {}
        for t in TEMPERATURES_C:
            set_temperature(board, sim, t)
            m = []
            for psi in test_psi:
                stage.move_to(psi)
                m.append(_measure(board, mode, averaging)[:2])
            m_a = np.array(m)
            err = _wrap(calibrated_heading_deg(record, m_a) - test_psi)
            floor = _wrap(floor_level(sim, mode, t, m_a, host_tempcos) - test_psi)
            per_t[t] = (_rms(err), float(np.max(np.abs(err))), _rms(floor))
        out[variant] = per_t
    return out


def tilted_board(profile: str, seed: int, averaging: int = 16, cal_points: int = 160,
                 variants: tuple[str, ...] = VARIANTS) -> dict:
    """The same for a three-axis board with an accelerometer, scored tilted within +/-30 deg."""
    out: dict = {}
    for variant in variants:
        mode = MODE_OF[variant]
        board, sim, stage, host_tempcos = _open_for(variant,
                                                    f"mock://?profile={profile}&seed={seed}&axes=xyz&accelerometer=1")
        rng = np.random.default_rng(10_000 + seed)

        def read_at(psi: float, pitch: float, roll: float, stage: SimulatedStage = stage, board=board,
                    mode: MeasurementMode = mode) -> tuple[np.ndarray, np.ndarray]:
            stage.move_to(psi, pitch, roll)
            return _measure(board, mode, averaging), np.array(board.read_accel(4).as_tuple())

        level = [read_at(0.0, 0.0, 0.0) for _ in range(10)]
        level_m, level_f = np.array([r[0] for r in level]), np.array([r[1] for r in level])
        tilt = accel_tilt_from_level(level_f)
        cal = [read_at(rng.uniform(0, 360), rng.uniform(-85, 85), rng.uniform(-180, 180)) for _ in range(cal_points)]
        m = np.array([c[0] for c in cal])
        f = np.array([c[1] for c in cal]) @ tilt.T
        symmetric = fit_ellipsoid(m)
        aligned, accel_alignment = align_heading_3d(align_to_gravity(symmetric, m, f), level_m, level_f, 0.0,
                                                    accel_tilt=tilt)
        record = record_from_fit(aligned, accel_alignment=accel_alignment, measurement_mode=mode.value,
                                 calibration_temperature_c=25.0, coil_tempco_pct_per_k=_in_record(host_tempcos, 3))
        host_tempcos = _loop_from_record(board, record)
        attitudes = [((k * 360.0 / HEADINGS + 5.0) % 360.0, rng.uniform(-TILT_DEG, TILT_DEG),
                      rng.uniform(-TILT_DEG, TILT_DEG)) for k in range(HEADINGS)]
        truth = np.array([a[0] for a in attitudes])
        per_t = {}
        for t in TEMPERATURES_C:
            set_temperature(board, sim, t)
            readings = [read_at(*a) for a in attitudes]
            tm = np.array([r[0] for r in readings])
            tf = np.array([r[1] for r in readings])
            err = _wrap(calibrated_heading_deg(record, tm, tf) - truth)
            floor = _wrap(floor_tilted(sim, mode, t, tm, tf, host_tempcos) - truth)
            per_t[t] = (_rms(err), float(np.max(np.abs(err))), _rms(floor))
        out[variant] = per_t
    return out


def summarise(results: list[dict]) -> dict:
    """Per mode and temperature: median and p95 of RMS / floor over boards, worst error, median RMS."""
    out: dict = {}
    for variant in results[0]:
        rows = {}
        for t in TEMPERATURES_C:
            cells = np.array([r[variant][t] for r in results])
            ratio = cells[:, 0] / cells[:, 2]
            rows[f"{t:g}"] = {"rms_deg_median": float(np.median(cells[:, 0])),
                              "floor_rms_deg_median": float(np.median(cells[:, 2])),
                              "ratio_to_floor_median": float(np.median(ratio)),
                              "ratio_to_floor_p95": float(np.percentile(ratio, 95)),
                              "max_deg_worst": float(np.max(cells[:, 1]))}
        out[variant] = rows
    return out


PROFILES = ("typical", "worst")


def run(boards: int, progress: bool = True, tilted: bool = True, profiles: tuple[str, ...] = PROFILES) -> dict:
    result: dict = {"boards_per_profile": boards, "averaging": 16, "headings": HEADINGS,
                    "temperatures_c": list(TEMPERATURES_C), "calibrated_at_c": 25.0}
    for profile in profiles:
        level, tilt = [], []
        for seed in range(1, boards + 1):
            level.append(level_board(profile, seed))
            if tilted:
                tilt.append(tilted_board(profile, seed))
            if progress and seed % 5 == 0:
                print(f"temperature: {profile} {seed}/{boards} boards", file=sys.stderr, flush=True)
        result[f"{profile}_level"] = summarise(level)
        if tilted:
            result[f"{profile}_tilted_30deg"] = summarise(tilt)
    return result


def table(result: dict) -> str:
    temps = [f"{t:g}" for t in result["temperatures_c"]]
    lines = ["| case | mode | " + " | ".join(f"{t} °C" for t in temps) + " |",
             "|---|---|" + "---|" * len(temps)]
    for case in [k for k in result if k.endswith("_level") or k.endswith("_tilted_30deg")]:
        profile, _, how = case.partition("_")
        label = f"{profile}, " + ("level" if how == "level" else f"tilted ±{TILT_DEG:g}°")
        for mode in result[case]:
            rows = result[case][mode]
            cells = [f"{rows[t]['ratio_to_floor_median']:.2f}× / {rows[t]['max_deg_worst']:.3f}°" for t in temps]
            lines.append(f"| {label} | {MODE_LABELS.get(mode, mode)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boards", type=int, default=50, help="boards per profile (default 50, the issue's)")
    parser.add_argument("--no-tilt", action="store_true", help="level boards only")
    parser.add_argument("--profile", choices=PROFILES, action="append",
                        help="only this profile (repeatable; default both): two processes on two cores")
    parser.add_argument("--json-only", action="store_true")
    parser.add_argument("--write-doc", action="store_true",
                        help="replace this benchmark's table in docs/accuracy.md (its marked section only)")
    args = parser.parse_args()
    if args.boards < 1:
        parser.error("--boards must be 1 or more")
    result = run(args.boards, progress=not args.json_only, tilted=not args.no_tilt,
                 profiles=tuple(args.profile or PROFILES))
    if not args.json_only:
        print(table(result))
    if args.write_doc:
        write_doc_section(ROOT / "docs" / "accuracy.md", "temperature.py", table(result))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
