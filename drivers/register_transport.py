"""The protocol's requests carried over the I2C register map (PROTOCOL.md §7).

Offers the same ``request`` as the framed serial transport, so CompassBoard runs
unchanged over either link: each request becomes register writes, a command bit, status
polling with a deadline, and register reads. Stream frames are rebuilt from the FIFO.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_protocol import messages as m
from firmware_protocol import registers as r
from firmware_protocol.framing import HeaderFlag
from firmware_protocol.registers import Control, Reg, Status

from .clock import Clock
from .errors import CompassTimeoutError, ProtocolError
from .i2c_link import I2CLink
from .transport import DEFAULT_TIMEOUT_S, Reply, device_error

POLL_INTERVAL_S = 0.0005


class _BoardReset(Exception):
    """STATUS.RESET appeared during a command: its results are gone with the board's RAM."""


@dataclass
class RegisterStats:
    """Counters of the I2C transport: commands, retries, integrity errors, NACKs."""

    requests: int = 0
    polls: int = 0
    stream_frames: int = 0  # StreamData rebuilt from the FIFO


class RegisterTransport:
    """The board's messages over the I2C register file (PROTOCOL.md §7): the same requests as serial."""

    sends_without_reply = False  # every command is a write, a status poll and a read: none goes out unanswered
    bytes_in = 0  # register reads are not a byte stream: a stream's wire figure is its payload

    def __init__(self, link: I2CLink, *, clock: Clock, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        self.link = link
        self.port = link.port
        self.clock = clock
        self.timeout_s = timeout_s
        self.stats = RegisterStats()
        self.last_flags = 0
        self._stream: m.StreamStartReply | None = None
        self._stream_config: tuple[int, int] = (0, 0)
        self._stream_seq = 0
        # every request this transport carries, by type: a missing one fails here at construction, not at run time
        self._handlers: dict[m.MessageType, Callable[[Any, str, float], m.Message]] = {
            m.MessageType.PING: self._do_ping,
            m.MessageType.IDENTIFY: self._do_identify,
            m.MessageType.FLIP: self._do_flip,
            m.MessageType.SET_COMPENSATION: self._do_set_compensation,
            m.MessageType.READ_RAW: self._do_read_raw,
            m.MessageType.READ_TEMPERATURE: self._do_read_temperature,
            m.MessageType.READ_ACCEL: self._do_read_accel,
            m.MessageType.RUN_SEQUENCE: self._do_run_sequence,
            m.MessageType.GET_STATE: self._do_get_state,
            m.MessageType.RESET: self._do_reset,
            m.MessageType.CAL_INFO: self._do_cal_info,
            m.MessageType.CAL_READ: self._do_cal_read,
            m.MessageType.CAL_WRITE_BEGIN: self._do_cal_write_begin,
            m.MessageType.CAL_WRITE_DATA: self._do_cal_write_data,
            m.MessageType.CAL_WRITE_COMMIT: self._do_cal_write_commit,
            m.MessageType.CAL_ERASE: self._do_cal_erase,
            m.MessageType.STREAM_START: self._do_stream_start,
            m.MessageType.STREAM_STOP: self._do_stream_stop,
        }
        self._expect_identified = False  # after an IDENTIFY, STATUS.RESET means the board rebooted

    # --- plumbing ---------------------------------------------------------------------------
    def _status(self) -> int:
        status = self.link.read(Reg.STATUS)[0]
        flags = HeaderFlag.NONE
        if status & Status.RESET:
            flags |= HeaderFlag.RESET
        if status & Status.STREAMING:
            flags |= HeaderFlag.STREAMING
        if status & Status.CAL_VALID:
            flags |= HeaderFlag.CAL_VALID
        self.last_flags = int(flags)
        return status

    def _command(self, bits: Control, name: str, work_s: float, *, retry: bool = True) -> int:
        self.link.write(Reg.CONTROL, bytes([int(bits)]), retry=retry)
        return self._wait(name, work_s)

    def _wait(self, name: str, work_s: float) -> int:
        deadline = self.clock.monotonic() + self.timeout_s + work_s
        while True:
            status = self._status()
            self.stats.polls += 1
            if not status & Status.BUSY and status & Status.RESET and self._expect_identified:
                raise _BoardReset()
            if not status & Status.BUSY:
                if status & Status.ERROR:
                    code, request, detail = r.unpack(Reg.ERROR, self.link.read(Reg.ERROR))
                    raise device_error(m.ErrorReply(request, code, detail), self.port, name)
                return status
            remaining = deadline - self.clock.monotonic()
            if remaining <= 0:
                raise CompassTimeoutError(f"still busy after {self.timeout_s + work_s:.3f} s", port=self.port,
                                          command=name)
            self.clock.sleep(min(POLL_INTERVAL_S, remaining))

    def _write_checked(self, reg: Reg, data: bytes, name: str) -> None:
        """A register write whose effect the board may refuse: the refusal is read back from ERROR."""
        self.link.write(reg, data)
        self._wait(name, 0.0)

    # --- requests -----------------------------------------------------------------------------
    def request(self, message: m.Message, *, idempotent: bool, work_s: float = 0.0) -> Reply:
        """Carry out one request through the registers and return its reply.

        Raises:
            CompassTimeoutError: the board stayed busy past the deadline.
            DeviceError: the board reported an error.
            LinkError: the bus failed.
        """
        name = m.MessageType(message.TYPE).name
        self.stats.requests += 1
        handler = self._handlers[m.MessageType(message.TYPE)]
        try:
            reply = handler(message, name, work_s)
        except _BoardReset:
            self._expect_identified = False
            return Reply(m.ErrorReply(message.TYPE, 0, 0), int(HeaderFlag.RESET), 1)  # CompassBoard recovers
        if isinstance(message, m.Identify):
            self._expect_identified = True
        elif isinstance(message, m.Reset):
            self.last_flags = 0  # as on serial, the answer to RESET precedes the reboot
        else:
            status = self._status()  # every answer carries the board's flags, as a serial reply does
            if status & Status.RESET and self._expect_identified:
                self._expect_identified = False
        return Reply(reply, self.last_flags, 1)

    def _do_ping(self, msg: m.Ping, name: str, work_s: float) -> m.Message:
        who = self.link.read(Reg.WHO_AM_I)[0]
        if who != r.WHO_AM_I_VALUE:
            raise ProtocolError(f"WHO_AM_I reads 0x{who:02X}, a compass board answers 0x{r.WHO_AM_I_VALUE:02X}: "
                                f"another device at this address?", port=self.port, command=name)
        self._status()
        return m.PingReply(msg.data)

    def _do_identify(self, msg: m.Identify, name: str, work_s: float) -> m.Message:
        self._do_ping(m.Ping(), name, work_s)
        payload = self.link.read(Reg.INFO_0) + self.link.read(Reg.INFO_1) + self.link.read(Reg.INFO_2)
        try:
            reply = m.IdentifyReply.unpack(payload)
        except m.MessageError as exc:
            raise ProtocolError(f"identification registers: {exc}", port=self.port, command=name) from None
        self._status()  # the flags as they were before the acknowledge, like a serial IDENTIFY reply
        flags = self.last_flags
        self.link.write(Reg.CONTROL, bytes([int(Control.ACK_RESET)]))
        self.last_flags = flags
        return reply

    def _do_flip(self, msg: m.Flip, name: str, work_s: float) -> m.Message:
        bit = Control.FLIP_SET if msg.polarity == m.Polarity.SET else Control.FLIP_RESET
        self._command(bit, name, work_s)
        return m.FlipReply(msg.polarity)

    def _do_set_compensation(self, msg: m.SetCompensation, name: str, work_s: float) -> m.Message:
        reg = (Reg.DAC_X, Reg.DAC_Y, Reg.DAC_Z)[msg.axis]
        self._write_checked(reg, r.pack(reg, msg.dac_code), name)
        return m.SetCompensationReply(msg.axis, msg.dac_code)

    def _do_read_raw(self, msg: m.ReadRaw, name: str, work_s: float) -> m.Message:
        self.link.write(Reg.MEAS_CONFIG, r.pack(Reg.MEAS_CONFIG, msg.axes_mask, msg.averaging))
        self._command(Control.START_MEASUREMENT, name, work_s)
        levels = r.LEVELS.unpack(self.link.read(Reg.LEVELS))
        polarity, clipped, averaging = levels[6:]
        row = levels[0:3] if polarity == m.Polarity.SET else levels[3:6]
        sums = tuple(row[a.value] for a in m.mask_to_axes(msg.axes_mask))
        return m.ReadRawReply(msg.axes_mask, averaging, polarity, clipped, sums)

    def _do_read_temperature(self, msg: m.ReadTemperature, name: str, work_s: float) -> m.Message:
        return m.ReadTemperatureReply.unpack(self.link.read(Reg.TEMPERATURE))

    def _do_read_accel(self, msg: m.ReadAccel, name: str, work_s: float) -> m.Message:
        self._write_checked(Reg.ACCEL_AVERAGING, r.pack(Reg.ACCEL_AVERAGING, msg.averaging), name)
        return m.ReadAccelReply.unpack(self.link.read(Reg.ACCEL))

    def _do_run_sequence(self, msg: m.RunSequence, name: str, work_s: float) -> m.Message:
        steps = list(msg.steps) + [m.SequenceStep(0, 0, 0)] * (m.MAX_SEQUENCE_STEPS - len(msg.steps))
        self.link.write(Reg.SEQ_CONFIG, r.pack(Reg.SEQ_CONFIG, msg.repeat, len(msg.steps)))
        pages = (Reg.SEQ_STEPS_0, Reg.SEQ_STEPS_1, Reg.SEQ_STEPS_2, Reg.SEQ_STEPS_3)
        for page in range((len(msg.steps) + r.SEQ_STEPS_PER_PAGE - 1) // r.SEQ_STEPS_PER_PAGE):
            chunk = steps[page * r.SEQ_STEPS_PER_PAGE:(page + 1) * r.SEQ_STEPS_PER_PAGE]
            self.link.write(pages[page], r.pack(pages[page], *(v for s in chunk for v in (s.op, s.arg_a, s.arg_b))))
        self._command(Control.START_SEQUENCE, name, work_s)
        (length,) = r.unpack(Reg.RESULT_LENGTH, self.link.read(Reg.RESULT_LENGTH))
        result = bytearray()
        for page in range((length + r.MAX_REGISTER_DATA - 1) // r.MAX_REGISTER_DATA):
            self.link.write(Reg.RESULT_PAGE, bytes([page]))
            result += self.link.read(Reg.RESULT_DATA)
        try:
            return m.RunSequenceReply.unpack(bytes(result[:length]))
        except m.MessageError as exc:
            raise ProtocolError(f"sequence result: {exc}", port=self.port, command=name) from None

    def _do_get_state(self, msg: m.GetState, name: str, work_s: float) -> m.Message:
        return m.GetStateReply.unpack(self.link.read(Reg.STATE))

    def _do_reset(self, msg: m.Reset, name: str, work_s: float) -> m.Message:
        self.link.write(Reg.CONTROL, bytes([int(Control.RESET)]), retry=False)
        self._stream = None
        return m.ResetReply()

    # --- calibration storage ------------------------------------------------------------------
    def _do_cal_info(self, msg: m.CalInfo, name: str, work_s: float) -> m.Message:
        return m.CalInfoReply.unpack(self.link.read(Reg.CAL_INFO))

    def _do_cal_read(self, msg: m.CalRead, name: str, work_s: float) -> m.Message:
        info = m.CalInfoReply.unpack(self.link.read(Reg.CAL_INFO))
        if not info.valid:
            raise device_error(m.ErrorReply(msg.TYPE, m.ErrorCode.NO_CALIBRATION, 0), self.port, name)
        data = bytearray()
        offset = msg.offset
        end = min(msg.offset + msg.length, info.length)
        while offset < end:
            self.link.write(Reg.CAL_POINTER, r.pack(Reg.CAL_POINTER, offset))
            chunk = self.link.read(Reg.CAL_DATA)[:min(r.CAL_CHUNK, end - offset)]
            data += chunk
            offset += len(chunk)
        return m.CalReadReply(msg.offset, bytes(data))

    def _cal_command(self, op: r.CalOp, name: str, work_s: float, length: int = 0, crc: int = 0,
                     fmt: int = 0) -> None:
        self.link.write(Reg.CAL_COMMAND, r.pack(Reg.CAL_COMMAND, op, length, crc, fmt), retry=False)
        self._wait(name, work_s)

    def _do_cal_write_begin(self, msg: m.CalWriteBegin, name: str, work_s: float) -> m.Message:
        self._cal_command(r.CalOp.BEGIN, name, work_s, msg.length, msg.record_crc, msg.record_format)
        return m.CalWriteBeginReply()

    def _do_cal_write_data(self, msg: m.CalWriteData, name: str, work_s: float) -> m.Message:
        for start in range(0, len(msg.data), r.CAL_CHUNK):
            chunk = msg.data[start:start + r.CAL_CHUNK]
            self.link.write(Reg.CAL_WRITE, r.pack(Reg.CAL_WRITE, msg.offset + start) + chunk)
            self._wait(name, work_s)
        return m.CalWriteDataReply(msg.offset, len(msg.data))

    def _do_cal_write_commit(self, msg: m.CalWriteCommit, name: str, work_s: float) -> m.Message:
        self._cal_command(r.CalOp.COMMIT, name, work_s)
        info = m.CalInfoReply.unpack(self.link.read(Reg.CAL_INFO))
        return m.CalWriteCommitReply(info.generation)

    def _do_cal_erase(self, msg: m.CalErase, name: str, work_s: float) -> m.Message:
        self._cal_command(r.CalOp.ERASE, name, work_s)
        return m.CalEraseReply()

    # --- streaming through the FIFO ---------------------------------------------------------------
    def _do_stream_start(self, msg: m.StreamStart, name: str, work_s: float) -> m.Message:
        self.link.write(Reg.FIFO_CONFIG, r.pack(Reg.FIFO_CONFIG, msg.axes_mask, msg.stream_flags, msg.averaging,
                                                    msg.period_us))
        self._command(Control.FIFO_START, name, work_s)
        size = m.stream_sample_size(msg.axes_mask, msg.stream_flags)
        per_read = (r.MAX_REGISTER_DATA - 5) // size
        self._stream_config = (msg.axes_mask, msg.stream_flags)
        self._stream = m.StreamStartReply(size, per_read, self._period_us(msg))
        return self._stream

    def _period_us(self, msg: m.StreamStart) -> int:
        """The period the board uses (§4.9): the one asked for, or the conversions' time if longer."""
        info = m.IdentifyReply.unpack(self.link.read(Reg.INFO_0) + self.link.read(Reg.INFO_1) +
                                      self.link.read(Reg.INFO_2))
        n = bin(msg.axes_mask).count("1")
        per = n * msg.averaging * info.conversion_time_us
        minimum = 2 * (per + info.flip_settle_us) if msg.stream_flags & m.StreamFlag.FLIP else per
        return max(int(msg.period_us), int(minimum))

    def _do_stream_stop(self, msg: m.StreamStop, name: str, work_s: float) -> m.Message:
        streaming = self._status() & Status.STREAMING
        self._command(Control.FIFO_STOP, name, work_s)
        if not streaming:
            return m.StreamStopReply(0, 0)  # no stream ran (PROTOCOL.md §4.10); FIFO_STATUS still counts the last
        _, _, _, dropped, taken = r.FIFO_STATUS.unpack(self.link.read(Reg.FIFO_STATUS))
        self._stream = None  # what the FIFO still holds stays readable through stream_frames
        return m.StreamStopReply(taken, dropped)

    def stream_frames(self, timeout_s: float) -> list[m.StreamData]:
        """Drain the FIFO into StreamData messages, waiting up to ``timeout_s`` for the first sample."""
        mask, flags = self._stream_config
        size = m.stream_sample_size(mask, flags) if mask else 0
        deadline = self.clock.monotonic() + timeout_s
        out: list[m.StreamData] = []
        while True:
            if out and self.clock.monotonic() >= deadline:
                return out  # a FIFO that fills as fast as it is read must not hold the caller forever
            held, fifo_size, oldest, dropped, _ = r.FIFO_STATUS.unpack(self.link.read(Reg.FIFO_STATUS))
            if held == 0:
                if out or self.clock.monotonic() >= deadline or not mask:
                    return out
                self.clock.sleep(min(POLL_INTERVAL_S * 4, max(deadline - self.clock.monotonic(), 0.0)))
                continue
            if fifo_size != size:
                raise ProtocolError(f"FIFO sample size {fifo_size}, expected {size}", port=self.port,
                                    command="FIFO_DATA")
            # every sample FIFO_STATUS counted is taken before it is read again (and before returning, even with
            # no time left), two transfers a sample: a small FIFO drained by a caller that polls now and then
            # does not overflow; one that refills as fast as it drains still returns (`held` bounds the loop)
            while held > 0:
                taken = self._take_fifo(out, mask, flags, size, dropped)
                if taken == 0:
                    break
                held -= taken

    def _take_fifo(self, out: list[m.StreamData], mask: int, flags: int, size: int, dropped: int) -> int:
        """One FIFO_DATA peek and its FIFO_POP into ``out``: the samples taken (0: the FIFO had none)."""
        data = self.link.read(Reg.FIFO_DATA)
        first, count = r.unpack(Reg.FIFO_DATA, data)
        if count == 0:
            return 0
        self.link.write(Reg.FIFO_POP, r.pack(Reg.FIFO_POP, first, count))
        out.append(m.StreamData(first, count, mask, flags, dropped, data[5:5 + count * size]))
        self.stats.stream_frames += 1
        self._stream_seq += 1
        return int(count)

    @property
    def stream_running(self) -> bool:
        """A stream this transport started and has not stopped."""
        return self._stream is not None

    def send_only(self, message: m.Message) -> None:
        """Not on a register map (``sends_without_reply`` is False): every command waits for its status."""
        raise NotImplementedError("the I2C register map answers every command: use request()")

    def forget_stream_frames(self) -> None:
        """Nothing is kept host-side: stream frames are rebuilt from the FIFO as they are read."""

    def discard_stream(self) -> int:
        """After stopping a stream this host did not start: forget it (FIFO_START empties the FIFO)."""
        self._stream = None
        self._stream_config = (0, 0)
        return 0

    def close(self) -> None:
        """Close the bus."""
        self.link.close()
