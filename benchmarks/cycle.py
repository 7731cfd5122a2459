"""Station cycle time against the turntable's physical minimum, both capture modes, two tables.

The board (mock://, paced as a UART at 115200 baud, 0.5 ms conversions) sits on the simulated
GRBL 1.1h (mocks/grbl.py: whole steps, a trapezoid of $110 and $120, status reports with the
position while it moves), both on one injectable clock, so a cycle costs its simulated time
and no wall time. For each table (GRBL's shipped $110=500 deg/min, $120=10 deg/s^2; a fast
one, 90 deg/s and 180 deg/s^2) and each capture mode (continuous: one turn, streaming; steps:
36 stops), three boards go through the station one after another, as on a line (each starts
where the last one left the table).

The physical minimum of a cycle is the table's own time for the angles the calibration truly
needs: one turn (360 deg, rest to rest, at $110/$120) and the moves between the verification
stops in the order the station visits them from the turn's end (so the first board, starting
at 0, pays 22.5 deg more than the next), plus the settling after each stop. The board's own
work at rest (the self-test, the offset, the write, eight verification readings) is not in it:
the ratio shows what that and the host's plan cost.

After each board, a 36-heading check at rest (5, 15, ... 355 deg) in the board's measurement
mode: the calibrated heading error against the noise floor, the same readings inverted with
the simulator's true parameters (benchmarks/temperature.py's floor_level).

One wall-clock run checks the simulated figures: a simulator process (`compass-bench mock
--pty --grbl`, the fast table) and `calibrate` in this process, in real time; it also gives
the host's CPU per stream sample with the simulator in another process.

    python benchmarks/cycle.py [--boards 3] [--no-wall] [--write-doc docs/performance.md]

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

import mocks  # noqa: E402
from bench.cli import main as cli_main  # noqa: E402
from bench.procedures.measure import measure_field  # noqa: E402
from bench.procedures.turn import CaptureKind, plan_turn, verify_order  # noqa: E402
from bench.records.calibration import calibrated_heading_deg  # noqa: E402
from bench.station.limits import load_limits  # noqa: E402
from bench.station.results import ResultsStore  # noqa: E402
from bench.station.station import StationRun, StationSettings  # noqa: E402
from benchmarks.temperature import floor_level  # noqa: E402
from drivers import ManualClock, open_board  # noqa: E402
from drivers.grbl import GrblStage  # noqa: E402
from firmware_protocol.calibration import CalibrationRecord  # noqa: E402
from mocks.grbl import FAST_TABLE, GrblSerial, GrblSimulator  # noqa: E402

mocks.register()

SETTLE_S = 0.05
BOARD = "mock://?profile=typical&seed={seed}&conversion_time_us=500&flip_settle_us=100&line_baud=115200"
TABLES = {"grbl_defaults": {}, "fast": dict(FAST_TABLE)}
CHECK_HEADINGS = [k * 10.0 + 5.0 for k in range(36)]
VERIFY_ANGLES = [22.5 + k * 45.0 for k in range(8)]


def _wrap(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def physical_minimum_s(stage: GrblStage, start_deg: float) -> float:
    """The table's time for one turn from ``start_deg`` and the verification stops from its end, rest to
    rest at $110/$120, plus the settling after each stop."""
    settings = stage.settings
    assert settings is not None
    window = settings.travel_window_deg()
    start, end = plan_turn(start_deg, window)
    total = settings.move_time_s(end - start) + SETTLE_S
    here = end
    for position in verify_order(end, VERIFY_ANGLES, window):
        if abs(position - here) > 1e-9:
            total += settings.move_time_s(position - here) + SETTLE_S
        here = position
    return total


def heading_check(board, sim, stage: GrblStage, grbl: GrblSimulator, mode) -> dict:
    """36 headings at rest: calibrated error and the noise floor (true parameters), RMS, in degrees."""
    stored = board.cal_read()
    if stored is None:
        return {"check_rms_deg": None, "floor_rms_deg": None, "error_over_floor": None}
    held = CalibrationRecord.unpack(stored[1])
    readings, truth = [], []
    for angle in CHECK_HEADINGS:
        stage.move_to(angle)
        readings.append(np.array(measure_field(board, averaging=16, mode=mode).field_a_per_m)[:2])
        truth.append(grbl.physical_deg() % 360.0)
    m, psi = np.array(readings), np.array(truth)
    temperature = board.read_temperature_c() if board.info.temperature else 25.0
    err = _wrap(calibrated_heading_deg(held, m) - psi)
    floor = _wrap(floor_level(sim, mode, temperature, m) - psi)
    return {"check_rms_deg": _rms(err), "check_max_deg": float(np.max(np.abs(err))), "floor_rms_deg": _rms(floor),
            "error_over_floor": _rms(err) / _rms(floor)}


def simulated(table: str, kind: CaptureKind, boards: int) -> dict:
    """``boards`` station cycles on the simulated GRBL with its real timing, on one ManualClock."""
    clock = ManualClock()
    grbl: GrblSimulator | None = None
    stage: GrblStage | None = None
    cycles = []
    for seed in range(1, boards + 1):
        url = BOARD.format(seed=seed)
        port = serial.serial_for_url(url, clock=clock)
        board, sim = open_board(url, clock=clock, serial_instance=port), port.simulation
        if grbl is None:
            grbl = GrblSimulator(sim, settings=TABLES[table])
            clock.sleep(0.1)
            grbl.read_output()
            stage = GrblStage("sim-grbl", clock=clock, serial_instance=GrblSerial(grbl), settle_s=SETTLE_S)
        else:
            grbl.mount(sim)  # the next board in the fixture, the table where the last one left it
        assert stage is not None
        start_deg = stage.position_deg or 0.0
        minimum = physical_minimum_s(stage, start_deg)
        polls0 = stage.status_requests
        t0 = clock.monotonic()
        run = StationRun(board, stage, load_limits(), StationSettings(capture=kind))
        outcome = run.run()
        cycle_s = clock.monotonic() - t0
        polls = stage.status_requests - polls0
        left_at = stage.position_deg
        check = heading_check(board, sim, stage, grbl, run.mode)
        if left_at is not None:
            stage.move_to(left_at)  # back where the station left the table: the next board starts there
        cycles.append({"board": seed, "verdict": outcome.run.verdict.value, "error": outcome.run.error,
                       "start_deg": start_deg, "cycle_s": cycle_s, "physical_minimum_s": minimum,
                       "ratio_to_minimum": cycle_s / minimum, "boards_per_hour": 3600.0 / cycle_s,
                       "status_polls_per_s": polls / cycle_s,
                       "turn": outcome.turn.as_dict() if outcome.turn is not None else None, **check})
        board.close()
    return {"table": table, "capture": kind.value, "cycles": cycles}


def _steady(result: dict) -> dict:
    """The figures of the boards after the first (the line's steady state), and the worst heading check."""
    later = result["cycles"][1:] or result["cycles"]
    mean = lambda key: float(np.mean([c[key] for c in later]))  # noqa: E731
    ratios = [c["error_over_floor"] for c in result["cycles"] if c["error_over_floor"] is not None]
    return {"cycle_s": mean("cycle_s"), "physical_minimum_s": mean("physical_minimum_s"),
            "ratio_to_minimum": mean("ratio_to_minimum"), "boards_per_hour_per_fixture": 3600.0 / mean("cycle_s"),
            "first_board_cycle_s": result["cycles"][0]["cycle_s"],
            "first_board_minimum_s": result["cycles"][0]["physical_minimum_s"],
            "error_over_floor_worst": max(ratios) if ratios else None,
            "check_rms_deg_worst": max((c["check_rms_deg"] for c in result["cycles"] if c["check_rms_deg"]),
                                       default=None),
            "verdicts": [c["verdict"] for c in result["cycles"]]}


def wall_clock_run(workdir: Path) -> dict:
    """One board in real time: a simulator process with the fast table, calibrate in this process."""
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", "--pty", "--grbl", "--grbl-speed", "90",
                             "--grbl-accel", "180", BOARD.format(seed=1).replace("&line_baud=115200", "")],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip()
        proc.stdout.readline()
        grbl = proc.stdout.readline().strip().split(" ", 1)[1]
        argv = ["calibrate", "--port", port, "--stage", f"grbl:{grbl}", "--db", f"sqlite:///{workdir / 'w.sqlite'}",
                "--out", str(workdir / "reports"), "--stage-settle", str(SETTLE_S), "--json", "--capture",
                "continuous"]
        sink = io.StringIO()
        cpu0, start = time.process_time(), time.monotonic()
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(io.StringIO()):
            code = cli_main(argv)
        wall, cpu = time.monotonic() - start, time.process_time() - cpu0
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    runs = [json.loads(line) for line in sink.getvalue().splitlines() if line.startswith("{")]
    store = ResultsStore(f"sqlite:///{workdir / 'w.sqlite'}")
    try:
        csv_text = store.capture_csv(int(runs[-1]["run_id"])) if runs else ""
    finally:
        store.close()
    meta = dict(line[2:].split(": ", 1) for line in csv_text.splitlines() if line.startswith("# ") and ": " in line)
    samples = int(meta.get("samples", 0))
    return {"exit_code": code, "verdict": runs[-1]["verdict"] if runs else None, "wall_s": wall,
            "error": runs[-1].get("error", "") if runs else "",
            "host_cpu_s": cpu, "stream_samples": samples,
            "capture_host_cpu_s_per_sample": float(meta["host_cpu_s_per_sample"]) if samples else None,
            "status_poll_rate_hz": float(meta["status_poll_rate_hz"]) if samples else None,
            "host_cpu_s_per_sample_whole_run": cpu / samples if samples else None}


