"""How far the Cortex-M3's clock falls behind the wall clock under QEMU (issue 33, item 8).

    python benchmarks/qemu_clock.py [--seconds 3]

QEMU's lm3s6965evb counts the firmware's time in SysTick interrupts; when the host is loaded they come
late or not at all and the part's clock (the console's `stats` now_us) runs slow. Printed, one JSON line:
the guest seconds per wall second while idle and while streaming at the minimum period, with QEMU's plain
virtual clock, with the instruction counter at a fixed rate (mcu_harness.ICOUNT, shift=3,sleep=on:
the tests') and auto-tuned (mcu_harness.ICOUNT_AUTO), and the streaming ratios against the plain clock.
The Cortex-M3 tests time nothing, but the conformance transcript's stream (10 samples of a 5 ms stream within
120 ms of wall time) fails once the clock falls below 0.42.
"""

from __future__ import annotations

import argparse
import json
import time

from _common import ROOT  # noqa: F401 - puts the repository on sys.path

from drivers.board import open_board
from tests import mcu_harness


def _guest_s(qemu: mcu_harness.Qemu) -> float:
    stats = dict(zip(*[iter(qemu.console.command("stats").split())] * 2))
    return int(stats["now_us"]) / 1e6


def ratio(qemu: mcu_harness.Qemu, seconds: float, streaming: bool) -> float:
    """Guest seconds per wall second over ``seconds`` of wall time."""
    if not streaming:
        g0, w0 = _guest_s(qemu), time.monotonic()
        time.sleep(seconds)
        return (_guest_s(qemu) - g0) / (time.monotonic() - w0)
    with open_board(qemu.port) as board:
        board.start_stream(flip=True, period_us=0)
        g0, w0 = _guest_s(qemu), time.monotonic()
        while time.monotonic() - w0 < seconds:
            board.stream_frames(0.05)
        g1, w1 = _guest_s(qemu), time.monotonic()
        board.stop_stream()
    return (g1 - g0) / (w1 - w0)


def measure(firmware, qemu_args: tuple[str, ...], seconds: float) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    qemu = mcu_harness.Qemu(firmware / "kmz_lm3s6965.elf", qemu_args=qemu_args)
    try:
        return ratio(qemu, seconds, False), ratio(qemu, seconds, True)
    finally:
        qemu.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    firmware = mcu_harness.build("lm3s6965")
    plain_idle, plain_busy = measure(firmware, (), args.seconds)  # QEMU's default
    fixed_idle, fixed_busy = measure(firmware, mcu_harness.ICOUNT, args.seconds)
    icount_idle, icount_busy = measure(firmware, mcu_harness.ICOUNT_AUTO, args.seconds)
    print(json.dumps({"benchmark": "qemu_clock", "guest_per_wall_idle": round(plain_idle, 3),
                      "guest_per_wall_streaming": round(plain_busy, 3),
                      "icount_fixed_guest_per_wall_idle": round(fixed_idle, 3),
                      "icount_fixed_guest_per_wall_streaming": round(fixed_busy, 3),
                      "icount_guest_per_wall_idle": round(icount_idle, 3),
                      "icount_guest_per_wall_streaming": round(icount_busy, 3),
                      "streaming_icount_fixed_over_plain": round(fixed_busy / plain_busy, 2),
                      "streaming_icount_over_plain": round(icount_busy / plain_busy, 2)}))


if __name__ == "__main__":
    main()
