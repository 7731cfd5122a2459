"""The typed compass board: every protocol command as a method, readings as frozen dataclasses.

Units are in names. Raw levels stay in ADC codes (means of the averaged conversions);
:class:`BoardInfo` converts them to volts and to bridge mV/V with the figures the
board reports about itself. Offset cancellation and everything else that is
signal processing belongs to bench/, not here.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from firmware_protocol import messages as m
from firmware_protocol import precompiled
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.framing import HeaderFlag
from firmware_protocol.messages import Axis, Polarity, SequenceOp, SequenceStep

from .clock import Clock, SystemClock
from .errors import (
    BoardResetError,
    CompassError,
    CompassTimeoutError,
    DeviceError,
    NotFittedError,
    PortSpecError,
    ProtocolError,
)
from .serial_link import SerialLink
from .timing import DEFAULT_RESET_WAIT_S as DEFAULT_RESET_WAIT_S  # re-exported: its callers import it from here
from .transport import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, FramedTransport, Transport

if TYPE_CHECKING:
    from firmware_protocol.batch import BatchResult

COMMAND_SLACK_S = 0.02  # PROTOCOL.md §6: response latency a board may add to the work itself
CAL_WRITE_ATTEMPTS = 3  # whole writes tried before "not written" (each BEGIN, DATA, COMMIT retried itself)
MAX_RESET_RECOVERIES = 4  # a board that resets this often in a row within one command is broken
NVM_WORK_S = 0.05  # PROTOCOL.md §6: CAL_WRITE_BEGIN, each CAL_WRITE_DATA, CAL_WRITE_COMMIT, CAL_ERASE
ACCEL_READING_S = 1e-3  # PROTOCOL.md §4.7: one accelerometer reading
BACKLOG_DRAIN_S = 10.0  # a foreign stream's queued frames ahead of our replies: 64 KiB at 115200 baud is 5.7 s
STOP_BACKLOG_S = 2.0  # a STREAM_STOP reply that does not overtake the frames queued before it (PROTOCOL.md §4.10)


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class BoardInfo:
    """What a board says about itself in IDENTIFY."""

    protocol_version: int
    firmware_version: str
    serial_number: str
    boot_counter: int
    axes: tuple[Axis, ...]
    accelerometer: bool
    adc_bits: int
    adc_full_scale_v: float
    preamp_gain: float
    sensor_supply_v: float
    dac_bits: int
    dac_full_scale_ma: float
    coil_field_factor_a_per_m_per_ma: tuple[float, ...]  # per fitted axis
    flip_current_a: float
    conversion_time_us: int
    flip_settle_us: int
    max_payload: int
    max_averaging: int
    cal_capacity: int
    temperature: bool = True  # a temperature sensor is fitted (Feature.TEMPERATURE)
    calibration_storage: bool = True  # calibration storage is fitted (Feature.CAL_STORAGE)

    @classmethod
    def from_reply(cls, r: m.IdentifyReply) -> BoardInfo:
        """The board's description from its IDENTIFY reply."""
        axes = m.mask_to_axes(r.axes_mask)
        factors = (r.coil_field_factor_x_a_per_m_per_ma, r.coil_field_factor_y_a_per_m_per_ma,
                   r.coil_field_factor_z_a_per_m_per_ma)
        return cls(r.protocol_version, r.firmware_version, r.serial_number, r.boot_counter, axes,
                   bool(r.features & m.Feature.ACCELEROMETER), r.adc_bits, r.adc_full_scale_v, r.preamp_gain,
                   r.sensor_supply_v, r.dac_bits, r.dac_full_scale_ma,
                   tuple(factors[a] for a in axes), r.flip_current_a, r.conversion_time_us, r.flip_settle_us,
                   r.max_payload, r.max_averaging, r.cal_capacity, bool(r.features & m.Feature.TEMPERATURE),
                   bool(r.features & m.Feature.CAL_STORAGE))

    @property
    def adc_lsb_v(self) -> float:
        """One ADC code in volts at the ADC input."""
        return self.adc_full_scale_v / float(1 << (self.adc_bits - 1))

    @property
    def adc_max_code(self) -> int:
        """The largest positive ADC code."""
        return (1 << (self.adc_bits - 1)) - 1

    def code_to_v(self, code: float) -> float:
        """ADC codes to volts at the ADC input."""
        return code * self.adc_lsb_v

    def code_to_bridge_mv_per_v(self, code: float) -> float:
        """ADC code to bridge output in mV per volt of supply, through the nominal preamp gain."""
        return self.code_to_v(code) / self.preamp_gain / self.sensor_supply_v * 1000.0

    def dac_code_to_ma(self, code: int) -> float:
        """A compensation DAC code to coil current in mA."""
        return code / float(1 << (self.dac_bits - 1)) * self.dac_full_scale_ma

    def ma_to_dac_code(self, current_ma: float) -> int:
        """A coil current in mA to the nearest DAC code (not clamped)."""
        return int(round(current_ma / self.dac_full_scale_ma * float(1 << (self.dac_bits - 1))))

    @property
    def dac_code_range(self) -> tuple[int, int]:
        """The DAC's lowest and highest code."""
        half = 1 << (self.dac_bits - 1)
        return -half, half - 1

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form, as `compass-bench info --json` prints it."""
        return {
            "protocol_version": self.protocol_version, "firmware_version": self.firmware_version,
            "serial_number": self.serial_number, "boot_counter": self.boot_counter,
            "axes": "".join(a.name.lower() for a in self.axes), "accelerometer": self.accelerometer,
            "adc_bits": self.adc_bits, "adc_full_scale_v": self.adc_full_scale_v,
            "preamp_gain": self.preamp_gain, "sensor_supply_v": self.sensor_supply_v,
            "dac_bits": self.dac_bits, "dac_full_scale_ma": self.dac_full_scale_ma,
            "coil_field_factor_a_per_m_per_ma": list(self.coil_field_factor_a_per_m_per_ma),
            "flip_current_a": self.flip_current_a, "conversion_time_us": self.conversion_time_us,
            "flip_settle_us": self.flip_settle_us, "max_payload": self.max_payload,
            "max_averaging": self.max_averaging, "cal_capacity": self.cal_capacity,
            "temperature": self.temperature, "calibration_storage": self.calibration_storage,
        }


@dataclass(frozen=True)
class RawReading:
    """Mean ADC code per axis at one polarity."""

    axes: tuple[Axis, ...]
    polarity: Polarity
    averaging: int
    level_code: tuple[float, ...]
    clipped: tuple[Axis, ...] = ()


@dataclass(frozen=True)
class FlippedReading:
    """One SET and one RESET level per axis (mean ADC codes), taken back to back."""

    axes: tuple[Axis, ...]
    averaging: int
    set_code: tuple[float, ...]
    reset_code: tuple[float, ...]
    clipped: tuple[Axis, ...] = ()


@dataclass(frozen=True)
class AccelReading:
    """Specific force along the board axes, g (level and at rest: (0, 0, -1))."""

    x_g: float
    y_g: float
    z_g: float

    def as_tuple(self) -> tuple[float, float, float]:
        """(x, y, z) in g."""
        return (self.x_g, self.y_g, self.z_g)


@dataclass(frozen=True)
class CalInfo:
    """What CAL_INFO says of the stored calibration: valid, slot, generation, format, length, CRC."""

    valid: bool
    slot: int | None
    generation: int
    length: int
    record_crc: int
    record_format: int
    capacity: int


@dataclass(frozen=True)
class BoardState:
    """The volatile state the board reports (GET_STATE): polarity and compensation codes."""

    polarity: Polarity
    dac_codes: tuple[int, int, int]
    streaming: bool


@dataclass(frozen=True)
class StreamConfig:
    """What a started stream delivers: axes, flip, averaging and the period the board uses."""

    axes: tuple[Axis, ...]
    flip: bool
    averaging: int
    period_us: int
    sample_size: int
    samples_per_frame: int


@dataclass
class _Applied:
    """State the host has set, to re-apply after a board reset."""

    polarity: Polarity | None = None
    dac_codes: dict[Axis, int] = field(default_factory=dict)


_DATACLASS_CODE.close()  # the last dataclass of this module is made


class CalNotWrittenError(CompassError):
    """A calibration write that did not take: the board's earlier record (or none) is intact."""


