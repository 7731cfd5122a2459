"""A simulated GRBL turntable turning a simulated board that runs in another process (`mock --grbl-for`).

The board is reached through its simulator's control endpoint (PROTOCOL.md §8): the Python
simulator's (`compass-bench mock --pty`) or the AVR runner's (`kmz_simavr`), which speak the same
lines. :class:`RemoteBoard` is what :class:`mocks.grbl.GrblSimulator` needs of a board: a clock, an
environment, and ``set_runtime("heading_deg", ...)``, which here becomes ``set heading_deg ANGLE`` on
that endpoint. The table's angle is sent whenever it changes (the server's loop services the
simulated GRBL every few milliseconds while it turns), so a sample the board takes mid-turn sees
the angle of the last update, a few milliseconds old at most; at rest it is exact.
"""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass
from typing import Any

from firmware_protocol.clock import Clock, SystemClock

KEEPALIVE_S = 4.0  # the endpoint closes a connection idle for 10 s ([R8-idle]): a ping well before that
ANSWER_TIMEOUT_S = 5.0


class RemoteBoardError(Exception):
    """The control endpoint could not be reached, closed, or refused a line."""


@dataclass
class _Environment:
    """The part of a simulated board's environment the GRBL simulator touches."""

    heading_motion: Any = None  # continuous motion is local to one process: unused here


class RemoteBoard:
    """A simulator process's board, turned through its control endpoint ``host:port``."""

    def __init__(self, address: str, clock: Clock | None = None, timeout_s: float = ANSWER_TIMEOUT_S) -> None:
        host, sep, port_text = address.rpartition(":")
        if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) <= 65535:
            raise ValueError(f"{address!r}: expected HOST:PORT, the 'control:' line of compass-bench mock "
                             f"or kmz_simavr")
        self.address = address
        self.clock: Clock = clock or SystemClock()
        self.env = _Environment()
        try:
            self._sock = socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout_s)
        except OSError as exc:
            raise RemoteBoardError(f"control endpoint {address}: cannot connect: {exc.strerror or exc}") from None
        self._reader = self._sock.makefile("rb")
        self._last_sent = self.clock.monotonic()
        self._heading: float | None = None
        if self.command("ping") != "ok pong":
            raise RemoteBoardError(f"{address} is not a simulator's control endpoint (no 'ok pong' to ping)")

    def command(self, line: str) -> str:
        """One line to the endpoint, its one answer line."""
        try:
            self._sock.sendall(line.encode("utf-8") + b"\n")
            answer = self._reader.readline().decode("utf-8", "replace").strip()
        except OSError as exc:
            raise RemoteBoardError(f"control endpoint {self.address}: {exc.strerror or exc}") from None
        if not answer:
            raise RemoteBoardError(f"control endpoint {self.address} closed the connection (the simulator ended?)")
        self._last_sent = self.clock.monotonic()
        return answer

    def heading_deg(self) -> float:
        """The board's heading as its simulator has it now."""
        answer = self.command("get heading_deg")
        try:
            value = float(answer.split()[1]) if answer.startswith("ok ") else math.nan
        except (IndexError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            raise RemoteBoardError(f"control endpoint {self.address}: 'get heading_deg' answered {answer!r}")
        return value

    def set_runtime(self, key: str, value: float) -> None:
        """Set an environment key on the remote simulator (only when it changed: the loop calls this often)."""
        if key == "heading_deg":
            if self._heading is not None and abs(value - self._heading) < 1e-9:
                return
            self._heading = value
        answer = self.command(f"set {key} {value:.10g}")
        if not answer.startswith("ok"):
            raise RemoteBoardError(f"control endpoint {self.address}: 'set {key}' answered {answer!r}")

    def keepalive(self) -> None:
        """A ping when the connection has been quiet, so the endpoint does not close it as idle."""
        if self.clock.monotonic() - self._last_sent >= KEEPALIVE_S:
            self.command("ping")

    def close(self) -> None:
        try:
            self._reader.close()
            self._sock.close()
        except OSError:
            pass
