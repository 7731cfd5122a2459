"""A GRBL 1.1h controller, simulated, turning a simulated board on one of its axes.

Modelled on GRBL 1.1h as documented (doc/markdown/interface.md, settings.md, commands.md and
the alarm/error tables), not on what any host expects of it:

- 3 axes (X Y Z) as stock GRBL; ``axes=4`` is a grblHAL-like variant with A.
- ``$``-settings with GRBL's defaults ($100=250 steps/mm, $110=500 mm/min, $120=10 mm/s^2,
  $130=200 mm, $10=1, $13=0, $20/$21/$22=0 ...), stored across resets and power cycles like
  EEPROM; a rotary table reads them as degrees.
- Moves are planned in whole steps (target = lround(value * $100) / $100) with a trapezoid of
  the axis' $110 rate and $120 acceleration; G0 rapids at $110, G1 at F.
- Modal state as GRBL keeps it: G20/G21, G90/G91, G54..G59 work offsets (persistent), G92
  (volatile), G53 machine-coordinate moves; reset restores the power-up modal defaults.
- Status reports ``<State|MPos:..|FS:..|WCO:..>`` (WPos instead with $10 bit 0 clear, Bf with
  bit 1, inches with $13=1, WCO every 10 (idle) / 30 (busy) reports, first after a reset).
- Real-time ``?``, ``!`` (feed hold: Hold:1 while decelerating, Hold:0 stopped), ``~`` (resume),
  Ctrl-X (soft reset: ALARM:3 if in motion, and Alarm survives the reset), 0x84 (safety door),
  0x85 (jog cancel).
- A soft-limit alarm ($20=1) prints ALARM:2 and [MSG:Reset to continue], then ignores
  everything, ``?`` included, until Ctrl-X; a $22=1 controller boots locked in Alarm with
  ``[MSG:'$H'|'$X' to unlock]`` and no ALARM line.
- Check mode ($C), sleep ($SLP), homing ($H, Home state), jogging ($J=).
- Optional Arduino reset on port open: the bootloader eats what arrives for ``bootloader_s``,
  then GRBL boots (position zeroed, as a power cycle).
- Output can be delayed (``latency_s``) and is paced at the line's baud rate.

The physical table angle is ``mount_deg + MPos``: a power cycle zeroes MPos where the table
stands, so GRBL's 0 is then wherever the table was. The board's heading follows the
physical angle continuously: a stream sample taken while the table turns sees the angle at the
moment it was taken (``physical_deg_at``), whenever the simulation gets round to computing it.
Everything runs on the board's injectable clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from .firmware import SimulatedBoard

VERSION = "1.1h"
BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
HAL_BANNER = b"\r\nGrblHAL 1.1f ['$' or '$HELP' for help]\r\n"
MM_PER_INCH = 25.4
MAX_STEP_RATE_HZ = 30000.0
LINE_BUFFER_SIZE = 80

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 0, 21: 0, 22: 0, 23: 0,
    24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0, 110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0, 130: 200.0, 131: 200.0, 132: 200.0,
}
INTEGER_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
FAST_TABLE = {110: 5400.0, 120: 180.0}  # 90 deg/s, 180 deg/s^2: `mock --grbl-fast`

MSG_UNLOCK = b"[MSG:'$H'|'$X' to unlock]\r\n"
MSG_RESET_TO_CONTINUE = b"[MSG:Reset to continue]\r\n"

# states
IDLE, RUN, HOLD, JOG, ALARM, DOOR, CHECK, HOME, SLEEP = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check",
                                                         "Home", "Sleep")


G_GROUPS: dict[float, str] = {
    0: "motion", 1: "motion", 2: "motion", 3: "motion", 80: "motion", 4: "nonmodal", 10: "nonmodal",
    28: "nonmodal", 30: "nonmodal", 53: "nonmodal", 92: "nonmodal", 92.1: "nonmodal", 17: "plane", 18: "plane",
    19: "plane", 20: "units", 21: "units", 90: "distance", 91: "distance", 93: "feedmode", 94: "feedmode",
    54: "coord", 55: "coord", 56: "coord", 57: "coord", 58: "coord", 59: "coord", 40: "cutter", 43.1: "tlo",
    49: "tlo", 61: "control"}


@dataclass
class _BlockWords:
    """One G-code block's words, sorted by what GRBL's parser does with them."""

    groups: set[str] = field(default_factory=set)
    motion: int | None = None
    non_modal: float | None = None
    units: int | None = None
    distance: int | None = None
    coord: int | None = None
    feed: float | None = None
    p: float | None = None
    l: float | None = None  # noqa: E741 - GRBL's L word
    axes: dict[int, float] = field(default_factory=dict)


def _words(text: str) -> list[tuple[str, float]] | int:
    """Letter-value pairs of a block (spaces and comments already gone), or GRBL's error 1/2."""
    words: list[tuple[str, float]] = []
    i = 0
    while i < len(text):
        letter = text[i]
        if not letter.isalpha():
            return 1
        j = i + 1
        while j < len(text) and (text[j].isdigit() or text[j] in ".-+"):
            j += 1
        if j == i + 1:
            return 2
        try:
            words.append((letter, float(text[i + 1:j])))
        except ValueError:
            return 2
        i = j
    return words


