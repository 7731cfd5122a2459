"""Differential soak: a simulated board under faults against its fault-free twin.

Two simulated boards with the same seed get the same commands; one sits behind a faulty link
(serial: lost and corrupted bytes, stalls; I2C: NACKs and flipped bits) and resets itself every
few commands. Every value the driver accepts from the faulty board is compared with the twin's:
any difference is a wrong value accepted. The mix holds every command kind, ``identify()`` and a
short stream. ``profile=ideal`` has no noise, so a board that reset (its noise generator is seeded
by the boot counter) still reads what its twin reads.

    python benchmarks/soak.py [--commands 100000] [--link serial|i2c|both]

prints one JSON line per link and scenario: ``combined`` (every fault at once, resets every 7
commands) must have 0 wrong values; ``moderate`` (1e-3 drops and corruption, resets every 50)
must have a success ratio of at least 0.99.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

import mocks  # noqa: E402
from drivers import CompassBoard, CompassError, ManualClock, open_board  # noqa: E402
from firmware_protocol.messages import Axis, Polarity  # noqa: E402

mocks.register()
BOARD = "mock://?profile=ideal&seed=17&heading_deg=37&axes=xyz&accelerometer=true"
SCENARIOS: dict[str, dict[str, str]] = {
    "combined": {"serial": "&byte_drop_rate=0.003&byte_corrupt_rate=0.003&stall_ms=30&reset_every=7",
                 "i2c": "&nack_rate=0.01&bit_flip_rate=0.0005&reset_every=7"},
    "moderate": {"serial": "&byte_drop_rate=0.001&byte_corrupt_rate=0.001&reset_every=50",
                 "i2c": "&nack_rate=0.001&bit_flip_rate=0.0001&reset_every=50"},
}
KINDS = 10


def open_sim(url: str, link: str) -> CompassBoard:
    clock = ManualClock()
    if link == "i2c":
        from mocks.i2c import bus_for_url
        i2c_url = "mock-i2c://" + url.split("://", 1)[1]
        bus, _ = bus_for_url(i2c_url, clock=clock)
        return open_board(i2c_url, clock=clock, i2c_bus=bus)
    return open_board(url, clock=clock, serial_instance=serial.serial_for_url(url, clock=clock))


def _identity(board: CompassBoard) -> dict[str, Any]:
    info = board.identify().as_dict()
    info.pop("boot_counter")  # the faulty board rebooted: its counter differs, by design
    return info


def _stream(board: CompassBoard) -> tuple[Any, ...]:
    """A short stream: the distinct samples received (samples lost to faults are not wrong values)."""
    board.start_stream([Axis.X, Axis.Y], flip=True, averaging=1, period_us=2000)
    samples: set[tuple[Any, ...]] = set()
    try:
        for _ in range(3):
            for frame in board.stream_frames(0.01):
                for levels, centi_c in frame.samples():
                    samples.add((*levels, centi_c))
    finally:
        board.stop_stream()
    return tuple(sorted(samples))


def command(board: CompassBoard, k: int) -> tuple[str, Any]:
    kind = k % KINDS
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
        board.flip(Polarity.SET if k % 20 < 10 else Polarity.RESET)
        return ("raw after flip", board.read_raw(averaging=2))
    if kind == 5:
        return ("identify", _identity(board))
    if kind == 6:
        board.set_compensation(Axis.Y, (k * 53) % 1600 - 800)
        return ("raw with compensation", board.read_raw(averaging=2))
    if kind == 7:
        return ("accel", board.read_accel(averaging=2))
    if kind == 8:
        return ("ping", board.ping(b"soak"[: k % 5]) >= 0)
    return ("state", board.get_state())


def _resync(board: CompassBoard, run: Any) -> None:
    """A failed command may have left the faulty board's state unlike its twin's (a stream still
    running, a current not set): repeat it until it goes through, so later comparisons are fair."""
    for _ in range(10):
        try:
            if board._streaming or board.get_state().streaming:
                board.stop_stream()
            run(board)
            return
        except CompassError:
            continue


@dataclass
class SoakResult:
    link: str
    scenario: str
    commands: int
    succeeded: int
    failed: int
    wrong: int
    resets_detected: int
    first_wrong: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"link": self.link, "scenario": self.scenario, "commands": self.commands,
                "succeeded": self.succeeded, "failed": self.failed, "success_ratio": self.succeeded / self.commands,
                "wrong_values_accepted": self.wrong, "resets_detected": self.resets_detected,
                "first_wrong": self.first_wrong}


def soak(commands: int, link: str = "serial", scenario: str = "combined", board_url: str = BOARD,
         stream_every: int = 97) -> SoakResult:
    faulty = open_sim(board_url + SCENARIOS[scenario][link], link)
    twin = open_sim(board_url, link)
    result = SoakResult(link, scenario, commands, 0, 0, 0, 0)
    for k in range(commands):
        if stream_every and k % stream_every == stream_every - 1:
            kind, run = "stream", _stream
        else:
            kind, run = "command", lambda b, k=k: command(b, k)
        truth = run(twin)
        try:
            got = run(faulty)
        except CompassError:
            result.failed += 1
            _resync(faulty, run)
            continue
        result.succeeded += 1
        if kind == "stream":
            wrong = not set(got) <= set(truth)
        else:
            wrong = got != truth
        if wrong:
            result.wrong += 1
            if not result.first_wrong:
                result.first_wrong = f"command {k}: {got!r} != {truth!r}"[:400]
    result.resets_detected = faulty.resets_detected
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--commands", type=int, default=100_000)
    parser.add_argument("--link", choices=("serial", "i2c", "both"), default="both")
    parser.add_argument("--scenario", choices=(*SCENARIOS, "all"), default="all")
    args = parser.parse_args()
    links = ("serial", "i2c") if args.link == "both" else (args.link,)
    scenarios = tuple(SCENARIOS) if args.scenario == "all" else (args.scenario,)
    for link in links:
        for scenario in scenarios:
            print(json.dumps(soak(args.commands, link, scenario).as_dict()), flush=True)


if __name__ == "__main__":
    main()
