"""Byte-addressed non-volatile memory of the simulated board, optionally kept in a file.

Erased bytes read 0xFF. The file, when given, is rewritten atomically (temporary file
and rename, in the folder of a symbolic link's target) after every change, so a killed
simulator never leaves a torn image. An existing file is taken only if it is an NVM image
(exactly the memory's size, or empty); anything else is refused, never overwritten.
"""

from __future__ import annotations

import os
import stat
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
        self.path = _nvm_path(Path(path), size) if path else None
        self.data = bytearray([ERASED] * size)
        self.bytes_written = 0  # programmed bytes since power-up
        self._cut_countdown: int | None = None
        self.changes = 0  # bumped by every write and erase, so readers can cache what they parsed
        self._mode = 0o666 & ~_umask()
        if self.path is not None and self.path.exists():
            self._mode = stat.S_IMODE(self.path.stat().st_mode)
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
        directory = self.path.parent
        import tempfile  # only a board with an NVM file persists; the in-memory one never loads it
        fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", dir=directory)
        try:
            os.fchmod(fd, self._mode)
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


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _nvm_path(path: Path, size: int) -> Path:
    """The real file behind ``nvm_file``; ValueError for anything that is not (or cannot be) an NVM image."""
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        if not real.parent.is_dir():
            raise ValueError(f"nvm_file={path}: the folder {real.parent} does not exist") from None
        if not os.access(real.parent, os.W_OK | os.X_OK):
            raise ValueError(f"nvm_file={path}: cannot write in the folder {real.parent}: permission denied") from None
        return real
    except OSError as exc:
        raise ValueError(f"nvm_file={path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"nvm_file={path}: not a regular file (a folder, device, FIFO or socket)")
    if st.st_size not in (0, size):
        raise ValueError(f"nvm_file={path}: not an NVM image of this board ({st.st_size} bytes, an image has "
                         f"{size}): refusing to overwrite it")
    return real
