"""The serial ports of this machine with their USB identity, to find a board by what it is, not where it is.

A board on a USB-serial adapter moves between /dev/ttyUSB0 and /dev/ttyUSB1 as the machine's USB
devices come and go; its serial number and VID:PID stay. pyserial's ``hwgrep://REGEXP`` port URL opens
the first port whose device, description or hardware id (``USB VID:PID=0403:6001 SER=A12345
LOCATION=1-1.2``) the regular expression matches, e.g. ``hwgrep://SER=A12345`` or
``hwgrep://VID:PID=0403:6001&n=2`` (the second such port). :func:`list_serial_ports` lists what
there is to match.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from serial.tools import list_ports


@dataclass(frozen=True)
class SerialPortInfo:
    """One serial port and, for a USB one, its identity (None where the port has none)."""

    device: str
    description: str
    vid: int | None
    pid: int | None
    serial_number: str | None
    manufacturer: str | None
    product: str | None
    location: str | None
    hwid: str

    @property
    def vid_pid(self) -> str:
        """``VVVV:PPPP`` in hex, or "" for a port without USB identity."""
        return f"{self.vid:04X}:{self.pid:04X}" if self.vid is not None and self.pid is not None else ""

    @property
    def hwgrep(self) -> str:
        """A ``hwgrep://`` port string that finds this port again wherever it is plugged, or ""."""
        if self.serial_number:
            return f"hwgrep://SER={self.serial_number}"
        if self.vid_pid:
            return f"hwgrep://VID:PID={self.vid_pid}"
        return ""

    def as_dict(self) -> dict[str, Any]:
        """The fields, ``vid_pid`` and ``hwgrep`` as JSON-ready data."""
        data = asdict(self)
        data["vid_pid"] = self.vid_pid
        data["hwgrep"] = self.hwgrep
        return data


def _text(value: object) -> str | None:
    return None if value in (None, "", "n/a") else str(value)


def port_info(p: Any) -> SerialPortInfo:
    """One of pyserial's ``ListPortInfo`` entries as a SerialPortInfo."""
    return SerialPortInfo(str(p.device), _text(p.description) or "", p.vid, p.pid, _text(p.serial_number),
                          _text(p.manufacturer), _text(p.product), _text(p.location), _text(p.hwid) or "")


def list_serial_ports() -> list[SerialPortInfo]:
    """The serial ports pyserial's ``list_ports`` finds, USB ones first, then by device name."""
    ports = [port_info(p) for p in list_ports.comports()]
    return sorted(ports, key=lambda p: (p.vid is None, p.device))
