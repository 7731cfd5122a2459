"""Each microcontroller port streaming at the minimum period it advertises: the period (what the board
answers to STREAM_START with period 0, PROTOCOL.md 4.9) and the share of samples it dropped at it.

    python benchmarks/stream_rate.py [--seconds 20] [--port atmega328p|lm3s6965 ...]

One JSON line a port: {"port", "advertised_min_period_us", "seconds", "samples", "board_sent", "board_dropped",
"dropped_while_streaming", "dropped_at_stop", "drop_rate"}. drop_rate is the share dropped while streaming
(the last frame's dropped_total over the samples taken up to it); STREAM_STOP's reply does not wait for the
line, so the frame being filled when it comes may be dropped too (dropped_at_stop, PROTOCOL.md 4.10). The ports
are built with make (as .ci/run does) and run as the tests run them: the ATmega328P's .hex under kmz_simavr (its
parts modelled at their pins), the Cortex-M3 under QEMU with its instruction counter at a fixed rate
(mcu_harness.ICOUNT: the figure does not depend on the host's load; the tests use the plain clock). A flipped
two-axis stream at period 0.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from _common import ROOT  # noqa: F401 - puts the repository on sys.path

from drivers.board import CompassBoard, open_board
from firmware_protocol import messages as m
from tests.mcu_harness import ICOUNT, Qemu, Simavr, build, stop_and_drain  # the emulators as the tests start them


def _stream(board: CompassBoard, seconds: float) -> dict:
    config = board.start_stream(flip=True, period_us=0)
    frames: list[m.StreamData] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        frames += board.stream_frames(0.05)
    sent, dropped = stop_and_drain(board, frames)
    streamed = frames[-1].first_counter + frames[-1].sample_count if frames else 0  # taken up to the last frame
    while_streaming = frames[-1].dropped_total if frames else 0
    return {"advertised_min_period_us": config.period_us, "seconds": seconds,
            "samples": sum(f.sample_count for f in frames), "board_sent": sent, "board_dropped": dropped,
            "dropped_while_streaming": while_streaming, "dropped_at_stop": dropped - while_streaming,
            "drop_rate": while_streaming / streamed if streamed else None}


def measure(port: str, seconds: float, build_root: Path) -> dict:
    out = build(port, build_root / port)
    machine = Simavr(out) if port == "atmega328p" else Qemu(out / "kmz_lm3s6965.elf", qemu_args=ICOUNT)
    try:
        with open_board(machine.port, timeout_s=2.0) as board:
            return {"port": port, **_stream(board, seconds)}
    finally:
        machine.close()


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