@dataclass
class _Phase:
    duration: float
    accel: float  # along the path


@dataclass
class _Block:
    """One planned straight move, in machine mm, with a piecewise-constant-acceleration profile."""

    start: list[float]
    end_steps: list[int]
    unit: list[float]
    length: float
    rate: float  # mm/s cruise
    accel: float  # mm/s^2
    jog: bool = False
    t0: float = 0.0
    s0: float = 0.0
    v0: float = 0.0
    phases: list[_Phase] = field(default_factory=list)
    stopping: bool = False  # a hold / door / jog cancel is decelerating it

    def plan_from_rest(self, now: float, s_from: float) -> None:
        """Accelerate from rest at s_from to the rate, cruise, and stop at the end."""
        d = max(self.length - s_from, 0.0)
        self.t0, self.s0, self.v0, self.stopping = now, s_from, 0.0, False
        if d <= 0:
            self.phases = []
            return
        v_peak = min(self.rate, math.sqrt(self.accel * d))
        t_acc = v_peak / self.accel
        cruise = max(d - v_peak * t_acc, 0.0) / self.rate if v_peak >= self.rate else 0.0
        self.phases = [_Phase(t_acc, self.accel), _Phase(cruise, 0.0), _Phase(t_acc, -self.accel)]

    def state_at(self, now: float) -> tuple[float, float, bool]:
        """(distance along, speed, finished) at ``now``."""
        t = now - self.t0
        s, v = self.s0, self.v0
        for ph in self.phases:
            if t <= ph.duration:
                return s + v * t + 0.5 * ph.accel * t * t, v + ph.accel * t, False
            s += v * ph.duration + 0.5 * ph.accel * ph.duration ** 2
            v += ph.accel * ph.duration
            t -= ph.duration
        return s, 0.0, True

    def end_time(self) -> float:
        return self.t0 + sum(ph.duration for ph in self.phases)

    def stop(self, now: float) -> None:
        """Decelerate to rest at the acceleration limit (a feed hold)."""
        s, v, _ = self.state_at(now)
        self.t0, self.s0, self.v0, self.stopping = now, s, v, True
        self.phases = [_Phase(v / self.accel if v > 0 else 0.0, -self.accel)]


