"""Every message of the serial protocol as a frozen dataclass with exact byte layout.

PROTOCOL.md §4 is normative; this module is its executable form. ``pack()`` gives a
message's payload bytes, ``unpack(payload)`` the message; ``encode_message`` and
``decode_message`` add and interpret the frame header. Pure: no I/O.
"""

from __future__ import annotations

import enum
import functools
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, ParamSpec, Self, TypeVar

from . import PROTOCOL_VERSION, precompiled
from .framing import MAX_PAYLOAD, Frame, encode_frame

RESPONSE_BIT = 0x80


class MessageType(enum.IntEnum):
    """Message type codes (PROTOCOL.md §4); a reply's code has RESPONSE_BIT set."""

    PING = 0x01
    IDENTIFY = 0x02
    FLIP = 0x03
    SET_COMPENSATION = 0x04
    READ_RAW = 0x05
    READ_TEMPERATURE = 0x06
    READ_ACCEL = 0x07
    RUN_SEQUENCE = 0x08
    STREAM_START = 0x09
    STREAM_STOP = 0x0A
    CAL_INFO = 0x0B
    CAL_READ = 0x0C
    CAL_WRITE_BEGIN = 0x0D
    CAL_WRITE_DATA = 0x0E
    CAL_WRITE_COMMIT = 0x0F
    CAL_ERASE = 0x10
    RESET = 0x11
    GET_STATE = 0x12
    STREAM_DATA = 0x40  # unsolicited, board to host
    ERROR = 0xFF  # board to host, in place of a response


class ErrorCode(enum.IntEnum):
    """The codes an ERROR reply carries (PROTOCOL.md §4.20)."""

    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    BAD_ARGUMENT = 3
    NOT_FITTED = 4
    BUSY = 5
    UNSUPPORTED_VERSION = 6
    PAYLOAD_TOO_LARGE = 7
    STORAGE_ERROR = 8
    NO_CALIBRATION = 9
    WRITE_SEQUENCE = 10
    CRC_MISMATCH = 11
    STREAMING = 12
    HARDWARE_FAULT = 13


class Axis(enum.IntEnum):
    """A sensor axis and its bit in an axes mask (PROTOCOL.md §4.5)."""

    X = 0
    Y = 1
    Z = 2

    @property
    def bit(self) -> int:
        """This axis's bit in an axes mask."""
        return 1 << self.value


def axes_to_mask(axes: Iterable[Axis]) -> int:
    """The axes mask of a set of axes."""
    mask = 0
    for axis in axes:
        mask |= Axis(axis).bit
    return mask


def mask_to_axes(mask: int) -> tuple[Axis, ...]:
    """The axes of a mask, in mask-bit order."""
    return tuple(axis for axis in Axis if mask & axis.bit)


class Polarity(enum.IntEnum):
    """Magnetisation state of the sensors, as left by the last flip pulse."""

    SET = 1
    RESET = 2

    @property
    def sign(self) -> int:
        """+1 for SET, -1 for RESET: the sign the flip gives the bridge signal."""
        return 1 if self is Polarity.SET else -1


class Feature(enum.IntFlag):
    """IDENTIFY's feature bits: the optional parts a board has (PROTOCOL.md §4.2)."""

    NONE = 0
    ACCELEROMETER = 0x01
    TEMPERATURE = 0x02
    CAL_STORAGE = 0x04


class StreamFlag(enum.IntFlag):
    """STREAM_START's flags (PROTOCOL.md §4.9)."""

    NONE = 0
    FLIP = 0x01  # each sample is a SET and a RESET level per axis


class SequenceOp(enum.IntEnum):
    """The step operations of RUN_SEQUENCE (PROTOCOL.md §4.8)."""

    FLIP = 1  # arg_a: Polarity
    SETTLE = 2  # arg_b: microseconds
    SAMPLE = 3  # arg_a: axes mask, arg_b: averaging count