def request_work_s(message: m.Message, info: BoardInfo) -> float:
    """The work PROTOCOL.md §6 grants ``message`` beyond the 20 ms every request has.

    From ``info`` (IDENTIFY's figures): the conversions it asks for, a flip's settling, a sequence's steps, a
    memory write. The driver's deadlines and the conformance checker's answer-time check both take it from here.
    """
    conversion_s = info.conversion_time_us * 1e-6
    if isinstance(message, m.ReadRaw):
        return message.axes_mask.bit_count() * message.averaging * conversion_s
    if isinstance(message, m.ReadTemperature):
        return conversion_s
    if isinstance(message, m.ReadAccel):
        return message.averaging * ACCEL_READING_S
    if isinstance(message, m.Flip):
        return info.flip_settle_us * 1e-6
    if isinstance(message, m.RunSequence):
        return message.repeat * sum(_sequence_step_work_s(step, info) for step in message.steps)
    if isinstance(message, (m.CalWriteBegin, m.CalWriteData, m.CalWriteCommit, m.CalErase)):
        return NVM_WORK_S
    return 0.0


def _sequence_step_work_s(step: SequenceStep, info: BoardInfo) -> float:
    if step.op == SequenceOp.FLIP:
        return info.flip_settle_us * 1e-6
    if step.op == SequenceOp.SETTLE:
        return step.arg_b * 1e-6
    if step.op == SequenceOp.SAMPLE:
        return step.arg_a.bit_count() * step.arg_b * info.conversion_time_us * 1e-6
    return 0.0


