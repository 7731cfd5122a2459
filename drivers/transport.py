"""Request/response over a byte link: framing, sequence numbers, deadlines, retries.

One request is in flight at a time. A reply is taken only if its CRC is good, its
sequence number is the request's and its type is the request's response (or ERROR);
anything else is stale or garbage and is discarded. Stream frames that arrive
meanwhile are kept for the reader. Idempotent requests are retried with the same
sequence number, so a board that did answer the first time answers again from its
cache without acting twice (PROTOCOL.md §3.3).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from firmware_protocol.batch import BatchResult

    from .i2c_link import I2CLink

from firmware_protocol import HIGHEST_VERSION, PROTOCOL_VERSIONS, precompiled
from firmware_protocol import messages as m
from firmware_protocol.framing import Frame, FrameDecoder, FrameError, HeaderFlag

from .clock import Clock, SystemClock
from .errors import CompassTimeoutError, DeviceError, ProtocolError
from .timing import DEFAULT_TIMEOUT_S as DEFAULT_TIMEOUT_S  # re-exported: its callers import it from here

DEFAULT_RETRIES = 4  # five attempts: a line losing 1 byte in 1000 still fails a command less than once in 10^5
BUSY_POLL_S = 0.002  # PROTOCOL.md §4.20: a BUSY request is resent unchanged after at least 1 ms ...
BUSY_LIMIT_S = 2.0  # ... for up to 2 s


class ByteLink(Protocol):
    """What the framed transport needs of a link: write, read with a deadline, discard, close."""

    port: str

    def write(self, data: bytes) -> None:
        """Send bytes."""
    def read(self, timeout_s: float) -> bytes:
        """Bytes that arrive within ``timeout_s`` (may be empty)."""
    def discard_input(self) -> None:
        """Drop unread input."""
    def close(self) -> None:
        """Close the link."""


class TransportStats(Protocol):
    """What every transport counts."""

    @property
    def requests(self) -> int:
        """Requests carried."""

    @property
    def stream_frames(self) -> int:
        """Stream frames received (or rebuilt from the board's FIFO)."""


class Transport(Protocol):
    """What CompassBoard needs of a transport, over serial or over I2C.

    :class:`FramedTransport` carries requests over a byte link (serial, any pyserial URL),
    ``RegisterTransport`` over the I2C register map (PROTOCOL.md §7). What one can do and the
    other cannot is declared, not probed: ``sends_without_reply`` says
    :meth:`send_only` writes a request without waiting for its answer (a framed line can; a register
    map cannot, its every command is a write, a poll and a read).
    """

    @property
    def port(self) -> str:
        """The port's name, for messages."""

    @property
    def clock(self) -> Clock:
        """The clock every deadline is on."""

    @property
    def link(self) -> ByteLink | I2CLink:
        """What moves the bytes."""

    @property
    def last_flags(self) -> int:
        """The header flags of the last reply (HeaderFlag)."""

    @property
    def stats(self) -> TransportStats:
        """Its counters."""

    @property
    def bytes_in(self) -> int:
        """Every byte read from the link (0 where the transport counts none)."""

    @property
    def sends_without_reply(self) -> bool:
        """:meth:`send_only` is available."""

    def request(self, message: m.Message, *, idempotent: bool, work_s: float = 0.0) -> Reply:
        """Send ``message`` and return its reply (DeviceError for an ERROR reply)."""

    def send_only(self, message: m.Message) -> None:
        """Write a request without waiting for its answer (only where ``sends_without_reply``)."""

    def forget_stream_frames(self) -> None:
        """Forget the stream frames kept so far (a new stream starts)."""

    def stream_frames(self, timeout_s: float) -> list[m.StreamData]:
        """Stream frames received within ``timeout_s``."""

    def discard_stream(self) -> int:
        """After a stream stopped: drop what is still on its way; the count dropped."""

    def close(self) -> None:
        """Close the link."""


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class Reply:
    """A decoded reply with the frame's header flags."""

    message: m.Message
    flags: int
    attempts: int


@dataclass
class LinkStats:
    """Counters of the framed transport: requests, retries, dropped frames, stale replies."""

    requests: int = 0
    retries: int = 0
    timeouts: int = 0
    frame_errors: int = 0
    stale_replies: int = 0
    stream_frames: int = 0
    busy: int = 0  # BUSY answers (PROTOCOL.md §6): the request was resent


_DATACLASS_CODE.close()  # the last dataclass of this module is made


class FramedTransport:
    """Requests and replies over a byte link (PROTOCOL.md §2-3): framing, deadlines, retries, stream frames."""

    sends_without_reply = True  # a request can go out with its answer left to the stream reader (send_only)

    def __init__(self, link: ByteLink, *, clock: Clock | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES, stream_backlog: int = 4096) -> None:
        self.link = link
        self.port = link.port
        self.clock = clock or SystemClock()
        self.timeout_s = timeout_s
        self.retries = retries
        self.decoder = FrameDecoder()
        self.stats = LinkStats()
        # PROTOCOL.md §3.3: seq starts at a random value, so a new connection's requests do not
        # repeat the previous connection's (whose last reply the board may still hold in its cache)
        self._seq = int.from_bytes(os.urandom(2), "little")  # the OS's random source, as secrets uses
        self._greeted = False  # the connection's first request, a PING with random bytes, has been answered
        self._stream: deque[tuple[m.StreamData, int]] = deque(maxlen=stream_backlog)
        self.last_flags = 0
        self._batch_carry = b""
        self.bytes_in = 0  # every byte read from the link
        self.version = HIGHEST_VERSION  # spoken until the board says otherwise (PROTOCOL.md §3.4)

    def next_seq(self) -> int:
        """The next request's sequence number (0..65535, the u16 wrapping: PROTOCOL.md §3.3)."""
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def greet(self) -> None:
        """Send the first request of a connection (PROTOCOL.md §3.3): a PING with 8 random bytes.

        No earlier connection's request can have matched it; from its answer on, the board's reply
        cache holds nothing of an earlier connection. Sent before the first request, whatever it is.

        Raises:
            CompassError: the link failed, nothing answered, or the echo differs.
        """
        self._greeted = True
        token = os.urandom(8)
        try:
            reply = self.request(m.Ping(token), idempotent=True)
        except BaseException:
            self._greeted = False
            raise
        if not isinstance(reply.message, m.PingReply) or reply.message.data != token:
            self._greeted = False
            raise ProtocolError("the first PING's echo differs from what was sent", port=self.port, command="PING")

    def request(self, message: m.Message, *, idempotent: bool, work_s: float = 0.0) -> Reply:
        """Send ``message`` and return its reply; raise DeviceError for an ERROR reply.

        Negotiates the protocol version on UNSUPPORTED_VERSION (a new ``seq``, so the board's reply
        cache cannot answer the old attempt) and resends a request the board answered BUSY.
        """
        if not self._greeted:
            self.greet()
        busy_until = self.clock.monotonic() + BUSY_LIMIT_S
        changes = 0
        seq: int | None = None
        while True:
            try:
                return self._request_once(message, idempotent=idempotent, work_s=work_s, busy_until=busy_until,
                                          seq=seq)
            except _VersionChange:
                changes += 1
                seq = None  # a new seq: the board's cache holds the refusal under the old one
                if changes > len(PROTOCOL_VERSIONS):
                    raise ProtocolError("the board keeps changing its protocol version", port=self.port,
                                        command=m.MessageType(message.TYPE).name) from None
            except _Busy as busy:
                self.stats.busy += 1
                self.clock.sleep(BUSY_POLL_S)  # BUSY: not executed and not cached; the same request again
                seq = busy.seq

    def _negotiate(self, reply: m.ErrorReply, board_version: int, name: str) -> None:
        low, high = reply.detail & 0xFF, reply.detail >> 8
        if not low or high < low:
            low = high = board_version
        common = [v for v in PROTOCOL_VERSIONS if low <= v <= high]
        if not common or max(common) == self.version:
            raise ProtocolError(f"the board speaks protocol versions {low}..{high}, this host "
                                f"{min(PROTOCOL_VERSIONS)}..{max(PROTOCOL_VERSIONS)}", port=self.port, command=name)
        self.version = max(common)

    def _request_once(self, message: m.Message, *, idempotent: bool, work_s: float, busy_until: float,
                      seq: int | None = None) -> Reply:
        name = m.MessageType(message.TYPE).name
        if seq is None:
            seq = self.next_seq()
        wire = m.encode_message(message, seq, version=self.version)
        if self._batch_carry:  # a stream frame's start the batch reader kept: its rest comes now
            for item in self.decoder.feed(self._batch_carry):
                if isinstance(item, Frame) and item.msg_type == m.MessageType.STREAM_DATA:
                    self._keep_stream(item)
            self._batch_carry = b""
        attempts = 1 + (self.retries if idempotent else 0)
        deadline_s = self.timeout_s + work_s
        self.stats.requests += 1
        errors_before = self.stats.frame_errors
        for attempt in range(1, attempts + 1):
            if attempt > 1:
                self.stats.retries += 1
            self.link.write(wire)
            frame = self._await(seq, int(message.TYPE), deadline_s, name)
            if frame is None:
                continue
            self.last_flags = frame.flags
            try:
                reply = m.decode_message(frame)
            except m.MessageError as exc:
                raise ProtocolError(f"malformed reply: {exc}", port=self.port, command=name) from None
            if isinstance(reply, m.ErrorReply):
                if reply.code == m.ErrorCode.UNSUPPORTED_VERSION:
                    self._negotiate(reply, frame.version, name)
                    raise _VersionChange()
                if reply.code == m.ErrorCode.BUSY and self.clock.monotonic() < busy_until:
                    raise _Busy(seq)
                raise device_error(reply, self.port, name)
            if frame.version != self.version:
                raise ProtocolError(f"the board answered in protocol version {frame.version}, asked in "
                                    f"{self.version}", port=self.port, command=name)
            return Reply(reply, frame.flags, attempt)
        self.stats.timeouts += 1
        tried = f" ({attempts} attempts)" if attempts > 1 else ""
        garbage = self.stats.frame_errors - errors_before
        if garbage:
            raise ProtocolError(f"no valid reply within {deadline_s:.3f} s{tried}, only {garbage} damaged or "
                                f"foreign frames: wrong baud rate, or not a compass board?",
                                port=self.port, command=name)
        raise CompassTimeoutError(f"no reply within {deadline_s:.3f} s{tried}; is a compass board on this port, "
                                  f"powered, at the right baud rate?", port=self.port, command=name)

    def _await(self, seq: int, msg_type: int, deadline_s: float, name: str) -> Frame | None:
        """The reply to ``seq``; every stream frame decoded on the way, after the reply too, is kept."""
        deadline = self.clock.monotonic() + deadline_s
        wanted = {msg_type | m.RESPONSE_BIT, int(m.MessageType.ERROR)}
        while True:
            remaining = deadline - self.clock.monotonic()
            if remaining <= 0:
                return None
            damaged = False
            found: Frame | None = None
            for item in self.decoder.feed(self._read(remaining)):
                if isinstance(item, FrameError):
                    self.stats.frame_errors += 1
                    damaged = True
                    continue
                if item.msg_type == m.MessageType.STREAM_DATA:
                    self._keep_stream(item)  # also the frames a reply overtook (PROTOCOL.md §4.10)
                    continue
                if found is not None or item.seq != seq or item.msg_type not in wanted:
                    self.stats.stale_replies += 1
                    continue
                found = item
            if found is not None:
                return found
            if damaged and not self.decoder.pending:
                return None  # most likely our reply, damaged: ask again now (the board answers from its cache)

    def _keep_stream(self, frame: Frame) -> None:
        try:
            data = m.decode_message(frame)
        except m.MessageError:
            self.stats.frame_errors += 1
            return
        assert isinstance(data, m.StreamData)
        self.stats.stream_frames += 1
        self._stream.append((data, frame.flags))

    def forget_stream_frames(self) -> None:
        """Forget stream frames kept so far (a new stream starts: the last one's tail is not its data)."""
        self._stream.clear()
        self._batch_carry = b""

    def send_only(self, message: m.Message) -> None:
        """Write a request without waiting for its answer (a STREAM_STOP to a board whose backlog is ahead)."""
        self.link.write(m.encode_message(message, self.next_seq(), version=self.version))

    def stream_frames(self, timeout_s: float) -> list[m.StreamData]:
        """Stream frames received so far, waiting up to ``timeout_s`` if there are none yet."""
        if not self._stream:
            deadline = self.clock.monotonic() + timeout_s
            while not self._stream:
                remaining = deadline - self.clock.monotonic()
                if remaining <= 0:
                    break
                for item in self.decoder.feed(self._read(remaining)):
                    if isinstance(item, FrameError):
                        self.stats.frame_errors += 1
                    elif item.msg_type == m.MessageType.STREAM_DATA:
                        self._keep_stream(item)
                    else:
                        self.stats.stale_replies += 1
        # frames a board sent before the host had identified it after a reset were taken with the
        # board's state lost (the RESET flag): never returned
        out = [data for data, flags in self._stream if not flags & HeaderFlag.RESET]
        self._stream.clear()
        return out

    def discard_stream(self, quiet_s: float = 0.05, limit_s: float = 2.0) -> int:
        """Read and drop what a stopped stream still had on its way, until the line is quiet; returns the count.

        Also forgets the frames kept so far: a new stream's samples never include an earlier one's tail.
        """
        deadline = self.clock.monotonic() + limit_s
        dropped = 0
        while self.clock.monotonic() < deadline:
            data = self._read(quiet_s)
            if not data:
                break
            dropped += sum(1 for item in self.decoder.feed(data) if isinstance(item, Frame))
        dropped += len(self._stream)
        self._stream.clear()
        self._batch_carry = b""
        return dropped

    def read_stream_batch(self, timeout_s: float) -> BatchResult:
        """Raw bytes to numpy arrays at wire speed (firmware_protocol.batch): for long streams.

        Returns a BatchResult; any partial frame is carried over to the next call.
        """
        from firmware_protocol.batch import decode_stream_buffer
        if self._stream:  # frames the incremental decoder already parsed while a reply was awaited
            pending = b"".join(m.encode_message(d, 0, f) for d, f in self._stream)
            self._stream.clear()
        else:
            pending = b""
        data = self._read(timeout_s)
        partial = b""
        if self.decoder.pending:  # the incremental decoder holds a frame's start: the batch reader takes it
            partial = self.decoder.take_partial()
        # in stream order: what the batch reader kept (only when no request came between), the frames
        # parsed while a reply was awaited, a frame the incremental decoder had begun, then the new bytes
        result = decode_stream_buffer(pending + partial + data, carry=self._batch_carry)
        self._batch_carry = result.rest[-8192:] if len(result.rest) > 8192 else result.rest
        self.stats.frame_errors += result.bad_blocks
        self.stats.stream_frames += result.frames - result.other_frames
        return result

    def _read(self, timeout_s: float) -> bytes:
        data = self.link.read(timeout_s)
        self.bytes_in += len(data)
        return data

    def close(self) -> None:
        """Close the link."""
        self.link.close()


class _VersionChange(Exception):
    """The board asked for another protocol version; the request goes again in it."""


class _Busy(Exception):
    """The board answered BUSY: the request goes again unchanged, same seq (PROTOCOL.md §4.20)."""

    def __init__(self, seq: int) -> None:
        super().__init__(seq)
        self.seq = seq


def device_error(reply: m.ErrorReply, port: str, command: str) -> DeviceError:
    """The DeviceError for an ERROR reply: the code named, with a hint of what it means (PROTOCOL.md §4.20)."""
    try:
        code = m.ErrorCode(reply.code)
        label = code.name
    except ValueError:
        label = f"error code {reply.code}"
    hints: dict[int, str] = {
        m.ErrorCode.NOT_FITTED: "that part is not fitted on this board",
        m.ErrorCode.BAD_ARGUMENT: "an argument is out of the board's range",
        m.ErrorCode.NO_CALIBRATION: "the board holds no calibration",
        m.ErrorCode.STREAMING: "stop the stream first",
        m.ErrorCode.HARDWARE_FAULT: "a part on the board (its ADC, a bus) did not answer: check the board's front end",
        m.ErrorCode.UNSUPPORTED_VERSION: f"the board supports protocol versions {reply.detail & 0xFF}.."
                                         f"{reply.detail >> 8}",
    }
    hint = hints.get(reply.code, "")
    text = f"board replied {label} (detail {reply.detail})" + (f": {hint}" if hint else "")
    return DeviceError(text, code=reply.code, detail=reply.detail, port=port, command=command)
