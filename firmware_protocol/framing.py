"""Serial frames: header, payload and CRC, COBS-stuffed and 0x00-delimited (PROTOCOL.md §2).

Pure functions and a small incremental decoder that is fed bytes and returns what
it found; nothing here touches a port.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from . import PROTOCOL_VERSION, precompiled
from .cobs import CobsDecodeError, cobs_decode, cobs_encode, cobs_max_encoded_length
from .crc import crc16_ccitt_false

HEADER = struct.Struct("<BBBHH")  # version, type, flags, sequence, payload length
HEADER_SIZE = HEADER.size  # 7
CRC_SIZE = 2
MAX_PAYLOAD = 1024
MAX_RAW_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
MAX_ENCODED_FRAME = cobs_max_encoded_length(MAX_RAW_FRAME)  # without the delimiter
DELIMITER = 0x00


class HeaderFlag(enum.IntFlag):
    """Bits of the header's flags byte, set by the board in every frame it sends."""

    NONE = 0
    RESET = 0x01  # the board has reset (booted) since the last IDENTIFY
    STREAMING = 0x02  # a stream is running
    CAL_VALID = 0x04  # the calibration storage holds a valid record


class FrameErrorKind(enum.Enum):
    """Why a receiver dropped a frame (PROTOCOL.md §2.5)."""

    COBS = "cobs"  # not a valid COBS block
    SHORT = "short"  # fewer bytes than a header and a CRC
    LENGTH = "length"  # header length disagrees with the bytes received (truncated or padded)
    CRC = "crc"  # CRC mismatch
    OVERSIZE = "oversize"  # more bytes than the largest frame before a delimiter


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class Frame:
    """One decoded frame: header fields and the raw payload (not yet interpreted)."""

    msg_type: int
    seq: int
    payload: bytes = b""
    flags: int = 0
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class FrameError:
    """A block between delimiters that was not a good frame; the decoder dropped it."""

    kind: FrameErrorKind
    detail: str
    length: int  # bytes dropped


_DATACLASS_CODE.close()  # the last dataclass of this module is made


class FrameDecodeError(ValueError):
    """Raised by :func:`decode_frame` for a single bad block."""

    def __init__(self, error: FrameError) -> None:
        super().__init__(f"{error.kind.value}: {error.detail}")
        self.error = error


def encode_frame(frame: Frame) -> bytes:
    """Wire bytes of ``frame``, delimiter included."""
    if len(frame.payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(frame.payload)} bytes exceeds the maximum of {MAX_PAYLOAD}")
    for name, value, top in (("version", frame.version, 0xFF), ("msg_type", frame.msg_type, 0xFF),
                             ("flags", frame.flags, 0xFF), ("seq", frame.seq, 0xFFFF)):
        if not 0 <= value <= top:
            raise ValueError(f"{name} {value} outside 0..{top}")
    raw = HEADER.pack(frame.version, frame.msg_type, int(frame.flags), frame.seq, len(frame.payload))
    raw += frame.payload
    raw += struct.pack("<H", crc16_ccitt_false(raw))
    return cobs_encode(raw) + b"\x00"


def decode_block(block: bytes) -> Frame:
    """Decode the bytes between two delimiters (delimiter excluded)."""
    if len(block) > MAX_ENCODED_FRAME:
        raise FrameDecodeError(FrameError(FrameErrorKind.OVERSIZE,
                                          f"{len(block)} bytes, at most {MAX_ENCODED_FRAME}", len(block)))
    try:
        raw = cobs_decode(block)
    except CobsDecodeError as exc:
        raise FrameDecodeError(FrameError(FrameErrorKind.COBS, str(exc), len(block))) from None
    if len(raw) < HEADER_SIZE + CRC_SIZE:
        raise FrameDecodeError(FrameError(FrameErrorKind.SHORT, f"{len(raw)} bytes after unstuffing",
                                          len(block)))
    version, msg_type, flags, seq, length = HEADER.unpack_from(raw)
    if len(raw) != HEADER_SIZE + length + CRC_SIZE:
        raise FrameDecodeError(FrameError(
            FrameErrorKind.LENGTH,
            f"header says {length} payload bytes, frame holds {len(raw) - HEADER_SIZE - CRC_SIZE}",
            len(block)))
    (crc_received,) = struct.unpack_from("<H", raw, len(raw) - CRC_SIZE)
    crc_computed = crc16_ccitt_false(raw[:-CRC_SIZE])
    if crc_received != crc_computed:
        raise FrameDecodeError(FrameError(
            FrameErrorKind.CRC, f"received 0x{crc_received:04X}, computed 0x{crc_computed:04X}", len(block)))
    return Frame(msg_type=msg_type, seq=seq, payload=raw[HEADER_SIZE:-CRC_SIZE], flags=flags, version=version)


def decode_frame(wire: bytes) -> Frame:
    """Decode exactly one frame's wire bytes, with or without its trailing delimiter."""
    if wire.endswith(b"\x00"):
        wire = wire[:-1]
    if b"\x00" in wire:
        raise FrameDecodeError(FrameError(FrameErrorKind.COBS, "delimiter inside the frame", len(wire)))
    return decode_block(wire)


class FrameDecoder:
    """Incremental decoder: feed it any chunks of the byte stream, get frames back.

    It resynchronises on every 0x00, so garbage costs at most the frame it lands in.
    Memory is bounded: a run of more than MAX_ENCODED_FRAME bytes without a
    delimiter is dropped as it arrives and reported once as OVERSIZE.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._overflowed = 0  # bytes dropped from the current over-long run
        self.frames_decoded = 0
        self.errors = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame | FrameError]:
        """Feed received bytes; returns the frames and frame errors they complete, in order."""
        out: list[Frame | FrameError] = []
        data = bytes(data)
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return out
            self._append(data[start:end])
            start = end + 1
            result = self._close_block()
            if result is not None:
                out.append(result)

    def _append(self, chunk: bytes) -> None:
        if self._overflowed:
            self._overflowed += len(chunk)
            return
        self._buffer += chunk
        if len(self._buffer) > MAX_ENCODED_FRAME:
            self._overflowed = len(self._buffer)
            self._buffer.clear()

    def _close_block(self) -> Frame | FrameError | None:
        if self._overflowed:
            dropped, self._overflowed = self._overflowed, 0
            self.errors += 1
            return FrameError(FrameErrorKind.OVERSIZE, f"{dropped} bytes without a delimiter", dropped)
        if not self._buffer:
            return None  # back-to-back delimiters: idle line, not an error
        block = bytes(self._buffer)
        self._buffer.clear()
        try:
            frame = decode_block(block)
        except FrameDecodeError as exc:
            self.errors += 1
            return exc.error
        self.frames_decoded += 1
        return frame

    @property
    def pending(self) -> int:
        """Bytes held waiting for a delimiter."""
        return len(self._buffer) + self._overflowed

    def take_partial(self) -> bytes:
        """Hand over the start of a frame held waiting for its delimiter, and forget it (for a batch reader)."""
        partial = bytes(self._buffer)
        self.reset()
        return partial

    def reset(self) -> None:
        """Forget any partial frame (after the link was reopened)."""
        self._buffer.clear()
        self._overflowed = 0
