"""I2C over TCP (PROTOCOL.md §7.7): an smbus2-like bus whose transfers travel as text lines over a socket.

A board's register file served on a TCP port (the C firmware's host build ``kmz_i2c_bridge`` does, or a
bus adapter on another machine) is opened with ``i2c-tcp://HOST:PORT[?address=0x2c]``. This module only
moves register transfers: one line out, one line back, each with a deadline. The I2C link above it
(drivers.i2c_link.I2CLink) checks PEC and CRC-16 and retries NACKs, exactly as on /dev/i2c-N.
"""

from __future__ import annotations

import ctypes
import errno
import socket
import urllib.parse
from typing import Any

from firmware_protocol import registers as r

from .errors import CompassTimeoutError, LinkError, PortNotFoundError, PortSpecError
from .i2c_link import parse_address

SCHEME = "i2c-tcp"
GREETING = "kmz-i2c 1"
CONNECT_TIMEOUT_S = 3.0
REPLY_TIMEOUT_S = 2.0  # one transfer's answer; a bridge answers in well under a millisecond
I2C_M_RD = 0x0001  # smbus2's read flag
MAX_LINE_BYTES = 4096


def parse_i2c_tcp_port(port: str) -> tuple[str, int, int]:
    """``i2c-tcp://HOST:PORT[?address=ADDR]`` to (host, port, address); ADDR defaults to 0x2C.

    Raises:
        PortSpecError: not that form, no port number, or a bad address.
    """
    form = "expected i2c-tcp://HOST:PORT or i2c-tcp://HOST:PORT?address=0x2c"
    try:
        parts = urllib.parse.urlsplit(port)
        number = parts.port
    except ValueError as exc:
        raise PortSpecError(f"{form} ({exc})", port=port) from None
    if parts.scheme.lower() != SCHEME or not parts.hostname or number is None:
        raise PortSpecError(form, port=port)
    if parts.path not in ("", "/") or parts.fragment:
        raise PortSpecError(f"{form}: no path", port=port)
    address = r.DEFAULT_ADDRESS
    for item in filter(None, parts.query.split("&")):
        key, _, value = item.partition("=")
        if key != "address" or not value:
            raise PortSpecError(f"unknown option {item!r}: {form}", port=port)
        address = parse_address(value, port)
    return parts.hostname, number, address


class TcpI2CBus:
    """Transfers to an I2C-over-TCP server, in smbus2's ``i2c_rdwr`` form (what I2CLink calls).

    A NACK is raised as smbus2 raises it (OSError EREMOTEIO), so the link above retries it; a silent
    server is a CompassTimeoutError, a broken connection a LinkError.
    """

    def __init__(self, host: str, port_number: int, *, port: str,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, reply_timeout_s: float = REPLY_TIMEOUT_S) -> None:
        self.port = port
        self.reply_timeout_s = reply_timeout_s
        self._buffer = b""
        try:
            self.sock = socket.create_connection((host, port_number), timeout=connect_timeout_s)
        except ConnectionRefusedError:
            raise PortNotFoundError(f"nothing listens on {host}:{port_number} (is the board's I2C bridge "
                                    f"running? the C host build prints its port string)", port=port) from None
        except TimeoutError:
            raise CompassTimeoutError(f"no connection to {host}:{port_number} within {connect_timeout_s:g} s",
                                      port=port) from None
        except OSError as exc:
            raise LinkError(f"cannot connect to {host}:{port_number}: {exc.strerror or exc}", port=port) from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            greeting = self._line("the greeting")
        except BaseException:
            self.close()
            raise
        if greeting != GREETING:
            self.close()
            if greeting.startswith("E "):  # a server that serves one host at a time says why it will not
                raise LinkError(f"the I2C-over-TCP server refused the connection: {greeting[2:120]}", port=port)
            said = f"it said {greeting[:80]!r}" if greeting else "it said nothing readable"
            raise LinkError(f"not an I2C-over-TCP server ({GREETING!r} expected, {said})", port=port)

    def _line(self, what: str) -> str:
        """One answer line, within the reply deadline."""
        self.sock.settimeout(self.reply_timeout_s)
        while b"\n" not in self._buffer:
            try:
                chunk = self.sock.recv(4096)
            except TimeoutError:
                raise CompassTimeoutError(f"no answer to {what} within {self.reply_timeout_s:g} s from the "
                                          f"I2C-over-TCP server", port=self.port) from None
            except OSError as exc:
                raise LinkError(f"{what}: connection failed: {exc.strerror or exc}", port=self.port) from None
            if not chunk:
                said = self._buffer.decode("ascii", "replace").strip()
                raise LinkError(f"{what}: the I2C-over-TCP server closed the connection"
                                + (f" (it said {said[:120]!r})" if said else ""), port=self.port)
            self._buffer += chunk
            if len(self._buffer) > MAX_LINE_BYTES:
                raise LinkError(f"{what}: an answer longer than {MAX_LINE_BYTES} bytes: not an I2C-over-TCP "
                                f"server", port=self.port)
        raw, _, self._buffer = self._buffer.partition(b"\n")
        return raw.decode("ascii", "replace").strip()

    def _ask(self, request: str) -> str:
        try:
            self.sock.sendall(request.encode("ascii") + b"\n")
        except OSError as exc:
            raise LinkError(f"send failed: {exc.strerror or exc}", port=self.port) from None
        answer = self._line("a register write" if request.startswith("W") else "a register read")
        if answer.startswith("E"):
            raise LinkError(f"the I2C-over-TCP server refused {request[:40]!r}: {answer[1:].strip()}", port=self.port)
        return answer

    def i2c_rdwr(self, *msgs: Any) -> None:
        """A write message, or a register pointer write followed by a read (the two I2CLink uses)."""
        if len(msgs) == 1 and not msgs[0].flags & I2C_M_RD:
            if self._ask(f"W {msgs[0].addr:02x} {bytes(msgs[0]).hex()}") != "A":
                raise OSError(errno.EREMOTEIO, "Remote I/O error (NACK)")
            return
        if len(msgs) == 2 and not msgs[0].flags & I2C_M_RD and msgs[1].flags & I2C_M_RD and len(msgs[0]) == 1:
            answer = self._ask(f"R {msgs[0].addr:02x} {bytes(msgs[0])[0]:02x} {msgs[1].len}")
            if answer == "N":
                raise OSError(errno.EREMOTEIO, "Remote I/O error (NACK)")
            try:
                if not answer.startswith("D "):
                    raise ValueError
                data = bytes.fromhex(answer[2:])
            except ValueError:
                raise LinkError(f"a register read was answered {answer[:60]!r}, not 'D <hex>'",
                                port=self.port) from None
            if len(data) != msgs[1].len:
                raise LinkError(f"a read of {msgs[1].len} bytes was answered with {len(data)}", port=self.port)
            ctypes.memmove(msgs[1].buf, data, len(data))
            return
        raise OSError(errno.EINVAL, "I2C-over-TCP carries a write, or a register pointer then a read")

    def close(self) -> None:
        """Close the connection (the board stays powered)."""
        try:
            self.sock.close()
        except OSError:
            pass


def open_i2c_tcp(port: str) -> tuple[TcpI2CBus, int]:
    """The bus and target address named by an ``i2c-tcp://`` port string."""
    host, number, address = parse_i2c_tcp_port(port)
    return TcpI2CBus(host, number, port=port), address