class GrblSimulator:
    def __init__(self, board: SimulatedBoard, *, axis: str = "X", axes: int = 3,
                 settings: dict[int, float] | None = None, reset_on_open: bool = False, bootloader_s: float = 1.0,
                 latency_s: float = 0.0, baud: int = 115200, mount_deg: float = 0.0,
                 home_switch_deg: float = 0.0) -> None:
        if axes not in (3, 4):
            raise ValueError("a GRBL controller has 3 axes (stock GRBL 1.1) or 4 (grblHAL)")
        self.board = board
        self.clock = board.clock
        self.n_axes = axes
        self.letters = "XYZA"[:axes]
        axis = axis.upper()
        if axis not in self.letters:
            raise ValueError(f"the turntable axis {axis!r} is not one of this controller's axes {self.letters}")
        self.turn = self.letters.index(axis)
        self.banner = BANNER if axes == 3 else HAL_BANNER
        self.settings: dict[int, float] = dict(DEFAULT_SETTINGS)
        if axes == 4:
            self.settings.update({103: 250.0, 113: 500.0, 123: 10.0, 133: 200.0})
        self.settings.update(settings or {})
        self.coord_systems = [[0.0] * axes for _ in range(6)]  # G54..G59, kept in "EEPROM"
        self.reset_on_open = reset_on_open
        self.bootloader_s = bootloader_s
        self.latency_s = latency_s
        self.baud = baud
        self.mount_deg = mount_deg  # physical angle of the table where MPos is 0
        self.home_switch_deg = home_switch_deg
        self.motion_s_total = 0.0
        self.power_cycles = 0
        self.log: list[str] = []  # every line received, for tests
        self._out: list[tuple[float, bytes]] = []  # (due time, bytes)
        self._tx_free_at = 0.0
        self.steps = [0] * axes  # sys_position: survives a soft reset, not a power cycle
        self._motion: deque[_Block] = deque(maxlen=8)  # the blocks begun lately: where the table was, when
        self.state = IDLE
        self._boot(power_up=True, at=self.clock.monotonic(), print_banner=False)
        self._emit(self.banner + (MSG_UNLOCK if self.state == ALARM else b""))
        board.env.heading_motion = self.physical_deg_at  # the board turns with the table, continuously

    def mount(self, board: SimulatedBoard) -> None:
        """Another board in the fixture (the operator's swap): the table stays where it is and turns it."""
        self.board.env.heading_motion = None
        self.board = board
        self.clock = board.clock
        board.env.heading_motion = self.physical_deg_at
        board.set_runtime("heading_deg", self.physical_deg() % 360.0)

    # --- settings -------------------------------------------------------------------------------------
    def _spm(self, i: int) -> float:
        return float(self.settings[100 + i])

    def _rate(self, i: int) -> float:
        return float(self.settings[110 + i]) / 60.0

    def _acc(self, i: int) -> float:
        return float(self.settings[120 + i])

    def mpos(self) -> list[float]:
        return [self.steps[i] / self._spm(i) for i in range(self.n_axes)]

    def physical_deg(self) -> float:
        return self.mount_deg + self.mpos()[self.turn]

    def physical_deg_at(self, t: float) -> float:
        """The table's physical angle at time ``t`` (mod 360), in whole motor steps, from the motion
        planned: what a sensor sampled at ``t`` saw, whenever the simulation gets round to it."""
        begun = [b for b in self._motion if b.t0 <= t]
        if not begun:
            return (self._motion[0].start[self.turn] + self.mount_deg if self._motion else self.physical_deg()) % 360
        b = begun[-1]
        s, _, _ = b.state_at(t)
        spm = self._spm(self.turn)
        return (self.mount_deg + round((b.start[self.turn] + b.unit[self.turn] * s) * spm) / spm) % 360.0

    # --- boot and reset -----------------------------------------------------------------------------------
    def _modal_defaults(self) -> None:
        self.inches = False
        self.absolute = True
        self.motion = 0  # G0
        self.coord_index = 0  # G54
        self.feed = 0.0  # mm/min
        self.g92 = [0.0] * self.n_axes

    def _boot(self, *, power_up: bool, at: float, print_banner: bool = True) -> None:
        """A power-up (position zeroed) or a soft reset (position kept); booting until ``at``."""
        if power_up:
            self.mount_deg = self.physical_deg()  # the table stays where it is; GRBL's count starts again
            self.steps = [0] * self.n_axes
            self.state = ALARM if self.settings[22] else IDLE
        elif self.state in (ALARM, SLEEP):
            self.state = ALARM
        else:
            self.state = IDLE
        self.blocks: list[_Block] = []
        self._motion.clear()
        self.silenced = False  # a hard/soft limit alarm: only Ctrl-X is heard
        self.soft_limit_stopping = False  # a soft limit met in motion: decelerating before the alarm
        self.hold = False
        self.door = 0
        self.door_open = False
        self.home_until: float | None = None
        self.booting_until = at
        self._line = bytearray()
        self._overflow = False
        self._wco_counter = 0
        self._ovr_counter = 0
        self._modal_defaults()
        self._pending_banner = print_banner

    def _finish_boot(self, now: float) -> None:
        if self._pending_banner and now >= self.booting_until:
            self._pending_banner = False
            self._emit(self.banner + (MSG_UNLOCK if self.state == ALARM else b""), at=self.booting_until)

    def power_cycle(self, off_s: float = 0.5) -> None:
        """Power off and on: GRBL forgets where the table is; settings and G54..G59 stay."""
        now = self.clock.monotonic()
        self._service(now)
        self.power_cycles += 1
        self._out.clear()
        self._boot(power_up=True, at=now + off_s + self.bootloader_s)

    def port_opened(self) -> None:
        """The host opened the port: an Arduino's DTR line resets it into its bootloader."""
        if self.reset_on_open:
            self.power_cycle(off_s=0.0)

    def soft_reset(self) -> None:
        now = self.clock.monotonic()
        self._service(now)
        if self.state in (RUN, JOG, HOME) or (self.state in (HOLD, DOOR) and self.blocks):
            code = 6 if self.state == HOME else 3
            self._stop_motion_now(now)
            self.state = ALARM
            self._emit(f"ALARM:{code}\r\n".encode())
        self._boot(power_up=False, at=now)
        self._finish_boot(now)

    # --- motion ---------------------------------------------------------------------------------------
    def _stop_motion_now(self, now: float) -> None:
        if self.blocks:
            b = self.blocks[0]
            s, _, _ = b.state_at(now)
            self._set_position(b, s)
        self.blocks = []
        self._motion.clear()

    def _set_position(self, b: _Block, s: float) -> None:
        for i in range(self.n_axes):
            self.steps[i] = round((b.start[i] + b.unit[i] * s) * self._spm(i))

    def _service(self, now: float) -> None:
        """Let time act: boot, homing and the planner's blocks run; the board turns with the table."""
        if now < self.booting_until:
            return
        self._finish_boot(now)
        if self.home_until is not None and now >= self.home_until:
            self.home_until = None
            self.state = IDLE
            pulloff = float(self.settings[27])
            self.steps[self.turn] = round(-pulloff * self._spm(self.turn))
            self.mount_deg = self.home_switch_deg
            self._emit(b"ok\r\n", at=now)
        while self.blocks:
            b = self.blocks[0]
            s, _, done = b.state_at(now)
            if not done:
                self._set_position(b, s)
                break
            end = b.end_time()
            if b.stopping:  # a hold or a door has brought it to rest
                self._set_position(b, s)
                if b.jog:  # a jog cancel drops the jog
                    self.blocks = []
                    self.state = IDLE
                break
            self.steps = list(b.end_steps)
            self.blocks.pop(0)
            if self.blocks:
                nxt = self.blocks[0]
                nxt.start = self.mpos()
                nxt.plan_from_rest(end, 0.0)
                self._motion.append(nxt)
                self.motion_s_total += nxt.end_time() - nxt.t0
            elif self.state in (RUN, JOG):
                self.state = IDLE
        if self.soft_limit_stopping and not self._moving(now):
            self._soft_limit(at=self.blocks[0].end_time() if self.blocks else now)
        if self.state == DOOR and self.door == 2 and not self._moving(now):
            self.door = 1 if self.door_open else 0
        self.board.set_runtime("heading_deg", self.physical_deg() % 360.0)

    def _moving(self, now: float) -> bool:
        if not self.blocks:
            return False
        _, v, done = self.blocks[0].state_at(now)
        return not done and (v > 0 or not self.blocks[0].stopping)

    def _plan(self, target_mm: list[float], rate_mm_min: float | None, jog: bool = False) -> None:
        ends = [round(target_mm[i] * self._spm(i)) for i in range(self.n_axes)]
        start = self.blocks[-1].end_steps if self.blocks else self.steps
        delta = [(ends[i] - start[i]) / self._spm(i) for i in range(self.n_axes)]
        length = math.sqrt(sum(d * d for d in delta))
        if length == 0:
            return
        unit = [d / length for d in delta]
        rate = min((self._rate(i) / abs(u) for i, u in enumerate(unit) if u), default=1.0)
        if rate_mm_min is not None:
            rate = min(rate, rate_mm_min / 60.0)
        accel = min((self._acc(i) / abs(u) for i, u in enumerate(unit) if u), default=1.0)
        block = _Block([s / self._spm(i) for i, s in enumerate(start)], ends, unit, length, rate, accel, jog)
        now = self.clock.monotonic()
        self.blocks.append(block)
        if len(self.blocks) == 1:
            block.start = self.mpos()
            block.plan_from_rest(now, 0.0)
            self._motion.append(block)
            self.motion_s_total += block.end_time() - now
            if self.state == IDLE:
                self.state = JOG if jog else RUN
            if self.hold or self.state in (HOLD, DOOR):
                block.stop(now)

    # --- the serial line ------------------------------------------------------------------------------
    def _emit(self, data: bytes, at: float | None = None) -> None:
        now = self.clock.monotonic() if at is None else at
        start = max(now + self.latency_s, self._tx_free_at)
        self._tx_free_at = start + len(data) * 10.0 / self.baud
        self._out.append((self._tx_free_at, data))

    def read_output(self) -> bytes:
        now = self.clock.monotonic()
        self._service(now)
        ready = [d for t, d in self._out if t <= now]
        self._out = [(t, d) for t, d in self._out if t > now]
        return b"".join(ready)

    def next_output_time(self) -> float | None:
        return min((t for t, _ in self._out), default=None)

    def receive(self, data: bytes) -> None:
        now = self.clock.monotonic()
        self._service(now)
        for byte in data:
            if now < self.booting_until:
                continue  # the bootloader (or a board without power) eats it
            if self.state == SLEEP and byte != 0x18:
                if byte == ord("?"):
                    self._emit(self._status(now))
                continue
            if self.silenced and byte != 0x18:
                continue
            if byte == 0x18:
                self.soft_reset()
            elif byte == ord("?"):
                self._emit(self._status(now))
            elif byte == ord("!"):
                self.feed_hold()
            elif byte == ord("~"):
                self.cycle_start()
            elif byte == 0x84:
                self.open_door()
            elif byte == 0x85:
                if self.state == JOG and self.blocks:
                    self.blocks[0].stop(now)
                    self.blocks[1:] = []
            elif byte >= 0x80:
                pass  # overrides and other real-time codes: accepted, not modelled
            elif byte in (ord("\n"), ord("\r")):
                line = self._line.decode("ascii", "replace")
                overflow = self._overflow
                self._line.clear()
                self._overflow = False
                self._execute(line, overflow)
                self._service(self.clock.monotonic())
            elif len(self._line) >= LINE_BUFFER_SIZE - 1:
                self._overflow = True
            else:
                self._line.append(byte)

    # --- real-time commands -------------------------------------------------------------------------------
    def feed_hold(self) -> None:
        now = self.clock.monotonic()
        if self.state in (RUN, JOG) and self.blocks:
            if self.state == JOG:
                self.blocks[0].stop(now)
                self.blocks[1:] = []
                return
            self.blocks[0].stop(now)
            self.state = HOLD
        elif self.state == IDLE:
            self.state = HOLD  # GRBL accepts a hold while idle: Hold:0 until resumed

    def cycle_start(self) -> None:
        now = self.clock.monotonic()
        self._service(now)
        if self.state == HOLD and not self._moving(now) or self.state == DOOR and self.door == 0:
            if self.blocks:
                b = self.blocks[0]
                s, _, _ = b.state_at(now)
                b.plan_from_rest(now, s)
                self.motion_s_total += b.end_time() - now
                self.state = RUN
            else:
                self.state = IDLE

    def open_door(self) -> None:
        now = self.clock.monotonic()
        self._service(now)
        self.door_open = True
        if self.state in (IDLE, RUN, HOLD, JOG):
            moving = self._moving(now)
            if self.blocks:
                self.blocks[0].stop(now)
                if self.state == JOG:
                    self.blocks = self.blocks[:1]
            self.state = DOOR
            self.door = 2 if moving else 1

    def close_door(self) -> None:
        self._service(self.clock.monotonic())
        self.door_open = False
        if self.state == DOOR and self.door == 1:
            self.door = 0

    # --- status report ------------------------------------------------------------------------------------
    def _state_text(self, now: float) -> str:
        if self.state == HOLD:
            return f"Hold:{1 if self._moving(now) else 0}"
        if self.state == DOOR:
            return f"Door:{self.door}"
        return self.state

    def wco(self) -> list[float]:
        return [self.coord_systems[self.coord_index][i] + self.g92[i] for i in range(self.n_axes)]

    def _fmt(self, values: list[float]) -> str:
        if self.settings[13]:
            return ",".join(f"{v / MM_PER_INCH:.4f}" for v in values)
        return ",".join(f"{v:.3f}" for v in values)

    def _status(self, now: float) -> bytes:
        self._service(now)
        mpos = self.mpos()
        mask = int(self.settings[10])
        parts = [self._state_text(now)]
        if mask & 1:
            parts.append("MPos:" + self._fmt(mpos))
        else:
            parts.append("WPos:" + self._fmt([m - w for m, w in zip(mpos, self.wco())]))
        if mask & 2:
            parts.append(f"Bf:{15 - len(self.blocks)},128")
        speed = 0.0
        if self.blocks:
            _, v, done = self.blocks[0].state_at(now)
            speed = 0.0 if done else v * 60.0
        parts.append(f"FS:{speed / MM_PER_INCH:.1f},0" if self.settings[13] else f"FS:{speed:.0f},0")
        busy = self.state in (HOME, RUN, HOLD, JOG, DOOR)
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (30 if busy else 10) - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            parts.append("WCO:" + self._fmt(self.wco()))
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (20 if busy else 10) - 1
            parts.append("Ov:100,100,100")
        return ("<" + "|".join(parts) + ">\r\n").encode()

    # --- lines ---------------------------------------------------------------------------------------------
    def _reply(self, code: int) -> None:
        if code < 0:
            return  # answered already, later, or never (a soft-limit alarm)
        self._emit(b"ok\r\n" if code == 0 else f"error:{code}\r\n".encode())

    def _execute(self, raw: str, overflow: bool) -> None:
        self.log.append(raw)
        if self.state == HOME:
            return  # homing blocks the line loop; a host must not send during it
        if self.soft_limit_stopping:
            return  # GRBL is inside its soft-limit stop: lines wait, and the reset after it drops them
        if overflow:
            self._reply(11)
            return
        line: list[str] = []
        in_comment = False
        for ch in raw:
            if in_comment:
                in_comment = ch != ")"
            elif ch == "(":
                in_comment = True
            elif ch == ";":
                break
            elif ch > " ":
                line.append(ch.upper())
        text = "".join(line)
        if not text:
            self._reply(0)
            return
        if text[0] == "$":
            self._reply(self._system(text))
            return
        if self.state in (ALARM, JOG):
            self._reply(9)
            return
        self._reply(self._gcode(text))

    # --- '$' system commands -------------------------------------------------------------------------
    def _system(self, text: str) -> int:
        """One '$' line; 0 (ok), an error code, or -1 (answered already or later)."""
        if text.startswith("$J="):
            return 8 if self.state not in (IDLE, JOG) else self._gcode(text[3:], jog=True)
        anytime = {"$": self._sys_help, "$$": self._sys_settings, "$G": self._sys_modes, "$C": self._sys_check,
                   "$X": self._sys_unlock}
        if text in anytime:
            return anytime[text]()
        if self.state not in (IDLE, ALARM):
            return 8  # the rest only when Idle or in Alarm
        idle_or_alarm = {"$#": self._sys_params, "$H": self._sys_home, "$SLP": self._sys_sleep,
                         "$I": self._sys_info, "$N": self._sys_startup}
        if text in idle_or_alarm:
            return idle_or_alarm[text]()
        if text.startswith("$RST="):
            return self._sys_restore(text[5:])
        if "=" in text:
            return self._sys_store(*text[1:].split("=", 1))
        return 3

    def _sys_help(self) -> int:
        self._emit(b"[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]\r\n")
        return 0

    def _sys_settings(self) -> int:
        if self.state in (RUN, HOLD):
            return 8
        for key in sorted(self.settings):
            v = self.settings[key]
            shown = f"{int(v)}" if key in INTEGER_SETTINGS else f"{v:.3f}"
            self._emit(f"${key}={shown}\r\n".encode())
        return 0

    def _sys_modes(self) -> int:
        self._emit(f"[GC:G{self.motion} G{54 + self.coord_index} G17 G{20 if self.inches else 21} "
                   f"G{90 if self.absolute else 91} G94 M5 M9 T0 F{self.feed:.0f} S0]\r\n".encode())
        return 0

    def _sys_check(self) -> int:
        now = self.clock.monotonic()
        if self.state == CHECK:  # leaving check mode is a soft reset
            self._emit(b"[MSG:Disabled]\r\nok\r\n")
            self._boot(power_up=False, at=now)
            self._finish_boot(now)
            return -1  # the ok went out before the reset's banner
        if self.state != IDLE:
            return 8
        self.state = CHECK
        self._emit(b"[MSG:Enabled]\r\n")
        return 0

    def _sys_unlock(self) -> int:
        if self.state == ALARM:
            if self.door_open:
                return 13
            self._emit(b"[MSG:Caution: Unlocked]\r\n")
            self.state = IDLE
        return 0

    def _sys_params(self) -> int:
        zero = self._fmt([0.0] * self.n_axes)
        for k in range(6):
            self._emit(f"[G{54 + k}:{self._fmt(self.coord_systems[k])}]\r\n".encode())
        self._emit(f"[G28:{zero}]\r\n[G30:{zero}]\r\n[G92:{self._fmt(self.g92)}]\r\n[TLO:0.000]\r\n"
                   f"[PRB:{zero}:0]\r\n".encode())
        return 0

    def _sys_home(self) -> int:
        if not self.settings[22]:
            return 5
        now = self.clock.monotonic()
        distance = abs(self.physical_deg() - self.home_switch_deg)
        seek = float(self.settings[25]) / 60.0
        locate = float(self.settings[24]) / 60.0
        self.state = HOME
        self.home_until = now + distance / seek + 3 * float(self.settings[27]) / locate
        self.motion_s_total += self.home_until - now
        return -1  # ok when homing is done

    def _sys_sleep(self) -> int:
        self.state = SLEEP
        self._emit(b"ok\r\n[MSG:Sleeping]\r\n")
        return -1

    def _sys_info(self) -> int:
        self._emit(f"[VER:{VERSION}.20190830:]\r\n[OPT:V,15,128]\r\n".encode())
        return 0

    def _sys_startup(self) -> int:
        self._emit(b"$N0=\r\n$N1=\r\n")
        return 0

    def _sys_restore(self, what: str) -> int:
        if what not in ("$", "#", "*"):
            return 3
        self._emit(b"[MSG:Restoring defaults]\r\n")
        if what in ("$", "*"):
            keep = {k: v for k, v in self.settings.items() if k not in DEFAULT_SETTINGS}
            self.settings = dict(DEFAULT_SETTINGS) | keep
        if what in ("#", "*"):
            self.coord_systems = [[0.0] * self.n_axes for _ in range(6)]
        return 0

    def _sys_store(self, key_text: str, value_text: str) -> int:
        if key_text.startswith("N"):
            return 0  # a startup line: stored, never run here
        try:
            key = int(key_text)
            value = float(value_text)
        except ValueError:
            return 2
        code = self._setting_refused(key, value)
        if code:
            return code
        self.settings[key] = int(value) if key in INTEGER_SETTINGS else value
        return 0

    def _setting_refused(self, key: int, value: float) -> int:
        if key not in self.settings:
            return 3
        if value < 0:
            return 4
        if key == 20 and value and not self.settings[22]:
            return 10
        axis_key = key % 10 < self.n_axes and key // 10 in (10, 11, 12)
        if axis_key and key // 10 in (10, 11):
            steps = value if key // 10 == 10 else self.settings[key - 10]
            rate = value if key // 10 == 11 else self.settings[key + 10]
            if steps * rate / 60.0 > MAX_STEP_RATE_HZ:
                return 12
        if axis_key and value == 0:
            return 4  # not GRBL's exact check, but a zero would divide by zero here as there
        return 0

    # --- G-code ------------------------------------------------------------------------------------------
    def _gcode(self, text: str, jog: bool = False) -> int:
        """Parse and execute one block; 0 (ok) or an error code from GRBL's table."""
        words = _words(text)
        if isinstance(words, int):
            return words
        block = self._classify(words)
        if isinstance(block, int):
            return block
        if jog:
            if block.motion is not None or (block.non_modal is not None and block.non_modal != 53):
                return 16
            if block.feed is None:
                return 22
            if not block.axes:
                return 26
        else:
            self._apply_modes(block)
        code = self._non_modal(block)
        if code is not None:
            return code
        return self._move(block, jog)

    def _classify(self, words: list[tuple[str, float]]) -> _BlockWords | int:
        block = _BlockWords()
        for letter, value in words:
            if letter == "G":
                code = self._g_word(block, round(value, 1))
            elif letter in self.letters:
                k = self.letters.index(letter)
                code = 25 if k in block.axes else 0
                block.axes[k] = value
            elif letter in "FPL":
                setattr(block, {"F": "feed", "P": "p", "L": "l"}[letter], value)
                code = 0
            elif letter == "M":
                code = 0 if value in (0, 1, 2, 3, 4, 5, 7, 8, 9, 30, 56) else 20
            else:
                code = 0 if letter in "STN" else 20
            if code:
                return code
        return block

    @staticmethod
    def _g_word(block: _BlockWords, code: float) -> int:
        group = G_GROUPS.get(code)
        if group is None:
            return 20
        if group in block.groups:
            return 21
        block.groups.add(group)
        if group == "motion":
            block.motion = int(code)
        elif group == "nonmodal":
            block.non_modal = code
        elif group == "units":
            block.units = int(code)
        elif group == "distance":
            block.distance = int(code)
        elif group == "coord":
            block.coord = int(code) - 54
        return 0

    def _apply_modes(self, block: _BlockWords) -> None:
        if block.units is not None:
            self.inches = block.units == 20
        if block.distance is not None:
            self.absolute = block.distance == 90
        if block.coord is not None:
            self.coord_index = block.coord
        if block.feed is not None:
            self.feed = block.feed * (MM_PER_INCH if self.inches else 1.0)
        if block.motion is not None and block.motion in (0, 1, 80):
            self.motion = block.motion

    def _non_modal(self, block: _BlockWords) -> int | None:
        """G4, G10, G92, G28/G30: their answer; None for a block that may move."""
        scale = MM_PER_INCH if self.inches else 1.0
        nm = block.non_modal
        if nm == 4:
            return 0
        if nm == 10:
            if block.l not in (2, 20) or block.p is None or not 0 <= block.p <= 6:
                return 29 if block.p is not None and not 0 <= block.p <= 6 else 20
            index = self.coord_index if int(block.p) == 0 else int(block.p) - 1
            position = self._planned_position()
            for k, value in block.axes.items():
                self.coord_systems[index][k] = (value * scale if block.l == 2
                                                else position[k] - self.g92[k] - value * scale)
            return 0
        if nm == 92:
            position = self._planned_position()
            for k, value in block.axes.items():
                self.g92[k] = position[k] - self.coord_systems[self.coord_index][k] - value * scale
            return 0
        if nm == 92.1:
            self.g92 = [0.0] * self.n_axes
            return 0
        if nm in (28, 30):
            return 0 if not block.axes else 20  # no stored positions modelled
        return None

    def _move(self, block: _BlockWords, jog: bool) -> int:
        motion = block.motion if block.motion is not None else self.motion
        if motion in (2, 3):
            return 20  # arcs: not modelled for a turntable
        if block.non_modal == 53 and motion not in (0, 1):
            return 30
        if not block.axes:
            return 0
        if motion == 80:
            return 31
        units = block.units if block.units is not None else (20 if self.inches else 21)
        scale = MM_PER_INCH if units == 20 else 1.0
        target = self._target(block, scale, jog)
        rate = None
        if jog:
            rate = block.feed * scale if block.feed else None
        elif motion == 1:
            if self.feed <= 0:
                return 22
            rate = self.feed
        if self.settings[20] and self._beyond_travel(target):
            if jog:
                return 15
            self._soft_limit()
            return -1
        if self.state != CHECK:
            self._plan(target, rate, jog)
        return 0

    def _target(self, block: _BlockWords, scale: float, jog: bool) -> list[float]:
        """The block's end in machine mm: G53 as given, else through G90 (+ WCO) or G91."""
        distance = block.distance if block.distance is not None else (90 if self.absolute or jog else 91)
        position = self._planned_position()
        wco = self.wco()
        target = list(position)
        for k, value in block.axes.items():
            if block.non_modal == 53:
                target[k] = value * scale
            elif distance == 90:
                target[k] = value * scale + wco[k]
            else:
                target[k] = position[k] + value * scale
        return target

    def _planned_position(self) -> list[float]:
        steps = self.blocks[-1].end_steps if self.blocks else self.steps
        return [steps[i] / self._spm(i) for i in range(self.n_axes)]

    def _beyond_travel(self, target: list[float]) -> bool:
        mask = int(self.settings[23])
        for i, t in enumerate(target):
            travel = float(self.settings[130 + i])
            low, high = (0.0, travel) if mask & (1 << i) else (-travel, 0.0)
            if not low <= t <= high:
                return True
        return False

    def _soft_limit(self, at: float | None = None) -> None:
        """A target beyond the travel: in motion, first a controlled stop (a feed hold, no line heard
        meanwhile), then ALARM:2 and the critical lock; at rest, at once."""
        now = self.clock.monotonic()
        if self.blocks and self._moving(now):
            self.blocks[0].stop(now)
            self.blocks[1:] = []
            self.state = HOLD
            self.soft_limit_stopping = True
            return
        self._stop_motion_now(now)
        self.soft_limit_stopping = False
        self.state = ALARM
        self.silenced = True
        self._emit(b"ALARM:2\r\n" + MSG_RESET_TO_CONTINUE, at=at)