class CompassBoard:
    """A compass board over a transport. Use :func:`open_board` to get one."""

    def __init__(self, transport: Transport, *, identify: bool = True,
                 reset_wait_s: float = DEFAULT_RESET_WAIT_S) -> None:
        self.transport = transport
        self.port = transport.port
        self.clock = transport.clock
        self._info: BoardInfo | None = None
        self._applied = _Applied()
        self.resets_detected = 0
        self._streaming = False
        self._state_lost = False  # a reset was seen and the host's state is not yet back on the board
        self._polarity_before_stream: Polarity | None = None
        self.stream_lost = False  # a reset ended a stream the host had started
        self.reset_wait_s = reset_wait_s
        self.foreign_stream_stopped = False
        # what an application keeps about this board for as long as it holds it (bench: its procedures'
        # BoardSession, the flip offset reference and the feedback loop); the driver never looks at it
        self.session: object | None = None
        if identify:
            self._wait_for_board(reset_wait_s)
            self._stop_foreign_stream()

    @property
    def endpoint(self) -> Any:
        """What the link moves bytes through: the pyserial port object or the I2C bus object (None for others).

        For tools that know what is behind it (the simulator's ``mocks.simulation_behind``); the driver
        itself never looks inside.
        """
        from .i2c_link import I2CLink
        link = self.transport.link
        return link.endpoint if isinstance(link, (SerialLink, I2CLink)) else None

    # --- plumbing -----------------------------------------------------------------------------
    # Board state is owned here, in one place. The board loses its volatile state (flip polarity,
    # compensation currents, stream) at every reset; the host learns of a reset from the RESET flag
    # of any reply, from an IDENTIFY reply whose boot counter changed (IDENTIFY clears the flag, so
    # whoever calls identify() must not swallow the news), or from an IDENTIFY reply that still
    # carries the flag. Whichever way, the state is re-applied before any reading is returned, and
    # a reply that came from a board that had lost its state is never returned.
    def _request(self, message: m.Message, *, idempotent: bool = True, work_s: float = 0.0) -> m.Message:
        name = m.MessageType(message.TYPE).name
        if self._state_lost:  # an earlier recovery was cut short (a lost reply): finish it first
            self._recover_from_reset(counted=True)
        for _ in range(MAX_RESET_RECOVERIES):
            reply = self.transport.request(message, idempotent=idempotent, work_s=work_s + COMMAND_SLACK_S)
            if not (reply.flags & HeaderFlag.RESET) or self._info is None:
                return reply.message
            # taken on a board that had lost its state: discarded, the state put back, asked again
            self._recover_from_reset()
            if not idempotent:
                raise BoardResetError("the board reset during this command; it was not repeated",
                                      port=self.port, command=name)
        raise BoardResetError("the board keeps resetting", port=self.port, command=name)

    def _identify_raw(self) -> tuple[BoardInfo, bool]:
        """IDENTIFY; returns the info and whether it shows a reset since the last one we saw."""
        reply = self.transport.request(m.Identify(), idempotent=True, work_s=COMMAND_SLACK_S)
        assert isinstance(reply.message, m.IdentifyReply)
        info = BoardInfo.from_reply(reply.message)
        previous = self._info
        self._info = info
        reset = previous is not None and (bool(reply.flags & HeaderFlag.RESET) or
                                          info.boot_counter != previous.boot_counter)
        return info, reset

    def _recover_from_reset(self, counted: bool = False) -> None:
        """Identify again and re-apply what the host had set: the board lost its state.

        Repeated until a whole re-apply went through without another reset. Until then
        ``_state_lost`` stays set, so a recovery an error cut short is finished before the next request.
        """
        if not counted:
            self._note_reset()
        for _ in range(MAX_RESET_RECOVERIES):
            self._identify_raw()
            if self.transport.last_flags & HeaderFlag.STREAMING:
                self._drop_lost_stream()  # started after the reset, on the state the board had lost
            if self._reapply():
                self._state_lost = False
                return
            self._note_reset()
        raise BoardResetError("the board keeps resetting while its state is re-applied", port=self.port)

    def _note_reset(self) -> None:
        self.resets_detected += 1
        self._state_lost = True
        self.stream_lost = self.stream_lost or self._streaming
        self._streaming = False

    def _drop_lost_stream(self) -> None:
        """Stop a stream that runs on lost state and forget every frame of it received so far."""
        self.transport.request(m.StreamStop(), idempotent=True, work_s=COMMAND_SLACK_S)
        self._streaming = False
        self.transport.forget_stream_frames()

    def _reapply(self) -> bool:
        """Put back the flip polarity and compensation currents; False when the board reset meanwhile."""
        requests: list[m.Message] = []
        if self._applied.polarity is not None:
            requests.append(m.Flip(self._applied.polarity))
        requests += [m.SetCompensation(axis, code) for axis, code in self._applied.dac_codes.items()]
        for request in requests:
            work_s = COMMAND_SLACK_S + (self._info.flip_settle_us * 1e-6
                                        if self._info and isinstance(request, m.Flip) else 0.0)
            try:
                reply = self.transport.request(request, idempotent=True, work_s=work_s)
            except DeviceError as exc:
                if exc.code != m.ErrorCode.STREAMING:
                    raise
                # a stream the host does not know of (its start's reply was lost): stopped, then on
                self._drop_lost_stream()
                reply = self.transport.request(request, idempotent=True, work_s=work_s)
            if reply.flags & HeaderFlag.RESET:
                return False
        return True

    @property
    def info(self) -> BoardInfo:
        """The board's IDENTIFY description (asked once, on first use)."""
        if self._info is None:
            self.identify()
        assert self._info is not None
        return self._info

    def _conversion_s(self, n_axes: int, averaging: int) -> float:
        info = self._info
        us = info.conversion_time_us if info else 1000
        return n_axes * averaging * us * 1e-6

    def _axes(self, axes: Iterable[Axis] | None) -> tuple[Axis, ...]:
        if axes is None:
            return self.info.axes
        out = tuple(Axis(a) for a in axes)
        missing = [a.name.lower() for a in out if a not in self.info.axes]
        if missing:
            raise CompassError(f"axis {','.join(missing)} is not fitted on this board (fitted: "
                               f"{''.join(a.name.lower() for a in self.info.axes)})", port=self.port)
        return out

    def _wait_for_board(self, wait_s: float) -> BoardInfo:
        """IDENTIFY, retried for up to ``wait_s``: a board may still be booting (PROTOCOL.md §3.5)."""
        deadline = self.clock.monotonic() + wait_s
        stopped = False
        while True:
            try:
                info = self.identify()
            except (CompassTimeoutError, ProtocolError) as exc:
                if not stopped and self.transport.sends_without_reply and self.transport.stats.stream_frames:
                    # another process left the board streaming and its backlog holds our replies back: stop
                    # it without waiting for the answer, which comes after the backlog (PROTOCOL.md §4.9)
                    stopped = self._stop_blindly()
                    deadline = max(deadline, self.clock.monotonic() + BACKLOG_DRAIN_S)
                    continue
                if not (stopped or isinstance(exc, CompassTimeoutError)) or self.clock.monotonic() >= deadline:
                    raise
            else:
                if stopped:
                    self.foreign_stream_stopped = True
                    self.transport.discard_stream()
                return info

    def _stop_blindly(self) -> bool:
        if not self.transport.sends_without_reply:
            return False
        self.transport.send_only(m.StreamStop())
        return True

    def _stop_foreign_stream(self) -> None:
        """A board left streaming (another process, an interrupted run): stop it and drop its frames."""
        if not self.transport.last_flags & HeaderFlag.STREAMING:
            return
        self.transport.request(m.StreamStop(), idempotent=True, work_s=STOP_BACKLOG_S)
        self.foreign_stream_stopped = True
        self.transport.discard_stream()

    def clamp_averaging(self, averaging: int) -> int:
        """A default averaging cut to what this board allows (an explicit one is checked, not cut)."""
        return max(1, min(int(averaging), self.info.max_averaging))

    def _check_averaging(self, averaging: int) -> int:
        if not 1 <= averaging <= self.info.max_averaging:
            raise CompassError(f"averaging {averaging} outside 1..{self.info.max_averaging}", port=self.port)
        return averaging

    # --- commands -----------------------------------------------------------------------------
    def identify(self) -> BoardInfo:
        """Ask the board who it is (IDENTIFY) and remember the answer.

        When the answer shows that the board reset (its boot counter changed, or the RESET flag),
        the state the host had set is re-applied before this returns.

        Raises:
            CompassError: the link failed, nothing answered in time, or the answer was not valid.
        """
        info, reset = self._identify_raw()
        if reset:
            self._note_reset()
        if self._state_lost:
            if self._reapply():
                self._state_lost = False
            else:
                self._recover_from_reset()
        assert self._info is not None
        return self._info

    def ping(self, data: bytes = b"") -> float:
        """Round trip in seconds; the echo is checked."""
        start = self.clock.monotonic()
        reply = self._request(m.Ping(data))
        assert isinstance(reply, m.PingReply)
        if reply.data != data:
            raise ProtocolError("ping echo differs from what was sent", port=self.port, command="PING")
        return self.clock.monotonic() - start

    def flip(self, polarity: Polarity) -> None:
        """Pulse the flip coils to ``polarity`` and wait the board's settle time.

        Raises:
            CompassError: the link failed, nothing answered in time, or the board refused.
        """
        polarity = Polarity(polarity)
        self._request(m.Flip(polarity), work_s=self.info.flip_settle_us * 1e-6)
        self._applied.polarity = polarity

    def set_compensation(self, axis: Axis, dac_code: int) -> None:
        """Set one axis's compensation coil DAC code.

        Raises:
            ValueError: the code is outside the DAC's range.
            CompassError: the link failed, nothing answered in time, or the board refused.
        """
        axis = self._axes([axis])[0]
        low, high = self.info.dac_code_range
        if not low <= dac_code <= high:
            raise CompassError(f"DAC code {dac_code} outside {low}..{high}", port=self.port,
                               command="SET_COMPENSATION")
        self._request(m.SetCompensation(axis, int(dac_code)))
        self._applied.dac_codes[axis] = int(dac_code)

    def compensation_code(self, axis: Axis) -> int | None:
        """The DAC code this host last set on the axis's compensation coil, or None.

        The code is re-applied after a board reset; None: none set since the board was opened.
        """
        return self._applied.dac_codes.get(Axis(axis))

    def set_compensation_ma(self, axis: Axis, current_ma: float) -> int:
        """Set one axis's compensation current in mA; returns the DAC code used.

        Raises:
            ValueError: the current is outside the DAC's range.
            CompassError: as set_compensation.
        """
        code = self.info.ma_to_dac_code(current_ma)
        self.set_compensation(axis, code)
        return code

    def read_raw(self, axes: Iterable[Axis] | None = None, averaging: int = 1) -> RawReading:
        """One polarity's levels of ``axes``, averaged over ``averaging`` conversions.

        Raises:
            ValueError: an averaging the board cannot do.
            CompassError: the link failed, nothing answered in time, or the board refused.
        """
        axes = self._axes(axes)
        self._check_averaging(averaging)
        reply = self._request(m.ReadRaw(m.axes_to_mask(axes), averaging),
                              work_s=self._conversion_s(len(axes), averaging))
        assert isinstance(reply, m.ReadRawReply)
        if reply.axes_mask != m.axes_to_mask(axes) or reply.averaging != averaging:
            raise ProtocolError("reply is for other axes or averaging than asked", port=self.port,
                                command="READ_RAW")
        return RawReading(axes, Polarity(reply.polarity), averaging,
                          tuple(s / averaging for s in reply.sums),
                          tuple(a for a in axes if reply.clipped_mask & a.bit))

    def _need(self, present: bool, part: str, command: str) -> None:
        if not present:
            raise NotFittedError(f"this board has no {part} (IDENTIFY's feature bits)", port=self.port,
                                 command=command)

    def read_temperature_c(self) -> float:
        """The board's temperature sensor, in degrees C.

        Raises:
            CompassError: no sensor is fitted (NotFittedError, nothing sent), or the command failed.
        """
        self._need(self.info.temperature, "temperature sensor", "READ_TEMPERATURE")
        reply = self._request(m.ReadTemperature(), work_s=self._conversion_s(1, 1))
        assert isinstance(reply, m.ReadTemperatureReply)
        return reply.temperature_mdeg_c / 1000.0

    def read_accel(self, averaging: int = 1) -> AccelReading:
        """The accelerometer, in g.

        Raises:
            CompassError: no accelerometer is fitted, or the command failed.
        """
        if not self.info.accelerometer:
            raise CompassError("no accelerometer is fitted on this board", port=self.port, command="READ_ACCEL")
        reply = self._request(m.ReadAccel(averaging), work_s=averaging * ACCEL_READING_S)
        assert isinstance(reply, m.ReadAccelReply)
        return AccelReading(reply.x_ug / 1e6, reply.y_ug / 1e6, reply.z_ug / 1e6)

    def run_sequence(self, steps: Sequence[SequenceStep], repeat: int = 1) -> m.RunSequenceReply:
        """Run flips and samples on the board in one command (PROTOCOL.md §4.8).

        Raises:
            CompassError: the link failed, nothing answered in time, or the board refused.
        """
        request = m.RunSequence(repeat, tuple(steps))
        reply = self._request(request, work_s=request_work_s(request, self.info))
        assert isinstance(reply, m.RunSequenceReply)
        flips = [s.arg_a for s in steps if s.op == SequenceOp.FLIP]
        if flips:
            self._applied.polarity = Polarity(flips[-1])
        return reply

    def read_flipped(self, axes: Iterable[Axis] | None = None, averaging: int = 16,
                     settle_us: int = 0) -> FlippedReading:
        """A SET level and a RESET level per axis in one measurement sequence (note eq. 4, 5)."""
        axes = self._axes(axes)
        self._check_averaging(averaging)
        mask = m.axes_to_mask(axes)
        steps = [SequenceStep(SequenceOp.FLIP, Polarity.SET), SequenceStep(SequenceOp.SETTLE, 0, settle_us),
                 SequenceStep(SequenceOp.SAMPLE, mask, averaging),
                 SequenceStep(SequenceOp.FLIP, Polarity.RESET), SequenceStep(SequenceOp.SETTLE, 0, settle_us),
                 SequenceStep(SequenceOp.SAMPLE, mask, averaging)]
        reply = self.run_sequence(steps)
        set_sample, reset_sample = reply.samples
        if set_sample.polarity != Polarity.SET or reset_sample.polarity != Polarity.RESET:
            raise ProtocolError("sequence samples came back with the wrong polarity", port=self.port,
                                command="RUN_SEQUENCE")
        clipped = tuple(a for a in axes if (set_sample.clipped_mask | reset_sample.clipped_mask) & a.bit)
        return FlippedReading(axes, averaging, tuple(s / averaging for s in set_sample.sums),
                              tuple(s / averaging for s in reset_sample.sums), clipped)

    def get_state(self) -> BoardState:
        """The board's volatile state as it reports it (GET_STATE).

        Raises:
            CompassError: the command failed.
        """
        reply = self._request(m.GetState())
        assert isinstance(reply, m.GetStateReply)
        return BoardState(Polarity(reply.polarity), (reply.dac_code_x, reply.dac_code_y, reply.dac_code_z),
                          bool(reply.streaming))

    def reset(self) -> None:
        """Reset the board; it answers first, then reboots (boot counter + 1, reset flag set).

        The board is deaf while it boots (and a USB-CDC board re-enumerates): IDENTIFY is
        retried for up to ``reset_wait_s``.
        """
        self._request(m.Reset(), idempotent=False)
        self._applied = _Applied()
        self._info = None
        self._state_lost = False
        self.clock.sleep(0.01)
        self._wait_for_board(self.reset_wait_s)

    # --- streaming ----------------------------------------------------------------------------
    def start_stream(self, axes: Iterable[Axis] | None = None, *, flip: bool = True, averaging: int = 1,
                     period_us: int = 0) -> StreamConfig:
        """Start the board's stream (PROTOCOL.md §4.9); returns what it will deliver.

        Raises:
            ValueError: an averaging or period the board cannot do.
            CompassError: the command failed.
        """
        axes = self._axes(axes)
        self._check_averaging(averaging)
        flags = m.StreamFlag.FLIP if flip else m.StreamFlag.NONE
        # frames of an earlier stream that came late are not this stream's samples
        self.transport.forget_stream_frames()
        self._polarity_before_stream = self._applied.polarity
        if flip:  # PROTOCOL.md §4.9: a FLIP stream leaves the polarity RESET (once it has sampled); set
            self._applied.polarity = Polarity.RESET  # first: a start whose reply is lost may have run
        try:
            reply = self._request(m.StreamStart(m.axes_to_mask(axes), int(flags), averaging, period_us))
        except DeviceError:
            self._applied.polarity = self._polarity_before_stream  # refused: it did not start
            raise
        assert isinstance(reply, m.StreamStartReply)
        self._streaming, self.stream_lost = True, False
        return StreamConfig(axes, flip, averaging, reply.period_us, reply.sample_size, reply.samples_per_frame)

    def stop_stream(self) -> tuple[int, int]:
        """Stop; returns (samples sent, samples dropped) as the board counted them."""
        reply = self._request(m.StreamStop(), work_s=STOP_BACKLOG_S)  # §4.10: it may wait behind queued frames
        assert isinstance(reply, m.StreamStopReply)
        if self._streaming and reply.samples_sent + reply.samples_dropped == 0:
            self._applied.polarity = self._polarity_before_stream  # it never sampled, so never flipped
        self._streaming = False
        return reply.samples_sent, reply.samples_dropped

    def stream_frames(self, timeout_s: float = 0.1) -> list[m.StreamData]:
        """The STREAM_DATA frames received within ``timeout_s``."""
        return self.transport.stream_frames(timeout_s)

    def read_stream_batch(self, timeout_s: float = 0.05) -> BatchResult:
        """The stream at wire speed: numpy arrays of every sample received (firmware_protocol.batch).

        Over I2C the FIFO's frames are turned into the same result.
        """
        from firmware_protocol.batch import decode_stream_buffer
        if isinstance(self.transport, FramedTransport):
            return self.transport.read_stream_batch(timeout_s)
        frames = self.transport.stream_frames(timeout_s)
        wire = b"".join(m.encode_message(f, 0) for f in frames)
        return decode_stream_buffer(wire)

    # --- calibration storage ------------------------------------------------------------------
    def _need_storage(self, command: str) -> None:
        if not self.info.calibration_storage:
            raise NotFittedError("this board has no calibration storage (IDENTIFY's feature bit 2 is clear): it "
                                 "cannot hold a calibration; keep it in a file and use --cal FILE", port=self.port,
                                 command=command)

    def cal_info(self) -> CalInfo:
        """What the board says of its stored calibration (CAL_INFO).

        Raises:
            CompassError: the command failed.
        """
        self._need_storage("CAL_INFO")
        r = self._request(m.CalInfo())
        assert isinstance(r, m.CalInfoReply)
        return CalInfo(bool(r.valid), None if r.active_slot == 0xFF else r.active_slot, r.generation, r.length,
                       r.record_crc, r.record_format, r.capacity)

    def cal_read(self) -> tuple[int, bytes] | None:
        """(record format, record bytes) of the active calibration, or None when there is none."""
        info = self.cal_info()
        if not info.valid:
            return None
        data = bytearray()
        limit = m.cal_chunk_limit(self.info.max_payload)  # PROTOCOL.md §2.4: this board's max_payload
        while len(data) < info.length:
            chunk = min(limit, info.length - len(data))
            r = self._request(m.CalRead(len(data), chunk))
            assert isinstance(r, m.CalReadReply)
            if r.offset != len(data) or len(r.data) != chunk:
                raise ProtocolError("calibration read came back out of order", port=self.port, command="CAL_READ")
            data += r.data
        if crc16_ccitt_false(bytes(data)) != info.record_crc:
            raise ProtocolError("calibration record read back with a bad CRC", port=self.port, command="CAL_READ")
        return info.record_format, bytes(data)

    def cal_write(self, record: bytes, record_format: int) -> int:
        """Write a record into the inactive slot and commit it; returns its generation.

        Atomic on the board: until the commit's slot header is whole, the old record stays
        the valid one (PROTOCOL.md §5). It returns once the board reports the record committed: the
        first non-BUSY CAL_INFO after the COMMIT reply shows it (§6 [R6-busy-commit]), and it reads back.
        """
        self._need_storage("CAL_WRITE_BEGIN")
        if not 0 < len(record) <= self.info.cal_capacity:
            raise CompassError(f"calibration record of {len(record)} bytes; this board holds 1.."
                               f"{self.info.cal_capacity}", port=self.port, command="CAL_WRITE_BEGIN")
        crc = crc16_ccitt_false(record)
        before = self.cal_info()
        last: CompassError | None = None
        for _ in range(CAL_WRITE_ATTEMPTS):
            try:
                generation = self._cal_write_once(record, record_format, crc)
                break
            except (CompassTimeoutError, BoardResetError, DeviceError) as exc:
                if isinstance(exc, DeviceError) and exc.code != m.ErrorCode.WRITE_SEQUENCE:
                    raise
                last = exc  # a lost reply, a reset mid-write: PROTOCOL.md §3.3 says ask CAL_INFO
            written = self._cal_written(before, len(record), crc, record_format)
            if written is not None:
                generation = written
                break
        else:
            assert last is not None
            old = f"the old record (generation {before.generation}) is intact" if before.valid else \
                "the board still holds no record"
            error = CalNotWrittenError(f"calibration not written: {old} ({last})", port=self.port,
                                       command="CAL_WRITE_COMMIT")
            error.exit_code = getattr(last, "exit_code", error.exit_code)
            raise error
        self._cal_committed(generation, len(record), crc, record_format)
        back = self.cal_read()
        if back is None or back != (record_format, record):
            raise ProtocolError("calibration read back differs from what was written", port=self.port,
                                command="CAL_WRITE_COMMIT")
        return generation

    def _cal_write_once(self, record: bytes, record_format: int, crc: int) -> int:
        """BEGIN, DATA, COMMIT; BEGIN and COMMIT are retried through the reply cache (PROTOCOL.md §3.3)."""
        self._request(m.CalWriteBegin(len(record), crc, record_format), work_s=NVM_WORK_S)
        limit = m.cal_chunk_limit(self.info.max_payload)  # PROTOCOL.md §2.4: this board's max_payload
        for offset in range(0, len(record), limit):
            chunk = record[offset:offset + limit]
            self._request(m.CalWriteData(offset, chunk), work_s=NVM_WORK_S)
        r = self._request(m.CalWriteCommit(), work_s=NVM_WORK_S)
        assert isinstance(r, m.CalWriteCommitReply)
        return int(r.generation)

    def _cal_committed(self, generation: int, length: int, crc: int, record_format: int) -> None:
        """Wait until the record is committed (PROTOCOL.md §6 [R6-busy-commit]), or raise.

        The COMMIT reply says the board took the commit; the first answer to CAL_INFO after it that is not
        BUSY (the transport resends through BUSY) reports what the memory holds. Only a record it reports
        is called written.
        """
        info = self.cal_info()
        if not (info.valid and info.generation == generation and info.length == length and info.record_crc == crc
                and info.record_format == record_format):
            raise CalNotWrittenError(f"the board took the commit (generation {generation}) but its memory holds "
                                     f"another record (generation {info.generation}, CRC 0x{info.record_crc:04X})"
                                     if info.valid else f"the board took the commit (generation {generation}) but "
                                     "its memory holds no valid record", port=self.port, command="CAL_INFO")

    def _cal_written(self, before: CalInfo, length: int, crc: int, record_format: int) -> int | None:
        """The generation of our record when CAL_INFO shows it committed, else None (PROTOCOL.md §3.3)."""
        try:
            info = self.cal_info()
        except CompassError as exc:
            raise CalNotWrittenError(f"the calibration write's outcome is unknown: the board does not say ({exc})",
                                     port=self.port, command="CAL_INFO") from None
        expected = before.generation + 1 if before.valid else None
        if info.valid and info.length == length and info.record_crc == crc and info.record_format == record_format \
                and (expected is None or info.generation == expected):
            return info.generation
        return None

    def cal_erase(self) -> None:
        """Erase the stored calibration (CAL_ERASE).

        Raises:
            CompassError: the command failed.
        """
        self._need_storage("CAL_ERASE")
        self._request(m.CalErase(), work_s=NVM_WORK_S)

    # --- life cycle ---------------------------------------------------------------------------
    def close(self) -> None:
        """Close the link; the board keeps its state."""
        self.transport.close()

    def __enter__(self) -> CompassBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_board(port: str, *, clock: Clock | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
               retries: int = DEFAULT_RETRIES, identify: bool = True, baudrate: int = 115200,
               serial_instance: Any = None, i2c_bus: Any = None, i2c_address: int | None = None,
               reset_wait_s: float = DEFAULT_RESET_WAIT_S) -> CompassBoard:
    """Open the board on ``port``.

    - with ``i2c_bus`` (any object with smbus2's ``i2c_rdwr``, e.g. a simulator's bus): I2C on that bus at
      ``i2c_address`` (default 0x2C); ``port`` is then only the name used in messages;
    - ``i2c:BUS[:ADDR]``: I2C over smbus2 on /dev/i2c-BUS (ADDR defaults to 0x2C);
    - ``i2c-tcp://HOST:PORT[?address=ADDR]``: I2C transfers over TCP (PROTOCOL.md §7.7), e.g. the C
      firmware's host build ``kmz_i2c_bridge``;
    - anything else: a device path or any pyserial URL (``mock://`` once ``mocks.register()`` ran).

    The driver knows no simulator scheme: whoever builds a bus object hands it over here.

    Raises:
        PortSpecError: the port string is empty or malformed.
        LinkError: the port or bus cannot be opened.
        CompassError: the board did not identify itself (timeout, garbage, an error reply).
    """
    if not port or not isinstance(port, str):
        raise PortSpecError("no port given")
    clock = clock or SystemClock()
    lowered = port.lower()
    if i2c_bus is not None or lowered.startswith(("i2c:", "i2c-tcp:")):
        from firmware_protocol.registers import DEFAULT_ADDRESS

        from .i2c_link import I2CLink, open_smbus, parse_i2c_port
        from .register_transport import RegisterTransport
        if i2c_bus is not None:
            bus, address = i2c_bus, DEFAULT_ADDRESS if i2c_address is None else i2c_address
        elif lowered.startswith("i2c-tcp:"):
            from .i2c_tcp_link import open_i2c_tcp
            bus, address = open_i2c_tcp(port)
        else:
            bus_number, address = parse_i2c_port(port)
            bus = open_smbus(bus_number, port)
        transport: Transport = RegisterTransport(
            I2CLink(port, bus, address, clock), clock=clock, timeout_s=timeout_s)
    else:
        link = SerialLink(port, baudrate=baudrate, serial_instance=serial_instance)
        transport = FramedTransport(link, clock=clock, timeout_s=timeout_s, retries=retries)
    try:
        return CompassBoard(transport, identify=identify, reset_wait_s=reset_wait_s)
    except BaseException:
        transport.close()
        raise
