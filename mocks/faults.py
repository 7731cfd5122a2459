"""The faults a simulated board is configured with, as one plan: lost and damaged bytes, stalls, brown-outs.

They draw from a random stream of their own (seeded from the board's seed), so turning a fault on
moves no other figure of the simulation, and a faulted board and its clean twin read the same.
"""

from __future__ import annotations

import numpy as np

from .config_types import MockConfig


class FaultPlan:
    """What goes wrong on this board's line and supply, and how often (keys byte_drop_rate, byte_corrupt_rate,
    stall_ms, reset_every, hang_after)."""

    def __init__(self, config: MockConfig) -> None:
        self.rng = np.random.default_rng([config["seed"], 0xFA17])
        self.byte_drop_rate = float(config["byte_drop_rate"])
        self.byte_corrupt_rate = float(config["byte_corrupt_rate"])
        self.stall_s = float(config["stall_ms"]) / 1000.0
        self.reset_every = int(config["reset_every"])
        self.hang_after = int(config["hang_after"])
        self.bytes_damaged = 0

    def damage(self, data: bytes) -> bytes:
        """The serial line's faults on ``data``: bits flipped, then bytes lost."""
        if not (self.byte_drop_rate or self.byte_corrupt_rate) or not data:
            return data
        arr = np.frombuffer(data, dtype=np.uint8).copy()
        if self.byte_corrupt_rate:
            hit = self.rng.random(len(arr)) < self.byte_corrupt_rate
            if hit.any():
                arr[hit] ^= (1 << self.rng.integers(0, 8, int(hit.sum()))).astype(np.uint8)
                self.bytes_damaged += int(hit.sum())
        if self.byte_drop_rate:
            keep = self.rng.random(len(arr)) >= self.byte_drop_rate
            self.bytes_damaged += int((~keep).sum())
            arr = arr[keep]
        return arr.tobytes()

    def brown_out_after(self, commands: int) -> bool:
        """True when the board browns out right after its ``commands``-th command (reset_every)."""
        return bool(self.reset_every) and commands % self.reset_every == 0

    def hangs_at(self, commands: int) -> bool:
        """True when the firmware hangs at its ``commands``-th command instead of answering it (hang_after)."""
        return bool(self.hang_after) and commands == self.hang_after
