"""Soak: 10,000 commands to a simulated board whose line loses and corrupts 1 byte in 1000.

Every value the driver accepts is judged against the truth: a twin board with the same
seed and no faults, given the same commands (the faulty one executes each command exactly
once, thanks to retries with the same sequence number and the board's reply cache), so any
difference is a wrong value accepted.

    python benchmarks/soak.py [--commands 10000]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

import mocks  # noqa: E402
from drivers import CompassError, ManualClock, open_board  # noqa: E402
from firmware_protocol.messages import Axis, Polarity  # noqa: E402

mocks.register()
BOARD = "mock://?profile=typical&seed=17"
FAULTS = "&byte_drop_rate=0.001&byte_corrupt_rate=0.001"


def _open(url: str):
    clock = ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    return open_board(url, clock=clock, serial_instance=port)


def command(board, k: int):
    kind = k % 6
    if kind == 0:
        return ("raw", board.read_raw(averaging=4))
    if kind == 1:
        return ("flipped", board.read_flipped(averaging=4))
    if kind == 2:
        return ("temperature", board.read_temperature_c())
    if kind == 3:
        board.set_compensation(Axis.X, (k * 37) % 2000 - 1000)
        return ("state", board.get_state())
    if kind == 4:
        board.flip(Polarity.SET if k % 12 < 6 else Polarity.RESET)
        return ("ping", board.ping(b"soak"[: k % 5]) >= 0)
    return ("state", board.get_state())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--commands", type=int, default=10_000)
    args = parser.parse_args()
    faulty, twin = _open(BOARD + FAULTS), _open(BOARD)
    succeeded = failed = wrong = 0
    retried_before = faulty.transport.stats.retries
    for k in range(args.commands):
        truth = command(twin, k)
        try:
            got = command(faulty, k)
        except CompassError:
            failed += 1
            continue
        succeeded += 1
        if got != truth:
            wrong += 1
    stats = faulty.transport.stats
    sim = faulty.transport.link.serial.simulation
    print(json.dumps({"commands": args.commands, "succeeded": succeeded, "failed": failed,
                      "success_ratio": succeeded / args.commands, "retries": stats.retries - retried_before,
                      "damaged_frames_seen": stats.frame_errors, "bytes_damaged_on_the_line": sim.bytes_damaged,
                      "wrong_values_accepted": wrong}))


if __name__ == "__main__":
    main()
