"""A GRBL 1.1-compatible controller, simulated, that turns a simulated board.

Speaks what a turntable needs: G90/G91, G0/G1 with an axis word, F, '?' status reports,
$X unlock, $H homing, ctrl-X soft reset; trapezoidal moves at a speed and acceleration;
an optional soft limit that raises ALARM:2. Fed bytes, it answers bytes, in time.
"""

from __future__ import annotations

import math
import re

from .firmware import SimulatedBoard

AXES = "XYZA"
WORD = re.compile(r"([A-Z])\s*(-?\d+(?:\.\d*)?|-?\.\d+)")


class GrblSimulator:
    def __init__(self, board: SimulatedBoard, *, axis: str = "X", speed_deg_s: float = 90.0,
                 accel_deg_s2: float = 360.0, soft_limit_deg: float | None = None) -> None:
        self.board = board
        self.clock = board.clock
        self.axis = AXES.index(axis.upper())
        self.speed = speed_deg_s
        self.accel = accel_deg_s2
        self.soft_limit = soft_limit_deg
        self.position = [0.0] * 4
        self.absolute = True
        self.alarm: int | None = None
        self._move: tuple[float, float, float, float] | None = None  # start time, from, to, duration
        self._line = bytearray()
        self.motion_s_total = 0.0  # seconds spent moving
        self._out = bytearray(b"\r\nGrbl 1.1h ['$' for help]\r\n")

    # --- motion -----------------------------------------------------------------------------
    def _duration(self, distance: float) -> float:
        d = abs(distance)
        if d == 0:
            return 0.0
        ramp = self.speed * self.speed / self.accel
        if d >= ramp:
            return d / self.speed + self.speed / self.accel
        return 2.0 * math.sqrt(d / self.accel)

    def _where(self, now: float) -> float:
        assert self._move is not None
        start, a, b, duration = self._move
        t = min(max(now - start, 0.0), duration)
        if duration == 0:
            return b
        d = b - a
        sign = 1.0 if d >= 0 else -1.0
        dist = abs(d)
        ramp_t = min(self.speed / self.accel, duration / 2)
        v = self.accel * ramp_t
        if t < ramp_t:
            s = 0.5 * self.accel * t * t
        elif t > duration - ramp_t:
            s = dist - 0.5 * self.accel * (duration - t) ** 2
        else:
            s = 0.5 * self.accel * ramp_t ** 2 + v * (t - ramp_t)
        return a + sign * min(s, dist)

    def service(self) -> None:
        """Let time act: the axis moves, the board turns with it."""
        if self._move is not None:
            now = self.clock.monotonic()
            self.position[self.axis] = self._where(now)
            if now >= self._move[0] + self._move[3]:
                self.position[self.axis] = self._move[2]
                self._move = None
        self.board.set_runtime("heading_deg", self.position[self.axis] % 360.0)

    @property
    def state(self) -> str:
        if self.alarm is not None:
            return "Alarm"
        return "Run" if self._move is not None else "Idle"

    # --- bytes ------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        for byte in data:
            if byte == ord("?"):
                self.service()
                pos = ",".join(f"{p:.3f}" for p in self.position[:3]) + f",{self.position[3]:.3f}"
                self._out += f"<{self.state}|MPos:{pos}|FS:0,0>\r\n".encode()
            elif byte == 0x18:  # soft reset
                self._move = None
                self.alarm = None
                self._out += b"\r\nGrbl 1.1h ['$' for help]\r\n"
            elif byte in (ord("\n"), ord("\r")):
                if self._line:
                    self._execute(self._line.decode("ascii", "replace").strip().upper())
                    self._line.clear()
            elif len(self._line) < 256:
                self._line.append(byte)

    def read_output(self) -> bytes:
        self.service()
        out, self._out = bytes(self._out), bytearray()
        return out

    def _execute(self, line: str) -> None:
        self.service()
        if line == "$X":
            self.alarm = None
            self._out += b"[MSG:Caution: Unlocked]\r\nok\r\n"
            return
        if line == "$H":
            self.alarm = None
            self._start_move(0.0)
            self._out += b"ok\r\n"
            return
        if line.startswith("$"):
            self._out += b"error:3\r\n"
            return
        if self.alarm is not None:
            self._out += b"error:9\r\n"
            return
        words = WORD.findall(line.replace(" ", ""))
        if not words and line:
            self._out += b"error:1\r\n"
            return
        target = None
        for letter, value in words:
            v = float(value)
            if letter == "G" and v == 90:
                self.absolute = True
            elif letter == "G" and v == 91:
                self.absolute = False
            elif letter == "G" and v in (0, 1):
                pass
            elif letter == "F":
                pass
            elif letter in AXES:
                if AXES.index(letter) == self.axis:
                    target = v if self.absolute else self.position[self.axis] + v
            else:
                self._out += b"error:20\r\n"
                return
        if target is not None:
            if self.soft_limit is not None and abs(target) > self.soft_limit:
                self.alarm = 2
                self._out += b"ALARM:2\r\n"
                return
            self._start_move(target)
        self._out += b"ok\r\n"

    def _start_move(self, target: float) -> None:
        start = self.position[self.axis]
        self._move = (self.clock.monotonic(), start, target, self._duration(target - start))
        self.motion_s_total += self._move[3]
