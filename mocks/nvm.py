"""Byte-addressed non-volatile memory of the simulated board, optionally kept in a file.

Erased bytes read 0xFF. The file, when given, is rewritten atomically (temporary file
and rename) after every change, so a killed simulator never leaves a torn image.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

ERASED = 0xFF
WRITE_GRANULARITY = 8  # bytes programmed at once, in aligned units, as on a small flash


class PowerCut(Exception):
    """The simulated supply failed in the middle of programming."""


class Nvm:
    """Erased state 0xFF, programming in aligned 8-byte units, and a power cut at byte N on request.

    ``arm_power_cut(n)`` makes the n-th byte programmed from then on never arrive: the
    bytes before it (in whole units, as the flash programs them) are kept, the rest of
    that write is lost, and PowerCut is raised for the firmware to die on.
    """

    def __init__(self, size: int, path: str | os.PathLike[str] | None = None) -> None:
        self.size = size
        self.path = Path(path) if path else None
        self.data = bytearray([ERASED] * size)
        self.bytes_written = 0  # programmed bytes since power-up
        self._cut_countdown: int | None = None
        self.changes = 0  # bumped by every write and erase, so readers can cache what they parsed
        if self.path is not None and self.path.exists():
            stored = self.path.read_bytes()
            self.data[: min(size, len(stored))] = stored[:size]

    def read(self, offset: int, length: int) -> bytes:
        self._check(offset, length)
        return bytes(self.data[offset:offset + length])

    def arm_power_cut(self, at_byte: int | None) -> None:
        self._cut_countdown = at_byte if at_byte and at_byte > 0 else None

    def write(self, offset: int, data: bytes) -> None:
        self._check(offset, len(data))
        if self._cut_countdown is not None and self._cut_countdown <= len(data):
            kept = self._cut_countdown - 1
            kept -= (offset + kept) % WRITE_GRANULARITY if kept else 0  # a unit in progress is not programmed
            kept = max(kept, 0)
            self.data[offset:offset + kept] = data[:kept]
            self.bytes_written += kept
            self._cut_countdown = None
            self._persist()
            raise PowerCut(f"power lost at byte {offset + kept} of the NVM")
        if self._cut_countdown is not None:
            self._cut_countdown -= len(data)
        self.data[offset:offset + len(data)] = data
        self.bytes_written += len(data)
        self._persist()

    def erase(self, offset: int, length: int) -> None:
        self._check(offset, length)
        self.data[offset:offset + length] = bytes([ERASED] * length)
        self._persist()

    def _check(self, offset: int, length: int) -> None:
        if offset < 0 or length < 0 or offset + length > self.size:
            raise IndexError(f"NVM access {offset}+{length} outside 0..{self.size}")

    def _persist(self) -> None:
        self.changes += 1
        if self.path is None:
            return
        directory = self.path.parent if str(self.path.parent) else Path(".")
        fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", dir=directory)
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(self.data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
