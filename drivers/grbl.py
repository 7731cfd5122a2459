"""A turntable on a GRBL 1.1 controller, over any serial port or pyserial URL.

G-code moves (G90 G0 X<deg>), '?' status polled until Idle at the target, and every
``ok`` / ``error:N`` / ``ALARM:N`` handled: errors and alarms become typed exceptions that
name the code and its meaning. It never unlocks an alarm by itself: an alarm means the
mechanics need a look.
"""

from __future__ import annotations

import re

import serial

from .clock import Clock, SystemClock
from .errors import CompassError, CompassTimeoutError, LinkError, PortNotFoundError, PortSpecError

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognized or supported",
    8: "'$' command only valid when Idle",
    9: "G-code locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    15: "jog target exceeds machine travel",
    20: "unsupported or invalid G-code command found in block",
    22: "feed rate has not yet been set or is undefined",
    33: "motion command target is invalid",
}
GRBL_ALARMS = {
    1: "hard limit triggered; position lost, re-homing is highly recommended",
    2: "soft limit alarm: the target exceeds machine travel; position kept",
    3: "reset while in motion; position lost",
    4: "probe fail",
    6: "homing fail: reset during active homing cycle",
    8: "homing fail: cycle failed to clear limit switch",
    9: "homing fail: could not find limit switch",
}
STATUS = re.compile(r"<(?P<state>[A-Za-z]+)(?::\d+)?\|MPos:(?P<pos>[-\d.,]+)")
AXES = "XYZA"


class GrblError(CompassError):
    """GRBL answered a command with error:N; the code is named from GRBL 1.1's error table."""

    def __init__(self, code: int, port: str, command: str) -> None:
        self.code = code
        super().__init__(f"GRBL error:{code}: {GRBL_ERRORS.get(code, 'see the GRBL error table')}", port=port,
                         command=command)


class GrblAlarm(CompassError):
    """GRBL raised ALARM:N; the code is named from GRBL 1.1's alarm table."""

    def __init__(self, code: int, port: str, command: str = "") -> None:
        self.code = code
        super().__init__(f"GRBL ALARM:{code}: {GRBL_ALARMS.get(code, 'see the GRBL alarm table')}; check the "
                         f"turntable, then unlock it ($X) or home it ($H)", port=port, command=command)


