"""A turntable on a GRBL 1.1 controller, over any serial port or pyserial URL.

Written to GRBL 1.1's interface notes (doc/markdown/interface.md) and its settings, alarm and
error tables:

- connect: wait for the controller (up to 3 s, resending ``?``: an Arduino resets when the
  port opens and its bootloader eats the first bytes); a controller silent to ``?`` (locked
  after a hard/soft limit alarm) gets one soft reset; ``$$`` read once: steps, rate,
  acceleration, report mask and units, limits, homing; then ``G21 G90``.
- every line sent gets exactly one ``ok``/``error:N``, in order: they are counted against the
  lines sent, so a stray reply (another sender's) is never taken for ours.
- moves are ``G53 G0`` in machine coordinates (work offsets cannot shift them); positions
  come from MPos, or WPos + WCO when $10 reports work positions, in mm or inches per $13.
- ``?`` at 5 Hz (never more than 10 Hz); during a move each report's position is kept with the
  time it was taken (the window between the ``?`` and its report, less the report's own line
  time), so a turn's angles can be interpolated in time; a move's deadline and the position tolerance (>= half a
  step) come from $100/$110/$120.
- every state handled: Idle/Run/Home as motion, Hold/Door/Jog waited on (with a line
  saying so) up to the deadline, Alarm/Check/Sleep end the move; when it gives up on a move
  it stops the axis (``!``, then Ctrl-X).
- a banner or an Alarm after connect means the controller reset: its position is lost, and
  that is an error, never silently carried on.
- it never unlocks an alarm on its own (``unlock=True`` is the operator's decision).
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import serial

from .clock import Clock, SystemClock
from .errors import CompassTimeoutError, ExitCode, LinkError, PortSpecError, StageFault
from .serial_link import set_read_timeout
from .stage import Move, PositionReport, TravelWindow

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognized or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle is not enabled via settings ($22)",
    8: "'$' command only valid when Idle",
    9: "G-code locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "max characters per line exceeded",
    12: "'$' setting value exceeds the maximum step rate supported",
    13: "safety door detected as opened",
    15: "jog target exceeds machine travel",
    16: "jog command with no '=' or contains prohibited g-code",
    20: "unsupported or invalid g-code command found in block (an axis this controller does not have?)",
    21: "more than one g-code command from same modal group found in block",
    22: "feed rate has not yet been set or is undefined",
    24: "two g-code commands that both require the use of the XYZ axis words were detected in the block",
    25: "a g-code word was repeated in the block",
    26: "a g-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected",
    30: "G53 only allowed with G0 and G1 motion modes",
    33: "motion command has an invalid target",
}
GRBL_ALARMS = {
    1: "hard limit triggered; machine position is likely lost, re-homing is highly recommended",
    2: "soft limit: the target exceeds the machine travel ($130..); machine position retained",
    3: "reset while in motion; machine position is likely lost, re-homing is highly recommended",
    4: "probe fail: the probe is not in the expected initial state",
    5: "probe fail: the probe did not contact the workpiece",
    6: "homing fail: reset during the active homing cycle",
    7: "homing fail: safety door was opened during the active homing cycle",
    8: "homing fail: the cycle failed to clear the limit switch when pulling off",
    9: "homing fail: could not find the limit switch within the search distance",
}
STATE_MEANING = {
    "Hold": "feed hold ('!' or the hold button): waiting for a resume ('~' or cycle start)",
    "Door": "safety door open: waiting for the door to close and a resume",
    "Jog": "jogging (another sender or a pendant): waiting for the jog to end",
    "Check": "in check mode ($C): moves are parsed but not executed; send $C to leave it",
    "Sleep": "asleep ($SLP): the steppers are off and the position cannot be trusted; reset or power-cycle it, "
             "then home it",
}
MM_PER_INCH = 25.4
BANNER = re.compile(r"^Grbl(?:HAL)?\s+\d", re.IGNORECASE)
SETTING = re.compile(r"^\$(\d+)=(-?[\d.]+)")
CONNECT_WAIT_S = 3.0
RESEND_S = 0.5
MIN_POLL_S = 0.1  # GRBL's interface notes: status reports at no more than 5-10 Hz
STATUS_POLL_S = 0.2  # the rate the notes recommend (5 Hz): enough for a GUI, and for a turn's angles
IDLE_OFF_TARGET_GRACE_S = 0.5
END_MARGIN_S = 0.02  # a poll this long after a move's planned end finds it Idle
LOCK_MESSAGE = "'$H'|'$X' to unlock"
AXES = "XYZA"


SYNC_QUIET_S = 0.25  # after a sync point's ok, the line must stay this quiet before the next reply is the next line's


class GrblFault(StageFault):
    """Anything the GRBL turntable did wrong; the subclasses say what."""


class GrblPortError(GrblFault, LinkError):
    """The controller's port cannot be opened or failed: nothing was run on it."""

    exit_code = ExitCode.LINK


