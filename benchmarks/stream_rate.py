"""Each microcontroller port streaming at the minimum period it advertises: the period (what the board
answers to STREAM_START with period 0, PROTOCOL.md 4.9) and the share of samples it dropped at it.

    python benchmarks/stream_rate.py [--seconds 20] [--port atmega328p|lm3s6965 ...]

One JSON line a port: {"port", "advertised_min_period_us", "seconds", "samples", "board_dropped",
"samples_lost", "drop_rate"}. The ports are built with make (as .ci/run does) and run as the tests run
them: the ATmega328P's .hex under kmz_simavr (its parts modelled at their pins), the Cortex-M3 under QEMU.
A flipped two-axis stream, `compass-bench stream --period-us 0 --json`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import ROOT

from tests.mcu_harness import Qemu, Simavr, build  # the emulators as the tests start them


def measure(port: str, seconds: float, build_root: Path) -> dict:
    out = build(port, build_root / port)
    machine = Simavr(out) if port == "atmega328p" else Qemu(out / "kmz_lm3s6965.elf")
    try:
        result = subprocess.run([sys.executable, "-m", "bench.cli", "--json", "stream", "--port", machine.port,
                                 "--period-us", "0", "--seconds", str(seconds)], cwd=ROOT, capture_output=True,
                                text=True, timeout=seconds + 60)
    finally:
        machine.close()
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    if result.returncode != 0 or not lines:
        raise SystemExit(f"stream_rate: {port}: compass-bench stream failed: {result.stderr.strip()}")
    report = json.loads(lines[-1])
    taken = report["board_sent"] + report["board_dropped"]
    return {"port": port, "advertised_min_period_us": report["sample_period_us"], "seconds": report["seconds"],
            "samples": report["samples_received"], "board_dropped": report["board_dropped"],
            "samples_lost": report["samples_lost"], "drop_rate": report["board_dropped"] / taken if taken else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="how long each port streams (default 20)")
    parser.add_argument("--port", action="append", choices=("atmega328p", "lm3s6965"),
                        help="only this port (repeat for more; default both)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="kmz-stream-rate-") as tmp:
        for port in args.port or ["atmega328p", "lm3s6965"]:
            print(json.dumps(measure(port, args.seconds, Path(tmp))), flush=True)


if __name__ == "__main__":
    main()