class GrblStage:
    """A turntable on a GRBL 1.1 controller, turned through one of its axes (degrees as GRBL's mm)."""

    supports_tilt = False

    def __init__(self, port: str, *, axis: str = "X", clock: Clock | None = None, baudrate: int = 115200,
                 reply_timeout_s: float = 2.0, move_timeout_s: float = 60.0, poll_s: float = 0.005,
                 tolerance_deg: float = 0.01, settle_s: float = 0.0,
                 serial_instance: serial.SerialBase | None = None) -> None:
        axis = axis.upper()
        if axis not in AXES:
            raise PortSpecError(f"--stage-axis {axis!r}: GRBL axes are X, Y, Z or A", port=port)
        self.port = port
        self.axis = axis
        self.index = AXES.index(axis)
        self.clock = clock or SystemClock()
        self.reply_timeout_s = reply_timeout_s
        self.move_timeout_s = move_timeout_s
        self.poll_s = poll_s
        self.tolerance_deg = tolerance_deg
        self.settle_s = settle_s  # mechanical settling after the controller reports Idle at the target
        self._buffer = bytearray()
        try:
            self.serial = serial_instance or serial.serial_for_url(port, baudrate=baudrate, timeout=0)
        except ValueError as exc:
            raise PortSpecError(f"grbl: cannot open: {exc}", port=port) from None
        except serial.SerialException as exc:
            if "No such file" in str(exc):
                raise PortNotFoundError("grbl: no such device (is the turntable controller connected?)",
                                        port=port) from None
            raise LinkError(f"grbl: cannot open: {exc}", port=port) from None
        self._wake()

    # --- lines ----------------------------------------------------------------------------------
    def _read_line(self, deadline: float, command: str) -> str:
        while b"\n" not in self._buffer:
            remaining = deadline - self.clock.monotonic()
            if remaining <= 0:
                raise CompassTimeoutError(f"no answer from the GRBL controller within {self.reply_timeout_s:g} s",
                                          port=self.port, command=command)
            try:
                self.serial.timeout = min(remaining, 0.05)
                chunk = self.serial.read(max(1, self.serial.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise LinkError(f"grbl: read failed: {exc}", port=self.port, command=command) from None
            if len(self._buffer) > 4096:
                self._buffer.clear()
            self._buffer += chunk
        line, _, rest = bytes(self._buffer).partition(b"\n")
        self._buffer[:] = rest
        return line.decode("ascii", "replace").strip()

    def _write(self, data: bytes, command: str) -> None:
        try:
            self.serial.write(data)
            self.serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"grbl: write failed: {exc}", port=self.port, command=command) from None

    def _check_alarm(self, line: str, command: str) -> None:
        if line.startswith("ALARM:"):
            raise GrblAlarm(_code(line), self.port, command)

    def command(self, gcode: str) -> None:
        """Send one line and wait for its ok (error:N and ALARM:N raise)."""
        self._write(gcode.encode("ascii") + b"\n", gcode)
        deadline = self.clock.monotonic() + self.reply_timeout_s
        while True:
            line = self._read_line(deadline, gcode)
            if not line or line.startswith(("[", "<", "Grbl")):
                continue  # messages, status reports, a banner
            self._check_alarm(line, gcode)
            if line == "ok":
                return
            if line.startswith("error:"):
                raise GrblError(_code(line), self.port, gcode)

    def status(self) -> tuple[str, float]:
        """(state, position of our axis) from a '?' status report."""
        self._write(b"?", "?")
        deadline = self.clock.monotonic() + self.reply_timeout_s
        while True:
            line = self._read_line(deadline, "?")
            self._check_alarm(line, "?")
            match = STATUS.search(line)
            if match:
                positions = [float(v) for v in match.group("pos").split(",")]
                if self.index >= len(positions):
                    raise CompassError(f"the controller reports {len(positions)} axes; --stage-axis {self.axis} "
                                       f"is not one of them", port=self.port, command="?")
                return match.group("state"), positions[self.index]

    def _wake(self) -> None:
        self._write(b"\r\n\r\n", "wake")
        self.clock.sleep(0.05)
        try:
            self.serial.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass
        self._buffer.clear()
        state, _ = self.status()
        if state.lower() == "alarm":
            raise GrblAlarm(0, self.port, "?")
        self.command("G90")  # absolute positions

    # --- the Stage interface --------------------------------------------------------------------
    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        """Turn to ``heading_deg`` and wait until GRBL reports Idle there.

        Raises:
            GrblError, GrblAlarm: the controller refused or alarmed.
            StageError: the table did not arrive in time or stopped elsewhere.
        """
        target = float(heading_deg)
        gcode = f"G0 {self.axis}{target:.3f}"
        self.command(gcode)
        deadline = self.clock.monotonic() + self.move_timeout_s
        while True:
            state, position = self.status()
            if state == "Idle" and abs(position - target) <= self.tolerance_deg:
                if self.settle_s:
                    self.clock.sleep(self.settle_s)
                return
            if state == "Idle" and self.clock.monotonic() > deadline - self.move_timeout_s + 1.0:
                raise CompassError(f"the turntable stopped at {position:.3f} deg, not {target:.3f}", port=self.port,
                                   command=gcode)
            if self.clock.monotonic() > deadline:
                raise CompassTimeoutError(f"the turntable did not reach {target:.3f} deg within "
                                          f"{self.move_timeout_s:g} s (at {position:.3f}, {state})",
                                          port=self.port, command=gcode)
            self.clock.sleep(self.poll_s)

    def close(self) -> None:
        """Close the controller's port."""
        try:
            self.serial.close()
        except (serial.SerialException, OSError):
            pass


def _code(line: str) -> int:
    try:
        return int(line.split(":", 1)[1].strip().split()[0])
    except (IndexError, ValueError):
        return -1
