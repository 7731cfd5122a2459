"""A byte link over pyserial: a device path or any pyserial URL (socket://, rfc2217://, loop://, mock://).

It only moves bytes. Framing, sequence numbers and retries live in drivers.transport.
"""

from __future__ import annotations

import os
import stat
import sys
from typing import Any

import serial

import drivers.portlock as portlock  # the module, not the package (whose __init__ imports this one)

from .errors import CompassError, LinkError, PortNotFoundError, PortSpecError

DEFAULT_BAUD = 115200
READ_CHUNK = 1 << 16  # the most one read returns; far more than a stream frame


_TAIL_BYTES = 256


def lockable_device(port: serial.SerialBase) -> str | None:
    """The device path behind a not yet opened pyserial port, when it is a local character device, else None."""
    path = port.port
    if os.name != "posix" or not isinstance(port, serial.Serial) or not isinstance(path, str):
        return None
    try:
        return path if stat.S_ISCHR(os.stat(path).st_mode) else None
    except OSError:
        return None  # opening it will say what is wrong


def _open_error(port: str, exc: BaseException, device: str | None) -> CompassError:
    """The one-line error for a port that would not open."""
    if isinstance(exc, CompassError):
        return exc  # the lock's refusal, already worded
    if isinstance(exc, ValueError):  # pyserial: unknown URL scheme or bad setting
        return PortSpecError(f"cannot open: {exc}", port=port)
    text = str(exc)
    if isinstance(exc, serial.SerialException):
        if "No such file" in text or "could not open port" in text and "Errno 2" in text:
            return PortNotFoundError("no such device (is the board plugged in? 'compass-bench ports' lists the "
                                     "serial ports found)", port=port)
        if "no ports found matching regexp" in text:
            return PortNotFoundError("no serial port matches (by device, description or USB identity "
                                     "'USB VID:PID=... SER=... LOCATION=...'; 'compass-bench ports' lists them)",
                                     port=port)
        if "Permission denied" in text or "Errno 13" in text:
            return LinkError("permission denied (add yourself to the 'dialout' group, or check the "
                             "device's owner)", port=port)
        if "exclusively lock" in text:
            pid = portlock.flock_holder(device) if device else None
            name = portlock.process_name(pid) if pid else ""
            holder = f" (PID {pid}{', ' + name if name else ''})" if pid else ""
            return portlock.PortInUseError(f"in use by another program{holder}: it holds an exclusive lock on the "
                                           f"device", port=port, holder_pid=pid)
    return LinkError(f"cannot open: {text}", port=port)


def _last_text_line(data: bytes) -> str:
    """The last line of readable text in ``data`` (protocol frames are not text), or ""."""
    for raw in reversed(data.replace(b"\x00", b"\n").split(b"\n")):
        line = raw.strip()
        if len(line) >= 8 and all(32 <= b < 127 for b in line):
            return line.decode("ascii")
    return ""


def is_rfc2217(port: object) -> bool:
    """Whether ``port`` is pyserial's RFC 2217 client.

    pyserial loads that module for an ``rfc2217://`` URL only, so while it is not loaded no port is one
    (and its import, with logging and sockets, is saved).
    """
    module = sys.modules.get("serial.rfc2217")
    return module is not None and isinstance(port, module.Serial)


def set_read_timeout(port: Any, timeout_s: float | None) -> None:
    """Set a pyserial port's read timeout, with either pyserial: stock pyserial or labgrid's fork.

    A posix port re-applies its termios on every change, so an unchanged value is not set again. Stock
    pyserial's RFC 2217 client (``rfc2217://``, a ser2net or labgrid NetworkSerialPort) renegotiates baud
    rate and format with the server on every timeout change, 50 ms at least, and ser2net flushes the line
    each time, so replies are lost; its read only looks at the stored value, and that is all labgrid's fork
    (pyserial-labgrid) sets, so here too.
    """
    if port.timeout == timeout_s:
        return
    if is_rfc2217(port):
        port._timeout = timeout_s
    else:
        port.timeout = timeout_s