class GrblConfigError(GrblFault, PortSpecError):
    """What was asked cannot be done on this controller (an axis it lacks, a tolerance finer than a step)."""

    exit_code = ExitCode.USAGE


class GrblNoAnswer(GrblFault, CompassTimeoutError):
    """The controller did not answer in time."""


class GrblError(GrblFault):
    """The controller answered a line with error:N (its code and meaning in the message)."""

    def __init__(self, code: int, port: str, command: str) -> None:
        self.code = code
        super().__init__(f"GRBL error:{code}: {GRBL_ERRORS.get(code, 'see the GRBL error table')}", port=port,
                         command=command)


class GrblAlarm(GrblFault):
    """ALARM:N, or the Alarm state: GRBL has stopped and locked out G-code until a reset and an unlock."""

    def __init__(self, code: int | None, port: str, command: str = "", detail: str = "") -> None:
        self.code = code
        what = (f"GRBL ALARM:{code}: {GRBL_ALARMS.get(code, 'see the GRBL alarm table')}" if code is not None
                else "the controller is in Alarm")
        super().__init__(what + (f"; {detail}" if detail else ""), port=port, command=command)


class GrblReset(GrblFault):
    """The controller reset (a banner, or an Alarm, after connect): the position it reports is no longer true."""


class GrblStateError(GrblFault):
    """A state in which the turntable cannot do what was asked (check mode, sleep, locked)."""

    def __init__(self, message: str, state: str, port: str, command: str = "") -> None:
        self.state = state
        super().__init__(message, port=port, command=command)


class GrblLocked(GrblStateError):
    """In Alarm at connect: the homing lock or an earlier alarm; unlocking is the operator's call."""


class GrblMoveError(GrblFault):
    """The table stopped somewhere other than the target, or not within the move's deadline."""


@dataclass(frozen=True)
class GrblSettings:
    """What the driver needs of ``$$``, for the turntable's axis (rates and lengths read as degrees)."""

    steps_per_deg: float
    max_rate_deg_per_min: float
    accel_deg_per_s2: float
    max_travel_deg: float
    report_inches: bool
    status_mask: int
    soft_limits: bool
    hard_limits: bool
    homing: bool
    homing_dir_negative: bool = False  # $23's bit for the axis: machine space 0..+$130 instead of -$130..0

    @property
    def speed_deg_per_s(self) -> float:
        """$110 (deg/min on a rotary axis) in deg/s: G0's rate."""
        return self.max_rate_deg_per_min / 60.0

    def travel_window_deg(self) -> tuple[float, float] | None:
        """The machine positions a move may reach with soft limits on ($20=1), or None with them off.

        -$130..0, or 0..$130 when $23 homes the axis the other way (GRBL 1.1's limits_soft_check).
        """
        if not self.soft_limits:
            return None
        return (0.0, self.max_travel_deg) if self.homing_dir_negative else (-self.max_travel_deg, 0.0)

    def move_time_s(self, distance_deg: float) -> float:
        """Trapezoid at $110 and $120: the time GRBL's planner needs for a single-axis move from rest to rest."""
        d = abs(distance_deg)
        v = self.max_rate_deg_per_min / 60.0
        a = self.accel_deg_per_s2
        if d <= v * v / a:
            return 2.0 * math.sqrt(d / a)
        return d / v + v / a

    @property
    def half_step_deg(self) -> float:
        """Half of one motor step: no move can end closer to an arbitrary target than this."""
        return 0.5 / self.steps_per_deg

    @property
    def report_resolution_deg(self) -> float:
        """The last digit of a status report: 0.001 mm, or 0.0001 inch with $13=1."""
        return 0.0001 * MM_PER_INCH if self.report_inches else 0.001


@dataclass(frozen=True)
class GrblStatus:
    """One status report, the position of our axis in machine degrees."""

    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    substate: int | None
    mpos_deg: float | None  # machine position of our axis, degrees (None: WPos without a WCO yet)
    axes: int
    raw: str