TABLE_NAMES = {"grbl_defaults": "GRBL defaults ($110=500 → 8.33°/s, $120=10°/s²)", "fast": "fast (90°/s, 180°/s²)"}


def doc_table(simulated: dict) -> str:
    """The cycle table of docs/performance.md, from the simulated runs."""
    lines = ["| table | capture | cycle s (first board) | minimum s (first) | ratio | boards/h/fixture | "
             "heading error / noise floor, worst board |", "|---|---|---|---|---|---|---|"]
    for key, value in simulated.items():
        table, capture = key.split("/")
        sm = value["summary"]
        lines.append(f"| {TABLE_NAMES[table]} | {capture} | {sm['cycle_s']:.1f} ({sm['first_board_cycle_s']:.1f}) | "
                     f"{sm['physical_minimum_s']:.1f} ({sm['first_board_minimum_s']:.1f}) | "
                     f"{sm['ratio_to_minimum']:.2f} | {sm['boards_per_hour_per_fixture']:.1f} | "
                     f"{sm['error_over_floor_worst']:.2f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boards", type=int, default=3, help="boards through the station per table and mode")
    parser.add_argument("--no-wall", action="store_true", help="skip the wall-clock check")
    parser.add_argument("--write-doc", metavar="FILE", help="write the table into FILE's cycle.py section")
    parser.add_argument("--table", choices=tuple(TABLES), action="append", help="only this table (repeatable)")
    parser.add_argument("--capture", choices=("continuous", "steps"), action="append",
                        help="only this capture mode (repeatable)")
    args = parser.parse_args()
    out: dict = {"simulated": {}, "settle_s": SETTLE_S}
    for table in args.table or TABLES:
        for kind in [CaptureKind(k) for k in args.capture or ("continuous", "steps")]:
            result = simulated(table, kind, args.boards)
            summary = _steady(result)
            out["simulated"][f"{table}/{kind.value}"] = {"summary": summary, "cycles": result["cycles"]}
            print(f"{table:14s} {kind.value:10s} cycle {summary['cycle_s']:7.2f} s (first board "
                  f"{summary['first_board_cycle_s']:.2f} s), minimum {summary['physical_minimum_s']:6.2f} s, "
                  f"ratio {summary['ratio_to_minimum']:.3f}, {summary['boards_per_hour_per_fixture']:.1f} boards/h, "
                  f"heading error {summary['error_over_floor_worst']:.2f}x the noise floor", file=sys.stderr)
    if not args.no_wall:
        with tempfile.TemporaryDirectory() as tmp:
            out["wall_clock_fast_continuous"] = wall_clock_run(Path(tmp))
        print(f"wall clock, fast table, continuous: {out['wall_clock_fast_continuous']}", file=sys.stderr)
    if args.write_doc:
        from benchmarks._common import write_doc_section
        write_doc_section(Path(args.write_doc), "cycle.py", doc_table(out["simulated"]))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