P = ParamSpec("P")
R = TypeVar("R")


class MessageError(ValueError):
    """A payload does not match its message type's layout."""


def _struct_errors_as_message_errors(function: Callable[P, R]) -> Callable[P, R]:
    """``function`` with struct.error raised as the MessageError every pack/unpack documents.

    struct.error is a field that does not fit its place or a payload too short for its layout.
    """
    @functools.wraps(function)
    def wrapped(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return function(*args, **kwargs)
        except struct.error as exc:
            owner = args[0] if isinstance(args[0], type) else type(args[0])
            raise MessageError(f"{owner.__name__}: {exc}") from None
    return wrapped


def shortest_f32(value: float) -> float:
    """The shortest decimal that is the same float32, so 2.048 reads back as 2.048."""
    packed = struct.pack("<f", value)
    for digits in range(1, 10):
        candidate = float(f"{value:.{digits}g}")
        if struct.pack("<f", candidate) == packed:
            return candidate
    return value


def _check_len(name: str, payload: bytes, expected: int) -> None:
    if len(payload) != expected:
        raise MessageError(f"{name} payload is {len(payload)} bytes, expected {expected}")


# the dataclasses below take their methods' code from firmware_protocol/dataclass_code.py instead of compiling it
# at every import (a quarter of `compass-bench info`'s start-up beyond numpy; issue 28): the same classes
_DATACLASS_CODE = precompiled.cached()


@dataclass(frozen=True)
class Message:
    """Base of every message: a type code and a fixed struct layout over the fields."""

    TYPE: ClassVar[int]
    STRUCT: ClassVar[struct.Struct | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Every subclass's own pack/unpack raises MessageError, never struct.error (as their docstrings say)."""
        super().__init_subclass__(**kwargs)
        if "pack" in cls.__dict__:
            cls.pack = _struct_errors_as_message_errors(cls.__dict__["pack"])  # type: ignore[method-assign]
        unpack = cls.__dict__.get("unpack")
        if isinstance(unpack, classmethod):
            cls.unpack = classmethod(_struct_errors_as_message_errors(unpack.__func__))  # type: ignore[assignment]

    @_struct_errors_as_message_errors
    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        assert self.STRUCT is not None
        return self.STRUCT.pack(*(getattr(self, f.name) for f in fields(self)))

    @classmethod
    def unpack(cls, payload: bytes) -> Self:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        assert cls.STRUCT is not None
        _check_len(cls.__name__, payload, cls.STRUCT.size)
        return cls(*cls.STRUCT.unpack(payload))


@dataclass(frozen=True)
class Empty(Message):
    """A message without payload."""

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> Self:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        _check_len(cls.__name__, payload, 0)
        return cls()


# --- requests -----------------------------------------------------------------------------

MAX_PING_DATA = 64


@dataclass(frozen=True)
class Ping(Message):
    """The PING request (PROTOCOL.md §4.1)."""

    TYPE: ClassVar[int] = MessageType.PING
    data: bytes = b""

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        if len(self.data) > MAX_PING_DATA:
            raise MessageError(f"ping data of {len(self.data)} bytes, at most {MAX_PING_DATA}")
        return bytes(self.data)

    @classmethod
    def unpack(cls, payload: bytes) -> Ping:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if len(payload) > MAX_PING_DATA:
            raise MessageError(f"Ping payload is {len(payload)} bytes, at most {MAX_PING_DATA}")
        return cls(bytes(payload))


@dataclass(frozen=True)
class Identify(Empty):
    """The IDENTIFY request (PROTOCOL.md §4.2)."""

    TYPE = MessageType.IDENTIFY


@dataclass(frozen=True)
class Flip(Message):
    """The FLIP request (PROTOCOL.md §4.3)."""

    TYPE: ClassVar[int] = MessageType.FLIP
    STRUCT = struct.Struct("<B")
    polarity: int


@dataclass(frozen=True)
class SetCompensation(Message):
    """The SET_COMPENSATION request (PROTOCOL.md §4.4)."""

    TYPE: ClassVar[int] = MessageType.SET_COMPENSATION
    STRUCT = struct.Struct("<Bi")
    axis: int
    dac_code: int


@dataclass(frozen=True)
class ReadRaw(Message):
    """The READ_RAW request (PROTOCOL.md §4.5)."""

    TYPE = MessageType.READ_RAW
    STRUCT = struct.Struct("<BH")
    axes_mask: int
    averaging: int


@dataclass(frozen=True)
class ReadTemperature(Empty):
    """The READ_TEMPERATURE request (PROTOCOL.md §4.6)."""

    TYPE = MessageType.READ_TEMPERATURE


@dataclass(frozen=True)
class ReadAccel(Message):
    """The READ_ACCEL request (PROTOCOL.md §4.7)."""

    TYPE = MessageType.READ_ACCEL
    STRUCT = struct.Struct("<H")
    averaging: int


@dataclass(frozen=True)
class SequenceStep:
    """One step of a RUN_SEQUENCE: an operation and its two arguments (PROTOCOL.md §4.8)."""

    op: int
    arg_a: int = 0
    arg_b: int = 0


_STEP = struct.Struct("<BBH")
MAX_SEQUENCE_STEPS = 16


@dataclass(frozen=True)
class RunSequence(Message):
    """The RUN_SEQUENCE request (PROTOCOL.md §4.8)."""

    TYPE = MessageType.RUN_SEQUENCE
    repeat: int
    steps: tuple[SequenceStep, ...]

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        if not 1 <= len(self.steps) <= MAX_SEQUENCE_STEPS:
            raise MessageError(f"a sequence has 1..{MAX_SEQUENCE_STEPS} steps, not {len(self.steps)}")
        out = struct.pack("<HB", self.repeat, len(self.steps))
        for step in self.steps:
            out += _STEP.pack(step.op, step.arg_a, step.arg_b)
        return out

    @classmethod
    def unpack(cls, payload: bytes) -> RunSequence:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if len(payload) < 3:
            raise MessageError(f"RunSequence payload is {len(payload)} bytes, at least 3")
        repeat, count = struct.unpack_from("<HB", payload)
        _check_len("RunSequence", payload, 3 + count * _STEP.size)
        steps = tuple(SequenceStep(*_STEP.unpack_from(payload, 3 + i * _STEP.size)) for i in range(count))
        return cls(repeat, steps)


@dataclass(frozen=True)
class StreamStart(Message):
    """The STREAM_START request (PROTOCOL.md §4.9)."""

    TYPE = MessageType.STREAM_START
    STRUCT = struct.Struct("<BBHI")
    axes_mask: int
    stream_flags: int
    averaging: int
    period_us: int


@dataclass(frozen=True)
class StreamStop(Empty):
    """The STREAM_STOP request (PROTOCOL.md §4.10)."""

    TYPE = MessageType.STREAM_STOP


@dataclass(frozen=True)
class CalInfo(Empty):
    """The CAL_INFO request (PROTOCOL.md §4.11)."""

    TYPE = MessageType.CAL_INFO


MAX_CAL_CHUNK = 512


@dataclass(frozen=True)
class CalRead(Message):
    """The CAL_READ request (PROTOCOL.md §4.12)."""

    TYPE = MessageType.CAL_READ
    STRUCT = struct.Struct("<HH")
    offset: int
    length: int


@dataclass(frozen=True)
class CalWriteBegin(Message):
    """The CAL_WRITE_BEGIN request (PROTOCOL.md §4.13)."""

    TYPE = MessageType.CAL_WRITE_BEGIN
    STRUCT = struct.Struct("<HHH")
    length: int
    record_crc: int
    record_format: int


@dataclass(frozen=True)
class CalWriteData(Message):
    """The CAL_WRITE_DATA request (PROTOCOL.md §4.14)."""

    TYPE = MessageType.CAL_WRITE_DATA
    offset: int
    data: bytes

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        if len(self.data) > MAX_CAL_CHUNK:
            raise MessageError(f"calibration chunk of {len(self.data)} bytes, at most {MAX_CAL_CHUNK}")
        return struct.pack("<H", self.offset) + bytes(self.data)

    @classmethod
    def unpack(cls, payload: bytes) -> CalWriteData:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if not 2 <= len(payload) <= 2 + MAX_CAL_CHUNK:
            raise MessageError(f"CalWriteData payload is {len(payload)} bytes, 2..{2 + MAX_CAL_CHUNK}")
        return cls(struct.unpack_from("<H", payload)[0], bytes(payload[2:]))


@dataclass(frozen=True)
class CalWriteCommit(Empty):
    """The CAL_WRITE_COMMIT request (PROTOCOL.md §4.15)."""

    TYPE = MessageType.CAL_WRITE_COMMIT


@dataclass(frozen=True)
class CalErase(Empty):
    """The CAL_ERASE request (PROTOCOL.md §4.16)."""

    TYPE = MessageType.CAL_ERASE


@dataclass(frozen=True)
class Reset(Empty):
    """The RESET request (PROTOCOL.md §4.17)."""

    TYPE = MessageType.RESET


@dataclass(frozen=True)
class GetState(Empty):
    """The GET_STATE request (PROTOCOL.md §4.18)."""

    TYPE = MessageType.GET_STATE


# --- responses ----------------------------------------------------------------------------

SERIAL_NUMBER_SIZE = 16


@dataclass(frozen=True)
class PingReply(Ping):
    """The board's reply to PING (PROTOCOL.md §4.1)."""

    TYPE = MessageType.PING | RESPONSE_BIT


@dataclass(frozen=True)
class IdentifyReply(Message):
    """The board's reply to IDENTIFY (PROTOCOL.md §4.2)."""

    TYPE = MessageType.IDENTIFY | RESPONSE_BIT
    STRUCT = struct.Struct("<BBBB16sIBBBB8fIIHHH")
    protocol_version: int
    firmware_major: int
    firmware_minor: int
    firmware_patch: int
    serial_number: str
    boot_counter: int
    axes_mask: int
    features: int
    adc_bits: int
    dac_bits: int
    adc_full_scale_v: float
    preamp_gain: float
    sensor_supply_v: float
    dac_full_scale_ma: float
    coil_field_factor_x_a_per_m_per_ma: float
    coil_field_factor_y_a_per_m_per_ma: float
    coil_field_factor_z_a_per_m_per_ma: float
    flip_current_a: float
    conversion_time_us: int
    flip_settle_us: int
    max_payload: int
    max_averaging: int
    cal_capacity: int

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        serial = self.serial_number.encode("ascii")
        if len(serial) > SERIAL_NUMBER_SIZE:
            raise MessageError(f"serial number longer than {SERIAL_NUMBER_SIZE} characters")
        values = [getattr(self, f.name) for f in fields(self)]
        values[4] = serial.ljust(SERIAL_NUMBER_SIZE, b"\x00")
        return self.STRUCT.pack(*values)

    @classmethod
    def unpack(cls, payload: bytes) -> IdentifyReply:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        _check_len(cls.__name__, payload, cls.STRUCT.size)
        values = list(cls.STRUCT.unpack(payload))
        raw_serial = values[4].split(b"\x00", 1)[0]
        try:
            values[4] = raw_serial.decode("ascii")
        except UnicodeDecodeError:
            raise MessageError("serial number is not ASCII") from None
        values = [shortest_f32(v) if isinstance(v, float) else v for v in values]
        return cls(*values)

    @property
    def firmware_version(self) -> str:
        """The firmware version as major.minor.patch."""
        return f"{self.firmware_major}.{self.firmware_minor}.{self.firmware_patch}"


@dataclass(frozen=True)
class FlipReply(Flip):
    """The board's reply to FLIP (PROTOCOL.md §4.3)."""

    TYPE = MessageType.FLIP | RESPONSE_BIT


@dataclass(frozen=True)
class SetCompensationReply(SetCompensation):
    """The board's reply to SET_COMPENSATION (PROTOCOL.md §4.4)."""

    TYPE = MessageType.SET_COMPENSATION | RESPONSE_BIT


def _pack_levels(mask: int, sums: tuple[int, ...]) -> bytes:
    if len(sums) != len(mask_to_axes(mask)):
        raise MessageError(f"{len(sums)} levels for axes mask 0x{mask:02X}")
    return struct.pack(f"<{len(sums)}i", *sums)


@dataclass(frozen=True)
class ReadRawReply(Message):
    """Sums (not means) of ``averaging`` conversions per axis, in ADC codes."""

    TYPE = MessageType.READ_RAW | RESPONSE_BIT
    axes_mask: int
    averaging: int
    polarity: int
    clipped_mask: int
    sums: tuple[int, ...]

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        return struct.pack("<BHBB", self.axes_mask, self.averaging, self.polarity, self.clipped_mask) + \
            _pack_levels(self.axes_mask, self.sums)

    @classmethod
    def unpack(cls, payload: bytes) -> ReadRawReply:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if len(payload) < 5:
            raise MessageError(f"ReadRawReply payload is {len(payload)} bytes, at least 5")
        mask, averaging, polarity, clipped = struct.unpack_from("<BHBB", payload)
        n = len(mask_to_axes(mask))
        _check_len(cls.__name__, payload, 5 + 4 * n)
        return cls(mask, averaging, polarity, clipped, struct.unpack_from(f"<{n}i", payload, 5))


@dataclass(frozen=True)
class ReadTemperatureReply(Message):
    """The board's reply to READ_TEMPERATURE (PROTOCOL.md §4.6)."""

    TYPE = MessageType.READ_TEMPERATURE | RESPONSE_BIT
    STRUCT = struct.Struct("<i")
    temperature_mdeg_c: int


@dataclass(frozen=True)
class ReadAccelReply(Message):
    """The board's reply to READ_ACCEL (PROTOCOL.md §4.7)."""

    TYPE = MessageType.READ_ACCEL | RESPONSE_BIT
    STRUCT = struct.Struct("<iii")
    x_ug: int
    y_ug: int
    z_ug: int


@dataclass(frozen=True)
class SequenceSample:
    """One SAMPLE step's result in a RUN_SEQUENCE reply: polarity, clipped axes and sums."""

    polarity: int
    clipped_mask: int
    sums: tuple[int, ...]


@dataclass(frozen=True)
class RunSequenceReply(Message):
    """Self-describing: the axes mask of every SAMPLE step precedes the data."""

    TYPE = MessageType.RUN_SEQUENCE | RESPONSE_BIT
    repeat: int
    sample_masks: tuple[int, ...]
    samples: tuple[SequenceSample, ...]  # repeat * len(sample_masks), in execution order

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        if len(self.samples) != self.repeat * len(self.sample_masks):
            raise MessageError("sample count is not repeat x samples per repetition")
        out = bytearray(struct.pack("<HB", self.repeat, len(self.sample_masks)))
        out += bytes(self.sample_masks)
        for i, sample in enumerate(self.samples):
            mask = self.sample_masks[i % len(self.sample_masks)]
            out += struct.pack("<BB", sample.polarity, sample.clipped_mask) + _pack_levels(mask, sample.sums)
        return bytes(out)

    @classmethod
    def unpack(cls, payload: bytes) -> RunSequenceReply:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if len(payload) < 3:
            raise MessageError(f"RunSequenceReply payload is {len(payload)} bytes, at least 3")
        repeat, per_rep = struct.unpack_from("<HB", payload)
        if len(payload) < 3 + per_rep:
            raise MessageError("RunSequenceReply truncated in its sample masks")
        masks = tuple(payload[3:3 + per_rep])
        sizes = [2 + 4 * len(mask_to_axes(m)) for m in masks]
        _check_len(cls.__name__, payload, 3 + per_rep + repeat * sum(sizes))
        pos = 3 + per_rep
        samples = []
        for _ in range(repeat):
            for mask in masks:
                n = len(mask_to_axes(mask))
                polarity, clipped = struct.unpack_from("<BB", payload, pos)
                sums = struct.unpack_from(f"<{n}i", payload, pos + 2)
                samples.append(SequenceSample(polarity, clipped, sums))
                pos += 2 + 4 * n
        return cls(repeat, masks, tuple(samples))


@dataclass(frozen=True)
class StreamStartReply(Message):
    """The board's reply to STREAM_START (PROTOCOL.md §4.9)."""

    TYPE = MessageType.STREAM_START | RESPONSE_BIT
    STRUCT = struct.Struct("<HHI")
    sample_size: int
    samples_per_frame: int
    period_us: int


@dataclass(frozen=True)
class StreamStopReply(Message):
    """The board's reply to STREAM_STOP (PROTOCOL.md §4.10)."""

    TYPE = MessageType.STREAM_STOP | RESPONSE_BIT
    STRUCT = struct.Struct("<II")
    samples_sent: int
    samples_dropped: int


@dataclass(frozen=True)
class CalInfoReply(Message):
    """The board's reply to CAL_INFO (PROTOCOL.md §4.11)."""

    TYPE = MessageType.CAL_INFO | RESPONSE_BIT
    STRUCT = struct.Struct("<BBIHHHH")
    valid: int
    active_slot: int  # 0 or 1; 0xFF when none is valid
    generation: int
    length: int
    record_crc: int
    record_format: int
    capacity: int


@dataclass(frozen=True)
class CalReadReply(Message):
    """The board's reply to CAL_READ (PROTOCOL.md §4.12)."""

    TYPE = MessageType.CAL_READ | RESPONSE_BIT
    offset: int
    data: bytes

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        return struct.pack("<H", self.offset) + bytes(self.data)

    @classmethod
    def unpack(cls, payload: bytes) -> CalReadReply:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if not 2 <= len(payload) <= 2 + MAX_CAL_CHUNK:
            raise MessageError(f"CalReadReply payload is {len(payload)} bytes, 2..{2 + MAX_CAL_CHUNK}")
        return cls(struct.unpack_from("<H", payload)[0], bytes(payload[2:]))


@dataclass(frozen=True)
class CalWriteBeginReply(Empty):
    """The board's reply to CAL_WRITE_BEGIN (PROTOCOL.md §4.13)."""

    TYPE = MessageType.CAL_WRITE_BEGIN | RESPONSE_BIT


@dataclass(frozen=True)
class CalWriteDataReply(Message):
    """The board's reply to CAL_WRITE_DATA (PROTOCOL.md §4.14)."""

    TYPE = MessageType.CAL_WRITE_DATA | RESPONSE_BIT
    STRUCT = struct.Struct("<HH")
    offset: int
    length: int


@dataclass(frozen=True)
class CalWriteCommitReply(Message):
    """The board's reply to CAL_WRITE_COMMIT (PROTOCOL.md §4.15)."""

    TYPE = MessageType.CAL_WRITE_COMMIT | RESPONSE_BIT
    STRUCT = struct.Struct("<I")
    generation: int


@dataclass(frozen=True)
class CalEraseReply(Empty):
    """The board's reply to CAL_ERASE (PROTOCOL.md §4.16)."""

    TYPE = MessageType.CAL_ERASE | RESPONSE_BIT


@dataclass(frozen=True)
class ResetReply(Empty):
    """The board's reply to RESET (PROTOCOL.md §4.17)."""

    TYPE = MessageType.RESET | RESPONSE_BIT


@dataclass(frozen=True)
class GetStateReply(Message):
    """The board's reply to GET_STATE (PROTOCOL.md §4.18)."""

    TYPE = MessageType.GET_STATE | RESPONSE_BIT
    STRUCT = struct.Struct("<BiiiB")
    polarity: int
    dac_code_x: int
    dac_code_y: int
    dac_code_z: int
    streaming: int


@dataclass(frozen=True)
class ErrorReply(Message):
    """The board's reply to ERROR (PROTOCOL.md §4.20)."""

    TYPE = MessageType.ERROR
    STRUCT = struct.Struct("<BBH")
    request_type: int
    code: int
    detail: int = 0


@dataclass(frozen=True)
class StreamData(Message):
    """Unsolicited frame of consecutive samples; the header's seq counts stream frames.

    Each sample: per axis in ``axes_mask`` the SET level (i32) and, with
    StreamFlag.FLIP, the RESET level (i32); then the temperature in centi-degC (i16).
    ``data`` holds the samples' bytes unparsed, so batch decoders can view it at once.
    """

    TYPE = MessageType.STREAM_DATA
    HEAD: ClassVar[struct.Struct] = struct.Struct("<IHBBI")
    first_counter: int
    sample_count: int
    axes_mask: int
    stream_flags: int
    dropped_total: int
    data: bytes = field(repr=False, default=b"")

    def pack(self) -> bytes:
        """The message's payload bytes.

        Raises:
            MessageError: a field does not fit its place in the layout.
        """
        if len(self.data) != self.sample_count * stream_sample_size(self.axes_mask, self.stream_flags):
            raise MessageError("stream data length is not sample_count x sample size")
        return self.HEAD.pack(self.first_counter, self.sample_count, self.axes_mask, self.stream_flags,
                              self.dropped_total) + bytes(self.data)

    @classmethod
    def unpack(cls, payload: bytes) -> StreamData:
        """The message a payload encodes.

        Raises:
            MessageError: the payload's length or contents do not match this message's layout.
        """
        if len(payload) < cls.HEAD.size:
            raise MessageError(f"StreamData payload is {len(payload)} bytes, at least {cls.HEAD.size}")
        first, count, mask, flags, dropped = cls.HEAD.unpack_from(payload)
        _check_len(cls.__name__, payload, cls.HEAD.size + count * stream_sample_size(mask, flags))
        return cls(first, count, mask, flags, dropped, bytes(payload[cls.HEAD.size:]))

    def samples(self) -> list[tuple[tuple[int, ...], int]]:
        """Per sample: the levels (SET, [RESET] per axis, in axis order) and centi-degC."""
        per_axis = 2 if self.stream_flags & StreamFlag.FLIP else 1
        n = len(mask_to_axes(self.axes_mask)) * per_axis
        fmt = struct.Struct(f"<{n}ih")
        return [(values[:-1], values[-1]) for values in fmt.iter_unpack(self.data)]


_DATACLASS_CODE.close()  # the last dataclass of this module is made


def stream_sample_size(axes_mask: int, stream_flags: int) -> int:
    """Bytes per stream sample for an axes mask and stream flags (PROTOCOL.md §4.9)."""
    per_axis = 2 if stream_flags & StreamFlag.FLIP else 1
    return 4 * per_axis * len(mask_to_axes(axes_mask)) + 2


def stream_samples_per_frame(axes_mask: int, stream_flags: int, max_payload: int = MAX_PAYLOAD) -> int:
    """Samples in a full stream frame of a board with this max_payload (PROTOCOL.md §4.9, §2.4)."""
    return (max_payload - StreamData.HEAD.size) // stream_sample_size(axes_mask, stream_flags)


def cal_chunk_limit(max_payload: int = MAX_PAYLOAD) -> int:
    """Largest CAL_READ / CAL_WRITE_DATA chunk for a board with this max_payload (PROTOCOL.md §4.12, §4.14)."""
    return min(MAX_CAL_CHUNK, max_payload - 2)


# --- registry -----------------------------------------------------------------------------

REQUESTS: dict[int, type[Message]] = {cls.TYPE: cls for cls in (
    Ping, Identify, Flip, SetCompensation, ReadRaw, ReadTemperature, ReadAccel, RunSequence,
    StreamStart, StreamStop, CalInfo, CalRead, CalWriteBegin, CalWriteData, CalWriteCommit,
    CalErase, Reset, GetState)}
REPLIES: dict[int, type[Message]] = {cls.TYPE: cls for cls in (
    PingReply, IdentifyReply, FlipReply, SetCompensationReply, ReadRawReply, ReadTemperatureReply,
    ReadAccelReply, RunSequenceReply, StreamStartReply, StreamStopReply, CalInfoReply, CalReadReply,
    CalWriteBeginReply, CalWriteDataReply, CalWriteCommitReply, CalEraseReply, ResetReply,
    GetStateReply, ErrorReply, StreamData)}
ALL_MESSAGES: dict[int, type[Message]] = {**REQUESTS, **REPLIES}


class UnknownMessageType(MessageError):
    """A frame's type code names no message of this protocol version."""

    def __init__(self, msg_type: int) -> None:
        super().__init__(f"unknown message type 0x{msg_type:02X}")
        self.msg_type = msg_type


def encode_message(message: Message, seq: int, flags: int = 0, version: int = PROTOCOL_VERSION) -> bytes:
    """Wire bytes (delimiter included) of ``message`` in a frame with ``seq`` and ``flags``."""
    payload = message.pack()
    if len(payload) > MAX_PAYLOAD:
        raise MessageError(f"{type(message).__name__} payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return encode_frame(Frame(msg_type=int(message.TYPE), seq=seq, payload=payload, flags=int(flags),
                              version=version))


def decode_message(frame: Frame) -> Message:
    """Interpret a frame's payload by its type; raises UnknownMessageType or MessageError."""
    cls = ALL_MESSAGES.get(frame.msg_type)
    if cls is None:
        raise UnknownMessageType(frame.msg_type)
    return cls.unpack(frame.payload)


# --- plain-data form (test vectors, logs) -------------------------------------------------------

MESSAGE_CLASSES: dict[str, type[Message]] = {cls.__name__: cls for cls in ALL_MESSAGES.values()}


def message_to_dict(message: Message) -> dict[str, Any]:
    """JSON-ready form: {"type": class name, field: value}; bytes as hex, nested steps and samples as dicts."""
    out: dict[str, Any] = {"type": type(message).__name__}
    for f in fields(message):
        value = getattr(message, f.name)
        if isinstance(value, (bytes, bytearray)):
            value = bytes(value).hex()
        elif isinstance(value, tuple):
            value = [(v.__dict__.copy() if hasattr(v, "__dict__") else v) for v in value]
            value = [{k: (list(x) if isinstance(x, tuple) else int(x)) for k, x in v.items()}
                     if isinstance(v, dict) else v for v in value]
        elif isinstance(value, enum.Enum):
            value = int(value.value)
        out[f.name] = value
    return out


def message_from_dict(data: dict[str, Any]) -> Message:
    """The message of a plain-data form (message_to_dict's inverse).

    Raises:
        MessageError: an unknown type name or a field the message does not have.
    """
    data = dict(data)
    name = data.pop("type")
    cls = MESSAGE_CLASSES.get(name)
    if cls is None:
        raise MessageError(f"no message named {name!r}")
    kwargs = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        if f.name == "data":
            value = bytes.fromhex(value)
        elif f.name == "steps":
            value = tuple(SequenceStep(**s) for s in value)
        elif f.name == "samples":
            value = tuple(SequenceSample(s["polarity"], s["clipped_mask"], tuple(s["sums"])) for s in value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