class SerialLink:
    """Bytes to and from a board on a serial port or any pyserial URL; nothing else.

    A device (a path, or the one a ``hwgrep://`` URL finds) is locked while open (drivers.portlock): a
    second process is refused with the holder's PID.
    """

    def __init__(self, port: str, *, baudrate: int = DEFAULT_BAUD, serial_instance: serial.SerialBase | None = None,
                 **serial_kwargs: Any) -> None:
        self.port = port
        self._tail = b""  # the last bytes received, to name what a far end said before it hung up
        self._lock_key: str | None = None
        if serial_instance is not None:
            self.serial = serial_instance
            return
        if not port.lower().startswith("rfc2217://"):  # pyserial's RFC 2217 client refuses a write timeout
            serial_kwargs.setdefault("write_timeout", 2.0)
        device: str | None = None
        try:
            self.serial = serial.serial_for_url(port, baudrate=baudrate, timeout=0, do_not_open=True, **serial_kwargs)
            device = lockable_device(self.serial)
            if device is not None:
                first = not portlock.holds(device)
                self._lock_key = portlock.acquire(device)
                if first:  # this process's first hold: flock the device too (a second open here would not get it)
                    self.serial.exclusive = True
            self.serial.open()
        except BaseException as exc:
            self._release()
            if isinstance(exc, (ValueError, serial.SerialException, OSError)):
                raise _open_error(port, exc, device) from None
            raise

    def _release(self) -> None:
        if self._lock_key is not None:
            portlock.release(self._lock_key)
            self._lock_key = None

    @property
    def endpoint(self) -> serial.SerialBase:
        """The pyserial port object the bytes go through."""
        return self.serial

    def write(self, data: bytes) -> None:
        """Send bytes.

        Raises:
            LinkError: the port failed or the device is gone.
        """
        try:
            self.serial.write(data)
            self.serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(self._failure("write failed", exc), port=self.port) from None

    def _timeout(self, timeout_s: float | None) -> None:
        set_read_timeout(self.serial, timeout_s)

    def read(self, timeout_s: float) -> bytes:
        """What has arrived, waiting up to ``timeout_s`` for the first byte.

        ``in_waiting`` is not a byte count on every URL (``socket://`` says 0 or 1), so the rest is
        read without waiting: every pyserial backend returns what it holds at timeout 0, except the
        RFC 2217 client, which returns one byte at timeout 0 and counts its queued bytes exactly.
        """
        try:
            self._timeout(max(timeout_s, 0.0))
            first = bytes(self.serial.read(1))
            if not first:
                return b""
            if is_rfc2217(self.serial):
                waiting = min(self.serial.in_waiting, READ_CHUNK)
                self._timeout(None)  # the queued bytes are there: no wait, and all of them
                data = first + (bytes(self.serial.read(waiting)) if waiting else b"")
            else:
                self._timeout(0.0)
                data = first + bytes(self.serial.read(READ_CHUNK))
        except (serial.SerialException, OSError) as exc:
            raise LinkError(self._failure("read failed", exc), port=self.port) from None
        except TypeError:  # pyserial's posix read after the device vanished mid-call
            raise LinkError("read failed: the device disappeared", port=self.port) from None
        self._tail = (self._tail + data)[-_TAIL_BYTES:]
        return data

    def _failure(self, what: str, exc: BaseException) -> str:
        """The error's text once (pyserial's own already starts with it), and what the far end said last.

        A server that refuses a connection (a simulator in use by another host, a terminal server)
        often writes one line of text and hangs up; that line is the true cause, so it is named.
        """
        text = str(exc)
        text = text[len(what) + 2:] if text.startswith(what + ": ") else text
        said = _last_text_line(self._tail)
        return f"{what}: {text}" + (f"; before closing, the other end said: {said!r}" if said else "")

    def discard_input(self) -> None:
        """Drop whatever the port has received and not yet read."""
        try:
            self.serial.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"cannot flush input: {exc}", port=self.port) from None

    def close(self) -> None:
        """Close the port and give up its lock."""
        try:
            self.serial.close()
        except (serial.SerialException, OSError):
            pass
        finally:
            self._release()
