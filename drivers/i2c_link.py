"""An I2C link over smbus2: register reads and writes with PEC and CRC-16, retried when damaged.

It only moves registers. ``smbus2`` is imported only when a real bus is opened, so the
package works on machines without it (and the simulator hands in a bus of its own).
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from typing import Any

from firmware_protocol import registers as r

from .clock import Clock
from .errors import CompassError, LinkError, PortNotFoundError, PortSpecError, ProtocolError

NACK_ERRNOS = {errno.EREMOTEIO, errno.ENXIO, errno.EIO}


class I2CNackError(LinkError):
    """The target did not acknowledge (errno 121): wrong address, unpowered, or hung."""


def parse_i2c_port(port: str) -> tuple[int, int]:
    """``i2c:BUS[:ADDR]`` to (bus, address); ADDR in hex (0x2c) or decimal, default 0x2C."""
    parts = port.split(":")
    if len(parts) not in (2, 3) or parts[0].lower() != "i2c":
        raise PortSpecError("expected i2c:BUS or i2c:BUS:ADDR, e.g. i2c:1:0x2c", port=port)
    try:
        bus = int(parts[1], 10)
    except ValueError:
        raise PortSpecError(f"bus {parts[1]!r} is not a number (i2c:1:0x2c means /dev/i2c-1)", port=port) from None
    address = parse_address(parts[2], port) if len(parts) == 3 and parts[2] else r.DEFAULT_ADDRESS
    return bus, address


def parse_address(text: str, port: str) -> int:
    """A 7-bit I2C address from text (decimal or 0x hex).

    Raises:
        PortSpecError: not a number, or outside 0x08..0x77.
    """
    try:
        address = int(text, 0)
    except ValueError:
        raise PortSpecError(f"address {text!r} is not a number (e.g. 0x2c)", port=port) from None
    if not 0x08 <= address <= 0x77:
        raise PortSpecError(f"address 0x{address:02X} is outside the 7-bit range 0x08..0x77", port=port)
    return address


def open_smbus(bus: int, port: str) -> Any:
    """Open /dev/i2c-BUS with smbus2.

    Raises:
        PortSpecError: smbus2 is not installed.
        LinkError: the bus cannot be opened.
    """
    try:
        import smbus2
    except ImportError:
        raise LinkError("the I2C link needs smbus2 (pip install smbus2; Linux only)", port=port) from None
    try:
        return smbus2.SMBus(bus)
    except FileNotFoundError:
        raise PortNotFoundError(f"no I2C bus {bus}: /dev/i2c-{bus} does not exist (enable I2C and load "
                                f"i2c-dev; 'ls /dev/i2c-*' lists the buses)", port=port) from None
    except PermissionError:
        raise LinkError(f"permission denied on /dev/i2c-{bus} (add yourself to the 'i2c' group)",
                        port=port) from None
    except OSError as exc:
        raise LinkError(f"cannot open /dev/i2c-{bus}: {exc.strerror or exc}", port=port) from None


class I2CLink:
    """Register reads and writes to one I2C target, PEC and CRC-16 checked, NACKs and damage retried."""

    def __init__(self, port: str, bus: Any, address: int, clock: Clock, *, attempts: int = 10) -> None:
        self.port = port
        self.bus = bus
        self.address = address
        self.clock = clock
        self.attempts = attempts
        self.integrity_errors = 0
        self.nacks = 0
        self.retries = 0

    @property
    def endpoint(self) -> Any:
        """The smbus2-like bus object the transfers go through."""
        return self.bus

    def _msgs(self) -> Any:
        from smbus2 import i2c_msg  # only the message type: no bus is opened
        return i2c_msg

    def _transfer(self, what: str, action: Callable[[], Any]) -> Any:
        last: Exception | None = None
        for attempt in range(self.attempts):
            if attempt:
                self.retries += 1
                self.clock.sleep(0.0005 * attempt)
            try:
                return action()
            except CompassError:  # a bus of this package's own (I2C over TCP) names its failure itself
                raise
            except r.IntegrityError as exc:
                self.integrity_errors += 1
                last = exc
            except OSError as exc:
                if exc.errno not in NACK_ERRNOS:
                    raise LinkError(f"{what}: {exc.strerror or exc}", port=self.port) from None
                self.nacks += 1
                last = exc
        if isinstance(last, r.IntegrityError):
            raise ProtocolError(f"{what}: {last} on every one of {self.attempts} attempts", port=self.port)
        raise I2CNackError(f"{what}: no acknowledge from 0x{self.address:02X} (errno {errno.EREMOTEIO}) after "
                           f"{self.attempts} attempts: is the board at this address and powered? "
                           f"('i2cdetect' lists what answers on the bus)", port=self.port)

    def read(self, reg: int, length: int | None = None) -> bytes:
        """Read a register's full width, PEC and CRC-16 checked; damaged reads are repeated."""
        size = r.REGISTER_SIZES[r.Reg(reg)] if length is None else length
        msg = self._msgs()

        def action() -> bytes:
            write, read = msg.write(self.address, [reg]), msg.read(self.address, r.read_length(reg, size))
            self.bus.i2c_rdwr(write, read)
            return r.decode_read_reply(self.address, reg, bytes(read), size)

        data: bytes = self._transfer(f"read {r.Reg(reg).name}", action)
        return data

    def write(self, reg: int, data: bytes, *, retry: bool = True) -> None:
        """Write a register; a NACK (the target refused a damaged write) is repeated if ``retry``."""
        msg = self._msgs()
        wire = r.encode_write(self.address, reg, data)

        def action() -> None:
            self.bus.i2c_rdwr(msg.write(self.address, wire))

        if retry:
            self._transfer(f"write {r.Reg(reg).name}", action)
            return
        saved, self.attempts = self.attempts, 1
        try:
            self._transfer(f"write {r.Reg(reg).name}", action)
        finally:
            self.attempts = saved

    def close(self) -> None:
        """Close the bus."""
        try:
            self.bus.close()
        except Exception:
            pass
