"""An smbus2-like bus whose one target is the C firmware's register file (firmware_protocol/c/host/i2c_bridge.c),
so the host's own I2C transport drives the C code: the conformance transcripts replay over it."""

from __future__ import annotations

import ctypes
import errno
import subprocess
from pathlib import Path
from typing import Any

I2C_M_RD = 0x0001


class BridgeBus:
    def __init__(self, program: Path) -> None:
        self.proc = subprocess.Popen([str(program)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     bufsize=1)
        ready = self._line()
        assert ready.startswith("ready"), ready
        self.address = int(ready.split()[1], 16)

    def _line(self) -> str:
        assert self.proc.stdout is not None
        return self.proc.stdout.readline().strip()

    def _ask(self, line: str) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self._line()

    def i2c_rdwr(self, *msgs: Any) -> None:
        if any(msg.addr != self.address for msg in msgs):
            raise OSError(errno.EREMOTEIO, "Remote I/O error (no device at that address)")
        if len(msgs) == 1 and not msgs[0].flags & I2C_M_RD:
            if self._ask("W " + bytes(msgs[0]).hex()) != "A":
                raise OSError(errno.EREMOTEIO, "Remote I/O error (NACK)")
            return
        reg = bytes(msgs[0])[0]
        answer = self._ask(f"R {reg:02x} {msgs[1].len}")
        if not answer.startswith("D "):
            raise OSError(errno.EREMOTEIO, "Remote I/O error (NACK)")
        data = bytes.fromhex(answer[2:])
        ctypes.memmove(msgs[1].buf, data, len(data))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)