class GrblStage:
    """A turntable on one axis of a GRBL 1.1 controller (the Stage interface: move_to, close)."""

    supports_tilt = False
    reports_position_in_motion = True  # a turn can be recorded while it turns (bench.procedures.turn)
    has_work_offset = True  # with $10 reporting WPos, MPos is WPos + WCO; moves are G53 (machine coordinates)

    def __init__(self, port: str, *, axis: str = "X", clock: Clock | None = None, baudrate: int = 115200,
                 reply_timeout_s: float = 2.0, move_timeout_s: float | None = None, poll_s: float = STATUS_POLL_S,
                 tolerance_deg: float | None = None, settle_s: float = 0.0, unlock: bool = False,
                 connect: bool = True, serial_instance: serial.SerialBase | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        axis = axis.upper()
        if axis not in AXES:
            raise GrblConfigError(f"--stage-axis {axis!r}: GRBL axes are X, Y, Z (A only on a 4-axis controller "
                                  f"such as grblHAL)", port=port)
        for name, value in (("--stage-reply-timeout", reply_timeout_s), ("--stage-timeout", move_timeout_s),
                            ("--stage-tolerance", tolerance_deg)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise GrblConfigError(f"{name} {value}: must be a positive number", port=port)
        self.port = port
        self.axis = axis
        self.index = AXES.index(axis)
        self.clock = clock or SystemClock()
        self.reply_timeout_s = reply_timeout_s
        self.move_timeout_override_s = move_timeout_s
        self.poll_s = max(poll_s, MIN_POLL_S)
        self.baudrate = baudrate
        self.last_report: PositionReport | None = None
        self.tolerance_override_deg = tolerance_deg
        self.settle_s = settle_s
        self.unlock = unlock
        self.log = log or (lambda text: None)
        self.settings: GrblSettings | None = None
        self.tolerance_deg = 0.0
        self.status: GrblStatus | None = None
        self.position_deg: float | None = None
        self.connected = False
        self.moving = False  # a move was sent and has not been seen to end: stop() halts it
        self._target_deg: float | None = None
        self.stray_replies: list[str] = []
        self.status_requests = 0
        self._last_poll = -math.inf
        self._raw_settings: dict[int, float] = {}
        self._pending: deque[str] = deque()  # lines sent whose ok/error has not come yet, oldest first
        self._replies: dict[int, int | None] = {}  # sequence number -> None (ok) or the error code
        self._sent = 0
        self._answered = 0
        self._alarm_code: int | None = None
        self._critical = False  # [MSG:Reset to continue]: GRBL hears nothing but Ctrl-X now
        self._locked_message = False
        self._banners = 0
        self._wco: list[float] | None = None
        self._buffer = bytearray()
        try:
            self.serial = serial_instance or serial.serial_for_url(port, baudrate=baudrate, timeout=0)
        except ValueError as exc:
            raise GrblConfigError(f"grbl: cannot open: {exc}", port=port) from None
        except (serial.SerialException, OSError) as exc:
            text = str(exc)
            if "No such file" in text or "could not open port" in text:
                raise GrblPortError("grbl: cannot open the turntable controller's port (no such device: is it "
                                    "connected, is the name right?)", port=port) from None
            raise GrblPortError(f"grbl: cannot open: {exc}", port=port) from None
        if connect:
            try:
                self.connect()
            except BaseException:
                self.close()
                raise

    # --- bytes and lines ----------------------------------------------------------------------------
    def _write(self, data: bytes, command: str) -> None:
        try:
            self.serial.write(data)
            self.serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise GrblPortError(f"grbl: write failed: {exc}", port=self.port, command=command) from None

    def _read_line(self, deadline: float, command: str) -> str | None:
        """One line, or None at the deadline."""
        while b"\n" not in self._buffer:
            remaining = deadline - self.clock.monotonic()
            if remaining <= 0:
                return None
            try:
                set_read_timeout(self.serial, min(remaining, 0.02))
                chunk = self.serial.read(max(1, self.serial.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise GrblPortError(f"grbl: read failed: {exc}", port=self.port, command=command) from None
            self._buffer += chunk
            if len(self._buffer) > 4096 and b"\n" not in self._buffer:
                self._buffer.clear()  # no line ever ends: not a GRBL, or noise
        line, _, rest = bytes(self._buffer).partition(b"\n")
        self._buffer[:] = rest
        return line.decode("ascii", "replace").strip()

    def _dispatch(self, line: str, command: str) -> None:
        """Account for one line from the controller, whatever it answers."""
        if not line:
            return
        if line == "ok" or line.startswith("error:"):
            code = None if line == "ok" else _code(line)
            if not self._pending:
                self.stray_replies.append(line)
                self.log(f"grbl: ignored a reply to no line of ours ({line!r}: another sender's, or sent before "
                         f"this connection)")
                return
            self._pending.popleft()
            self._replies[self._answered] = code
            self._answered += 1
        elif line.startswith("<") and line.endswith(">"):
            self.status = self._parse_status(line)
            if self.status.mpos_deg is not None:
                self.position_deg = self.status.mpos_deg
        elif line.startswith("ALARM:"):
            self._alarm_code = _code(line)
        elif BANNER.match(line):
            self._banners += 1
            self._pending.clear()  # a reset drops whatever GRBL had not answered
            self._answered = self._sent
            self._alarm_code = None if not self.connected else self._alarm_code
            if self.connected:
                raise GrblReset(f"the turntable controller reset ({line!r} after connect): the table's position "
                                f"is lost, every later angle would be wrong", port=self.port, command=command)
        elif line.startswith("[MSG:"):
            text = line[5:-1]
            if text == LOCK_MESSAGE:
                self._locked_message = True
            elif text == "Reset to continue":
                self._critical = True
            else:
                self.log(f"grbl: {text}")
        else:
            match = SETTING.match(line)
            if match:
                self._raw_settings[int(match.group(1))] = float(match.group(2))
        if self._alarm_code is not None and self.connected:
            self._raise_alarm(command)

    def _raise_alarm(self, command: str) -> None:
        code = self._alarm_code
        detail = ""
        if self._critical or code in (1, 2):
            self._critical = False
            self._write(b"\x18", "ctrl-x")  # GRBL ignores everything, '?' too, until a reset
            detail = "reset sent (Ctrl-X) so the controller answers again; it stays in Alarm until unlocked"
        raise GrblAlarm(code, self.port, command, detail)

    def _drain(self, command: str) -> None:
        """Account for every whole line already received, without waiting."""
        try:
            waiting = self.serial.in_waiting
            if waiting:
                self._buffer += self.serial.read(waiting)
        except (serial.SerialException, OSError) as exc:
            raise GrblPortError(f"grbl: read failed: {exc}", port=self.port, command=command) from None
        while b"\n" in self._buffer:
            line, _, rest = bytes(self._buffer).partition(b"\n")
            self._buffer[:] = rest
            self._dispatch(line.decode("ascii", "replace").strip(), command)

    def _pump(self, until: Callable[[], bool], timeout_s: float, command: str) -> bool:
        """Dispatch lines until ``until()`` holds (True) or the timeout passes (False)."""
        deadline = self.clock.monotonic() + timeout_s
        while not until():
            line = self._read_line(deadline, command)
            if line is None:
                return until()
            self._dispatch(line, command)
        return True

    # --- lines and status ---------------------------------------------------------------------------
    def command(self, gcode: str, timeout_s: float | None = None) -> None:
        """Send one line and wait for its own ok; error:N raises GrblError naming it."""
        seq = self._sent
        self._pending.append(gcode)
        self._sent += 1
        self._write(gcode.encode("ascii") + b"\n", gcode)
        if not self._pump(lambda: seq in self._replies, timeout_s or self.reply_timeout_s, gcode):
            self._explain_silence(gcode)
            if not self._resync(gcode):
                raise GrblNoAnswer(f"no ok from the GRBL controller within {timeout_s or self.reply_timeout_s:g} s "
                                   f"(--stage-reply-timeout)", port=self.port, command=gcode)
            self.log(f"grbl: the reply to {gcode!r} was lost on the line; back in step after a sync point (the "
                     f"controller answered it)")
            return  # the controller is in step and answering: what the line did is checked by what follows it
        code = self._replies.pop(seq)
        if code is not None:
            raise GrblError(code, self.port, gcode)

    def _resync(self, gcode: str) -> bool:
        """After a reply that did not come: a sync point, then quiet on the line; True when answered.

        The sync point is an empty line, which GRBL answers ok at once and in order ("for syncing purposes").
        Every line sent before it has then been answered or its answer lost, so nothing earlier is waited
        for any more: the next reply is the next line's.
        """
        if not self._pending:
            return False
        marker = self._sent
        self._pending.append("")
        self._sent += 1
        self._write(b"\n", "sync")
        if not self._pump(lambda: self._answered >= marker, self.reply_timeout_s, "sync"):
            return False
        quiet_until = self.clock.monotonic() + SYNC_QUIET_S
        while (line := self._read_line(quiet_until, "sync")) is not None:  # a late reply still on its way
            self._dispatch(line, "sync")
            quiet_until = self.clock.monotonic() + SYNC_QUIET_S
        self._pending.clear()
        self._replies.clear()
        self._answered = self._sent
        return True

    def _explain_silence(self, gcode: str) -> None:
        """No ok: a controller asleep or in a limit lock answers '?' (or not) in a way that says why."""
        try:
            status = self.query_status(timeout_s=min(self.reply_timeout_s, 1.0))
        except GrblNoAnswer:
            return
        if status.state in ("Sleep", "Check"):
            raise GrblStateError(f"the turntable controller is {STATE_MEANING[status.state]}", status.state,
                                 self.port, gcode)

    def query_status(self, timeout_s: float | None = None) -> GrblStatus:
        """One '?' and its status report."""
        wait = self._last_poll + self.poll_s - self.clock.monotonic()
        if wait > 0:
            self.clock.sleep(wait)  # never more than 10 status requests a second, whoever asks
        self._last_poll = sent = self.clock.monotonic()
        self.status = None
        self.status_requests += 1
        self._write(b"?", "?")
        if self._pump(lambda: self.status is not None, timeout_s or self.reply_timeout_s, "?"):
            assert self.status is not None
            line_s = (len(self.status.raw) + 2) * 10.0 / self.baudrate  # the report's own time on the line
            until = max(self.clock.monotonic() - line_s, sent)
            state = self.status.state
            self.last_report = PositionReport((sent + until) / 2.0, (until - sent) / math.sqrt(12.0),
                                              self.status.mpos_deg, state, idle=state == "Idle", moving=state == "Run")
        else:
            raise GrblNoAnswer(f"no status report from the GRBL controller within "
                               f"{timeout_s or self.reply_timeout_s:g} s (--stage-reply-timeout)",
                               port=self.port, command="?")
        assert self.status is not None
        return self.status

    def _parse_status(self, line: str) -> GrblStatus:
        fields = line[1:-1].split("|")
        state, _, sub = fields[0].partition(":")
        values: dict[str, list[float]] = {}
        for f in fields[1:]:
            name, _, data = f.partition(":")
            try:
                values[name] = [float(v) for v in data.split(",")] if name in ("MPos", "WPos", "WCO") else []
            except ValueError:
                values[name] = []
        scale = MM_PER_INCH if self.settings is not None and self.settings.report_inches else 1.0
        if "WCO" in values:
            self._wco = [v * scale for v in values["WCO"]]
        axes = len(values.get("MPos") or values.get("WPos") or [])
        mpos = None
        if self.index < axes:
            if values.get("MPos"):
                mpos = values["MPos"][self.index] * scale
            elif values.get("WPos") and self._wco is not None and self.index < len(self._wco):
                mpos = values["WPos"][self.index] * scale + self._wco[self.index]
        return GrblStatus(state, int(sub) if sub.isdigit() else None, mpos, axes, line)

    # --- connect --------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Find the controller, read its settings once, put it in a known modal state."""
        self._await_controller()
        status = self.status
        assert status is not None
        if status.axes and self.index >= status.axes:
            raise GrblConfigError(f"--stage-axis {self.axis}: this controller has {status.axes} axes "
                                  f"({AXES[:status.axes]}); stock GRBL 1.1 has 3 (X, Y, Z)", port=self.port)
        if status.state in ("Check", "Sleep"):
            raise GrblStateError(f"the turntable controller is {STATE_MEANING[status.state]}", status.state,
                                 self.port, "?")
        if status.state not in ("Idle", "Alarm"):
            self._wait_still(status)
        self._read_settings()
        status = self.query_status()
        if status.state == "Alarm":
            self._unlock_or_refuse()
        self.command("G21 G90")  # millimetres (degrees) and absolute, whatever another sender left
        if self.settings is not None and not self.settings.status_mask & 1:
            # WPos reports: the WCO comes with the first report after a reset and every 10 idle reports
            for _ in range(30):
                if self.query_status().mpos_deg is not None:
                    break
                self.clock.sleep(self.poll_s)
            else:
                raise GrblNoAnswer("the controller reports WPos ($10=0) but never its WCO offset", port=self.port,
                                   command="?")
        self.connected = True
        self._alarm_code = None

    def _await_controller(self) -> None:
        """Up to 3 s (or the reply timeout, if longer) for a status report, resending '?'.

        Then one soft reset, for a controller that a limit alarm left deaf, and the reply
        timeout for its answer.
        """
        first = max(CONNECT_WAIT_S, self.reply_timeout_s)
        for window in (first, self.reply_timeout_s):
            deadline = self.clock.monotonic() + window
            while self.clock.monotonic() < deadline:
                self.status = None
                self.status_requests += 1
                self._last_poll = self.clock.monotonic()  # the polling rate holds from the first '?' on
                self._write(b"?", "?")
                wait = min(RESEND_S, max(deadline - self.clock.monotonic(), 0.0))
                if self._pump(lambda: self.status is not None, wait, "?"):
                    return
            if window is first:
                self.log(f"grbl: no answer to '?' in {first:g} s: sending a soft reset (Ctrl-X), which a "
                         f"controller locked after a limit alarm needs")
                self._write(b"\x18", "ctrl-x")
        raise GrblNoAnswer(f"no answer from the GRBL controller within {first:g} s, nor after a soft reset: is it "
                           f"powered, is this its port, is the line at 115200 baud?", port=self.port, command="?")

    def _read_settings(self) -> None:
        """``$$`` once; it is also the connection's sync.

        An ok/error before the settings is someone else's reply (another sender's line, or one
        from before this connection), never taken for ours.
        """
        self._raw_settings.clear()
        self._write(b"$$\n", "$$")
        deadline = self.clock.monotonic() + self.reply_timeout_s
        strays: list[str] = []
        while True:
            line = self._read_line(deadline, "$$")
            if line is None:
                if strays and strays[-1].startswith("error:"):
                    raise GrblError(_code(strays[-1]), self.port, "$$")
                raise GrblNoAnswer(f"no settings from the GRBL controller within {self.reply_timeout_s:g} s "
                                   f"(--stage-reply-timeout)", port=self.port, command="$$")
            if line == "ok" or line.startswith("error:"):
                if not self._raw_settings:
                    strays.append(line)
                    continue
                if line != "ok":
                    raise GrblError(_code(line), self.port, "$$")
                break
            self._dispatch(line, "$$")
        for line in strays:
            self.stray_replies.append(line)
            self.log(f"grbl: ignored a reply to no line of ours ({line!r}: another sender's, or sent before this "
                     f"connection)")
        s = self._raw_settings
        i = self.index
        if 100 + i not in s:
            raise GrblConfigError(f"--stage-axis {self.axis}: the controller has no ${100 + i} setting, so no "
                                  f"{self.axis} axis (stock GRBL 1.1 has 3 axes, X Y Z)", port=self.port)
        missing = [k for k in (110 + i, 120 + i) if k not in s]
        if missing or s[100 + i] <= 0 or s[110 + i] <= 0 or s[120 + i] <= 0:
            raise GrblConfigError(f"the controller's ${100 + i}/${110 + i}/${120 + i} settings are missing or not "
                                  f"positive: not a usable GRBL axis", port=self.port, command="$$")
        self.settings = GrblSettings(
            steps_per_deg=s[100 + i], max_rate_deg_per_min=s[110 + i], accel_deg_per_s2=s[120 + i],
            max_travel_deg=s.get(130 + i, 0.0), report_inches=bool(s.get(13, 0)), status_mask=int(s.get(10, 1)),
            soft_limits=bool(s.get(20, 0)), hard_limits=bool(s.get(21, 0)), homing=bool(s.get(22, 0)),
            homing_dir_negative=bool(int(s.get(23, 0)) >> i & 1))
        floor = self.settings.half_step_deg + self.settings.report_resolution_deg / 2
        if self.tolerance_override_deg is not None:
            if self.tolerance_override_deg < self.settings.half_step_deg:
                raise GrblConfigError(f"--stage-tolerance {self.tolerance_override_deg:g}: finer than half a step "
                                      f"of this table ({self.settings.half_step_deg:.4f} deg at "
                                      f"${100 + i}={s[100 + i]:g} steps/deg)", port=self.port)
            self.tolerance_deg = self.tolerance_override_deg
        else:
            self.tolerance_deg = floor * 1.001
        self.log(f"grbl: {self.axis} axis ${100 + i}={s[100 + i]:g} steps/deg, ${110 + i}={s[110 + i]:g} deg/min, "
                 f"${120 + i}={s[120 + i]:g} deg/s^2; tolerance {self.tolerance_deg:.4f} deg")

    def _unlock_or_refuse(self) -> None:
        assert self.settings is not None
        if self._locked_message and self.settings.homing:
            why = ("it is locked since power-up or reset because homing is enabled ($22=1) and the table has not "
                   "been homed ([MSG:'$H'|'$X' to unlock])")
        elif self._locked_message:
            why = ("it was reset after an alarm ([MSG:'$H'|'$X' to unlock]); the table's position may be lost")
        elif self.settings.homing:
            # its [MSG:'$H'|'$X' to unlock] went by at power-up, before this connection listened
            why = ("homing is enabled ($22=1): it locks at power-up and after a reset until the table is homed "
                   "(or an earlier alarm is active)")
        else:
            why = "an alarm is active"
        if not self.unlock:
            raise GrblLocked(f"the turntable controller is in Alarm: {why}. Check the table, then home it ($H) "
                             f"or run with --stage-unlock to unlock it ($X)", "Alarm", self.port, "?")
        self.log(f"grbl: unlocking ($X) as --stage-unlock asks: {why}")
        self.command("$X")
        self._locked_message = False
        if self.query_status().state != "Idle":
            raise GrblLocked("the controller stayed in Alarm after $X", "Alarm", self.port, "$X")

    def _wait_still(self, status: GrblStatus) -> None:
        """At connect, another motion (a jog, a hold left over): wait for Idle, within a full turn's time."""
        limit = self.move_timeout_override_s or 120.0
        deadline = self.clock.monotonic() + limit
        self.log(f"grbl: the controller is in {status.state} at connect: waiting up to {limit:g} s for Idle")
        while status.state not in ("Idle", "Alarm"):
            if status.state in ("Check", "Sleep"):
                raise GrblStateError(f"the turntable controller is {STATE_MEANING[status.state]}", status.state,
                                     self.port, "?")
            if self.clock.monotonic() > deadline:
                raise GrblStateError(f"the turntable controller stayed in {status.state} for {limit:g} s at connect",
                                     status.state, self.port, "?")
            self.clock.sleep(self.poll_s)
            status = self.query_status()

    # --- the Stage interface ------------------------------------------------------------------------
    def move_timeout_s(self, distance_deg: float) -> float:
        """The deadline of a move: --stage-timeout, or 1.5 x GRBL's own trapezoid time plus margins."""
        if self.move_timeout_override_s is not None:
            return self.move_timeout_override_s
        assert self.settings is not None
        return 1.5 * self.settings.move_time_s(distance_deg) + 2.0 + self.reply_timeout_s

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        """Turn to ``heading_deg`` in machine coordinates and return once Idle there (at once if it is)."""
        status = self.status
        if self.connected and status is not None and status.state == "Idle" and self.position_deg is not None \
                and abs(self.position_deg - float(heading_deg)) <= self.tolerance_deg:
            self._drain("move")  # a reset or an alarm meanwhile is still seen
            if self.status is status:
                return
        self.finish_move(self.begin_move(heading_deg))

    def begin_move(self, heading_deg: float) -> Move:
        """Send the move to ``heading_deg`` and return at its ok, while the table turns.

        Machine coordinates, a rapid at $110/$120; :meth:`poll` says where it is, :meth:`finish_move` waits for the end.
        """
        if not self.connected:
            self.connect()
        assert self.settings is not None
        target = float(heading_deg)
        gcode = f"G21 G90 G53 G0 {self.axis}{target:.4f}"
        start = self.position_deg if self.position_deg is not None else target
        self._drain(gcode)  # a banner or an alarm that came while we were not listening: before moving
        sent = self.clock.monotonic()
        self.moving, self._target_deg = True, target  # from the line's sending: an end of the run now stops the axis
        try:
            self.command(gcode)
        except GrblReset:
            self.stop()  # a controller that rebooted may run this very line from its new zero
            raise
        return Move(target, start, gcode, self.clock.monotonic(), sent)

    def next_poll_s(self) -> float:
        """When the next status request is due at this stage's polling rate (the host's clock)."""
        return self._last_poll + self.poll_s

    def poll(self) -> PositionReport:
        """One status request (waiting for its turn at the polling rate): the position and when it was taken.

        A move's faults (Alarm, a reset) raise as they do in :meth:`finish_move`.
        """
        try:
            status = self.query_status()
        except GrblNoAnswer:
            self.stop()
            raise
        if status.state == "Alarm":
            raise GrblReset("the turntable controller went into Alarm during the move: its position may be lost",
                            port=self.port, command="?")
        if status.state == "Idle" and status.mpos_deg is not None and self._target_deg is not None and \
                abs(status.mpos_deg - self._target_deg) <= self.tolerance_deg:
            self.moving = False  # seen at rest at the move's target: nothing left to stop
        assert self.last_report is not None
        return self.last_report

    def finish_move(self, move: Move) -> None:
        """Wait until the table is Idle at the move's target (polls at the stage's rate), then settle."""
        assert self.settings is not None
        target, gcode, t_ok = move.target_deg, move.gcode, move.ok_time_s
        limit = self.move_timeout_s(target - move.start_deg)
        deadline = t_ok + limit
        announced: set[str] = set()
        # the polls are laid on a grid that has one just after the move's planned end
        expected_end = t_ok + self.settings.move_time_s(target - move.start_deg) + END_MARGIN_S
        next_poll = t_ok + (expected_end - t_ok) % self.poll_s
        if next_poll - t_ok < END_MARGIN_S:
            next_poll += self.poll_s
        while next_poll < self.clock.monotonic() - self.poll_s:
            next_poll += self.poll_s  # the caller polled during the move: stay on the grid
        while True:
            self.clock.sleep(max(next_poll - self.clock.monotonic(), 0.0))
            next_poll += self.poll_s
            try:
                status = self.query_status()
            except GrblNoAnswer:
                self.stop()
                raise
            now = self.clock.monotonic()
            if self._arrived(status, target, now - t_ok, gcode):
                self.moving = False
                if self.settle_s:
                    self.clock.sleep(self.settle_s)
                return
            if status.state in ("Hold", "Door", "Jog") and status.state not in announced:
                announced.add(status.state)
                self.log(f"grbl: the controller is in {status.state}: {STATE_MEANING[status.state]}; waiting "
                         f"up to {deadline - now:.0f} s more")
            if now > deadline:
                self.stop()
                raise GrblMoveError(f"the turntable did not reach {target:.4f} deg within {limit:.1f} s (at "
                                    f"{_fmt(status.mpos_deg)} deg, {status.state}); stopped it (feed hold, then "
                                    f"reset): the controller is now in Alarm", port=self.port, command=gcode)

    def _arrived(self, status: GrblStatus, target: float, since_ok_s: float, gcode: str) -> bool:
        """True once Idle at the target; raises for a state that ends the move."""
        position = status.mpos_deg
        if status.state == "Idle" and position is not None:
            if abs(position - target) <= self.tolerance_deg:
                return True
            if since_ok_s > IDLE_OFF_TARGET_GRACE_S:
                raise GrblMoveError(f"the turntable stopped at {position:.4f} deg, not {target:.4f} "
                                    f"(tolerance {self.tolerance_deg:.4f} deg)", port=self.port, command=gcode)
        elif status.state == "Alarm":
            raise GrblReset("the turntable controller went into Alarm during the move: its position may be "
                            "lost", port=self.port, command=gcode)
        elif status.state in ("Check", "Sleep"):
            raise GrblStateError(f"the turntable controller is {STATE_MEANING[status.state]}", status.state,
                                 self.port, gcode)
        elif status.state not in ("Run", "Home", "Idle", "Hold", "Door", "Jog"):
            raise GrblStateError(f"the turntable controller reports an unknown state {status.state!r}",
                                 status.state, self.port, gcode)
        return False

    def travel_window(self) -> TravelWindow | None:
        """The soft-limited travel ($20=1: -$13x..0, or 0..$13x as $23 homes); None with soft limits off or unread."""
        window = self.settings.travel_window_deg() if self.settings is not None else None
        if window is None or self.settings is None:
            return None
        return TravelWindow(window[0], window[1], limited_by="soft limits on ($20=1)",
                            set_by=f" (${130 + self.index}={self.settings.max_travel_deg:g})",
                            widen="set the axis' $13x to 360 or more (or $20=0)")

    def stop(self) -> None:
        """Stop the axis: a feed hold, then a soft reset once the hold is complete.

        The hold decelerates on the planner's ramp and keeps the position; once the controller reports the
        hold complete (Hold:0), or Idle, or its deceleration time has passed, Ctrl-X drops the rest of the
        move. The next move connects again.
        """
        v = (self.settings.max_rate_deg_per_min / 60.0) if self.settings else 0.0
        a = self.settings.accel_deg_per_s2 if self.settings else 1.0
        try:
            self._write(b"!", "!")
            deadline = self.clock.monotonic() + min(v / a + 0.5, 5.0)
            while self.clock.monotonic() < deadline:
                try:
                    status = self.query_status(timeout_s=min(self.reply_timeout_s, 0.5))
                except (GrblNoAnswer, GrblReset, GrblAlarm):
                    break
                if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0):
                    break
            self._write(b"\x18", "ctrl-x")
        except GrblPortError:
            pass
        self.moving = False
        self.connected = False

    def close(self) -> None:
        """Close the port (the controller keeps its state)."""
        try:
            self.serial.close()
        except (serial.SerialException, OSError):
            pass


def _fmt(value: float | None) -> str:
    return "?" if value is None else f"{value:.4f}"


def _code(line: str) -> int:
    try:
        return int(line.split(":", 1)[1].strip().split()[0])
    except (IndexError, ValueError):
        return -1
