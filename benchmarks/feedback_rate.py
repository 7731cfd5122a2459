"""Readings per second, open loop beside feedback (issue 13).

The simulated board on simulated time with its serial output paced as a 115200-baud UART
(``line_baud``), so a reading costs what the conversions and the bytes on the line cost on
a real board (the host's own CPU time is reported apart). Three cases per mode, averaging 16:

- ``static``: the board at rest, back-to-back readings;
- ``turning``: the board turning at 36 deg/s, back-to-back readings;
- ``heading_10hz``: a reading every 0.1 s while the board turns at 36 deg/s (3.6 deg a reading):
  how many bridge readings the tracking loop spends per heading.

    python benchmarks/feedback_rate.py [--readings 300]

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

import mocks  # noqa: E402
from bench.procedures.measure import MeasurementMode, feedback_tracker, measure_field  # noqa: E402
from drivers import ManualClock, open_board  # noqa: E402

mocks.register()

TURN_DEG_PER_S = 36.0


def _case(mode: MeasurementMode, readings: int, turn_deg_per_s: float, interval_s: float) -> dict:
    url = "mock://?profile=typical&seed=4&line_baud=115200"
    clock = ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    board, sim = open_board(url, clock=clock, serial_instance=port), port.simulation
    measure_field(board, mode=mode)  # the loop settles once from zero, as at power-up
    start, cpu0 = clock.monotonic(), time.process_time()
    bridge_readings = 0
    for _ in range(readings):
        sim.set_runtime("heading_deg", (turn_deg_per_s * (clock.monotonic() - start)) % 360.0)
        r = measure_field(board, mode=mode)
        bridge_readings += r.iterations if mode is MeasurementMode.FEEDBACK else 1
        if interval_s:
            clock.sleep(interval_s)
    elapsed = clock.monotonic() - start
    out = {"readings_per_s": readings / elapsed, "bridge_readings_per_reading": bridge_readings / readings,
           "host_cpu_ms_per_reading": (time.process_time() - cpu0) / readings * 1e3}
    if mode is MeasurementMode.FEEDBACK:
        out["tracker_readings"] = feedback_tracker(board).readings
    if interval_s:
        out["busy_fraction"] = (elapsed - readings * interval_s) / elapsed
    return out


def run(readings: int) -> dict:
    result: dict = {"averaging": 16, "line_baud": 115200, "turn_deg_per_s": TURN_DEG_PER_S}
    for mode in (MeasurementMode.OPEN_LOOP, MeasurementMode.FEEDBACK):
        result[mode.value] = {
            "static": _case(mode, readings, 0.0, 0.0),
            "turning": _case(mode, readings, TURN_DEG_PER_S, 0.0),
            "heading_10hz": _case(mode, min(readings, 100), TURN_DEG_PER_S, 0.1),
        }
    for case in ("static", "turning"):
        result[f"{case}_rate_ratio_feedback_to_open_loop"] = (result["feedback"][case]["readings_per_s"]
                                                              / result["open_loop"][case]["readings_per_s"])
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readings", type=int, default=300)
    args = parser.parse_args()
    result = run(max(1, args.readings))
    for mode in ("open_loop", "feedback"):
        for case, r in result[mode].items():
            print(f"{mode:9s} {case:12s} {r['readings_per_s']:7.1f} readings/s, "
                  f"{r['bridge_readings_per_reading']:.2f} bridge readings each, "
                  f"host CPU {r['host_cpu_ms_per_reading']:.2f} ms each", file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