class GrblSerial:
    """A pyserial-like port in front of a :class:`GrblSimulator` (in-process, on its clock).

    Opening it is opening the port: an Arduino-style controller resets then. Reads wait on
    the simulator's clock, so a ManualClock makes a 200 s station run cost no wall time.
    """

    def __init__(self, sim: GrblSimulator, on_write: Callable[[bytes], None] | None = None) -> None:
        self.sim = sim
        self.clock = sim.clock
        self.timeout: float | None = 0
        self.is_open = True
        self.on_write = on_write
        self._rx = bytearray()
        sim.read_output()  # what came before the port opened is gone, as pyserial's open flushes it
        sim.port_opened()

    @property
    def in_waiting(self) -> int:
        self._rx += self.sim.read_output()
        return len(self._rx)

    def write(self, data: bytes) -> int:
        if self.on_write:
            self.on_write(bytes(data))
        self.sim.receive(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def read(self, n: int = 1) -> bytes:
        self._rx += self.sim.read_output()
        if not self._rx and self.timeout:
            due = self.sim.next_output_time()
            now = self.clock.monotonic()
            wait = self.timeout if due is None else min(self.timeout, max(due - now, 0.0))
            self.clock.sleep(max(wait, 1e-6))
            self._rx += self.sim.read_output()
        out = bytes(self._rx[:n])
        del self._rx[:n]
        return out

    def reset_input_buffer(self) -> None:
        self.sim.read_output()
        self._rx.clear()

    def close(self) -> None:
        self.is_open = False


def control(sim: GrblSimulator, args: list[str]) -> str:
    """``grbl ...`` on the simulator's control endpoint: one line in, one ``ok``/``error`` line out."""
    if args == ["power-cycle"]:
        sim.power_cycle()
        return "ok"
    if len(args) == 2 and args[0] == "latency":
        try:
            ms = float(args[1])
        except ValueError:
            return f"error grbl latency takes milliseconds, not {args[1]!r}"
        if not 0 <= ms <= 60000 or not math.isfinite(ms):
            return "error grbl latency: 0..60000 ms"
        sim.latency_s = ms / 1000.0
        return "ok"
    if args == ["hold"]:
        sim.feed_hold()
        return "ok"
    if args == ["resume"]:
        sim.cycle_start()
        return "ok"
    if args in (["door", "open"], ["door"]):
        sim.open_door()
        return "ok"
    if args == ["door", "close"]:
        sim.close_door()
        return "ok"
    if args == ["state"]:
        sim._service(sim.clock.monotonic())
        import json
        return "ok " + json.dumps({"state": sim._state_text(sim.clock.monotonic()), "mpos": sim.mpos(),
                                   "physical_deg": sim.physical_deg(), "power_cycles": sim.power_cycles})
    return ("error grbl commands: grbl power-cycle | grbl latency MS | grbl hold | grbl resume | "
            "grbl door open|close | grbl state")
