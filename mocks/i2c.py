"""The simulated board as an I2C target, behind an object with the smbus2 SMBus interface.

`I2CRegisterFile` is the register map of PROTOCOL.md §7 in front of the same firmware
core the serial link uses (SimulatedBoard.execute), so physics, noise and timing are the
same over both links. `FakeSMBus` carries real smbus2 ``i2c_msg`` objects to it, NACKs
wrong addresses, enforces the 32-byte SMBus block limit, and injects the link's faults.
"""

from __future__ import annotations

import ctypes
import errno
import functools
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from firmware_protocol import messages as m
from firmware_protocol import registers as r
from firmware_protocol.registers import Control, Reg, Status

from .config import MockConfigError, parse_mock_url
from .firmware import BOOT_COUNTER_OFFSET, SimulatedBoard
from .nvm import PowerCut

I2C_M_RD = 0x0001
SMBUS_BLOCK_MAX = 32


class Nack(Exception):
    """The target did not acknowledge a byte."""


def _nack_error(what: str) -> OSError:
    return OSError(errno.EREMOTEIO, f"Remote I/O error ({what})")


ADDRESS_NVM_OFFSET = BOOT_COUNTER_OFFSET + 4  # a changed address, kept in NVM as the C firmware does (§7.1)


class I2CRegisterFile:
    def __init__(self, board: SimulatedBoard, address: int) -> None:
        self.board = board
        self.default_address = address
        self._readers, self._writers = self._dispatch_tables()
        self._control_commands = self._control_table()
        self.reconnect()

    def reconnect(self) -> None:
        """The board (re)joins the bus after power-up: its stream goes to the FIFO, the registers start anew,
        at the address kept in NVM (PROTOCOL.md §7.1)."""
        self.address = self._stored_address()
        self.board.stream_sink = self._fifo_push
        self._reboot_state()

    def _stored_address(self) -> int:
        stored = self.board.nvm.read(ADDRESS_NVM_OFFSET, 1)[0]
        return stored if 0x08 <= stored <= 0x77 else self.default_address

    def _reboot_state(self) -> None:
        self.meas_config: tuple[int, ...] = (0x03, 1)
        self.seq_config = (1, 0)
        self.seq_steps = [m.SequenceStep(0, 0, 0)] * m.MAX_SEQUENCE_STEPS
        self.result = b""
        self.result_page = 0
        self.levels = [[0, 0, 0], [0, 0, 0]]  # [SET, RESET][axis]
        self.level_info = (0, 0, 0)  # polarity, clipped mask, averaging
        self.data_ready = False
        self.error: tuple[int, int, int] | None = None  # code, request type, detail
        self.busy_until = 0.0
        self.accel_averaging = 1
        self.fifo_config: tuple[int, ...] = (0x03, int(m.StreamFlag.FLIP), 1, 0)
        self.fifo: deque[tuple[int, bytes]] = deque()
        self.fifo_capacity = 0
        self.fifo_dropped = 0
        self.fifo_taken = 0
        self.cal_pointer = 0

    # --- FIFO (the board's stream goes here instead of into frames) ----------------------------
    def _fifo_push(self, counter: int, sample: bytes) -> bool:
        if len(self.fifo) >= self.fifo_capacity:
            self.fifo_dropped += 1
            return False
        self.fifo.append((counter, sample))
        return True

    # --- bus side -------------------------------------------------------------------------------
    def _now(self) -> float:
        return self.board.clock.monotonic()

    def _busy(self) -> bool:
        return self._now() < self.busy_until

    def status(self) -> int:
        s = Status.NONE
        if self._busy():
            s |= Status.BUSY
        if self.data_ready and not self._busy():
            s |= Status.DATA_READY
        if self.board.reset_flag:
            s |= Status.RESET
        if self.error is not None:
            s |= Status.ERROR
        if self.fifo_dropped:
            s |= Status.FIFO_OVERFLOW
        if self.board.active_calibration() is not None:
            s |= Status.CAL_VALID
        if self.board.stream is not None:
            s |= Status.STREAMING
        return int(s)

    def write(self, wire: bytes) -> None:
        """A write message: register, data, CRC-16, PEC. Raises Nack for what a target would NACK."""
        if not self.board.powered or self.board.hung:
            raise Nack("no power" if not self.board.powered else "the firmware hangs")
        self.board.service()
        try:
            reg, data = r.decode_write(self.address, wire)
        except r.IntegrityError:
            raise Nack("integrity") from None
        _, handler = self._handler(reg, "write")
        try:
            handler(bytes(data))
        except PowerCut:
            raise Nack("power lost") from None

    def read(self, reg: int) -> bytes:
        """The bytes the target clocks out after the pointer ``reg``: data, CRC-16, PEC."""
        if not self.board.powered or self.board.hung:
            raise Nack("no power" if not self.board.powered else "the firmware hangs")
        self.board.service()
        register, handler = self._handler(reg, "read")
        data = handler()
        size = r.REGISTER_SIZES[register]
        data = data.ljust(size, b"\x00")[:size]
        return r.encode_read_reply(self.address, reg, data)

    def _handler(self, reg: int, kind: str) -> tuple[Reg, Callable[..., Any]]:
        """(register, its read or write method); Nack for an unknown register or the wrong direction."""
        try:
            register = Reg(reg)
        except ValueError:
            raise Nack(f"no register 0x{reg:02X}") from None
        handler = (self._writers if kind == "write" else self._readers).get(register)
        if handler is None:
            raise Nack(f"register {register.name} is {'read' if kind == 'write' else 'write'}-only")
        return register, handler

    _STEP_PAGES = (Reg.SEQ_STEPS_0, Reg.SEQ_STEPS_1, Reg.SEQ_STEPS_2, Reg.SEQ_STEPS_3)
    _DACS = (Reg.DAC_X, Reg.DAC_Y, Reg.DAC_Z)

    def _dispatch_tables(self) -> tuple[dict[Reg, Callable[[], bytes]], dict[Reg, Callable[[bytes], object]]]:
        """Every register's read and write method, by register: the access in r.REGISTERS, one place each."""
        readers: dict[Reg, Callable[[], bytes]] = {
            Reg.WHO_AM_I: self._read_who_am_i,
            Reg.PROTOCOL_VERSION: self._read_protocol_version,
            Reg.INFO_0: self._read_info_0,
            Reg.INFO_1: self._read_info_1,
            Reg.INFO_2: self._read_info_2,
            Reg.STATUS: self._read_status,
            Reg.ERROR: self._read_error,
            Reg.MEAS_CONFIG: self._read_meas_config,
            Reg.STATE: self._read_state,
            Reg.SEQ_CONFIG: self._read_seq_config,
            Reg.RESULT_LENGTH: self._read_result_length,
            Reg.RESULT_PAGE: self._read_result_page,
            Reg.RESULT_DATA: self._read_result_data,
            Reg.LEVELS: self._read_levels,
            Reg.TEMPERATURE: self._read_temperature,
            Reg.ACCEL: self._read_accel,
            Reg.ACCEL_AVERAGING: self._read_accel_averaging,
            Reg.FIFO_CONFIG: self._read_fifo_config,
            Reg.FIFO_STATUS: self._read_fifo_status,
            Reg.FIFO_DATA: self._read_fifo_data,
            Reg.CAL_INFO: self._read_cal_info,
            Reg.CAL_POINTER: self._read_cal_pointer,
            Reg.CAL_DATA: self._read_cal_data,
        }
        writers: dict[Reg, Callable[[bytes], object]] = {
            Reg.CONTROL: self._write_control,
            Reg.MEAS_CONFIG: self._write_meas_config,
            Reg.SEQ_CONFIG: self._write_seq_config,
            Reg.RESULT_PAGE: self._write_result_page,
            Reg.ACCEL_AVERAGING: self._write_accel_averaging,
            Reg.FIFO_CONFIG: self._write_fifo_config,
            Reg.FIFO_POP: self._write_fifo_pop,
            Reg.CAL_POINTER: self._write_cal_pointer,
            Reg.CAL_WRITE: self._write_cal_write,
            Reg.CAL_COMMAND: self._write_cal_command,
            Reg.ADDRESS: self._write_address,
        }
        for i, reg in enumerate(self._STEP_PAGES):  # families: one method, the page or axis bound
            readers[reg] = functools.partial(self._steps_page, i, None)
            writers[reg] = functools.partial(self._steps_page, i)
        for i, reg in enumerate(self._DACS):
            readers[reg] = functools.partial(self._dac, i, None)
            writers[reg] = functools.partial(self._dac, i)
        return readers, writers

    # --- commands -------------------------------------------------------------------------------
    def _run(self, request: m.Message) -> m.Message | None:
        """Execute through the firmware core; a refusal lands in ERROR, the reply otherwise."""
        self.error = None
        boot = self.board.boot_counter
        reply, work = self.board.execute(request)
        if not isinstance(request, m.Reset):
            self.board.complete_reset()
            if self.board.boot_counter != boot:  # the board browned out: the register file starts afresh
                self._reboot_state()
        self.busy_until = self._now() + work
        if isinstance(reply, m.ErrorReply):
            self.error = (reply.code, reply.request_type, reply.detail)
            return None
        return reply

    def _refuse(self, code: m.ErrorCode, request_type: int = 0, detail: int = 0) -> None:
        self.error = (int(code), request_type, detail)

    def _write_control(self, data: bytes) -> None:
        """CONTROL (PROTOCOL.md §7.4): one command bit a write; refused while busy (but ACK_RESET)."""
        if len(data) != 1:
            raise Nack("CONTROL takes one byte")
        bits = data[0]
        if self._busy() and bits != Control.ACK_RESET:
            self._refuse(m.ErrorCode.BUSY)
            return
        if bin(bits).count("1") != 1:
            self._refuse(m.ErrorCode.BAD_ARGUMENT, 0, bits)
            return
        self._control_commands[Control(bits)]()

    def _control_table(self) -> dict[Control, Callable[[], None]]:
        """What each CONTROL bit starts."""
        return {
            Control.FLIP_SET: lambda: self._run_quietly(m.Flip(m.Polarity.SET)),
            Control.FLIP_RESET: lambda: self._run_quietly(m.Flip(m.Polarity.RESET)),
            Control.START_MEASUREMENT: self._start_measurement,
            Control.START_SEQUENCE: self._start_sequence,
            Control.RESET: self._control_reset,
            Control.ACK_RESET: self._ack_reset,
            Control.FIFO_START: self._fifo_start,
            Control.FIFO_STOP: self._fifo_stop,
        }

    def _run_quietly(self, request: m.Message) -> None:
        self._run(request)

    def _start_measurement(self) -> None:
        self.data_ready = False
        mask, averaging = self.meas_config
        reply = self._run(m.ReadRaw(mask, averaging))
        if isinstance(reply, m.ReadRawReply) and not self.board.reset_flag:
            self._store_levels(mask, reply.polarity, reply.clipped_mask, reply.sums, averaging)
            self.data_ready = True

    def _start_sequence(self) -> None:
        self.data_ready = False
        repeat, count = self.seq_config
        steps = tuple(self.seq_steps[:count])
        reply = self._run(m.RunSequence(repeat, steps))
        if isinstance(reply, m.RunSequenceReply) and not self.board.reset_flag:
            self.result = reply.pack()
            averages = [s.arg_b for s in steps if s.op == m.SequenceOp.SAMPLE]
            for i, sample in enumerate(reply.samples):
                k = i % len(reply.sample_masks)
                self._store_levels(reply.sample_masks[k], sample.polarity, sample.clipped_mask, sample.sums,
                                   averages[k])
            self.data_ready = True

    def _control_reset(self) -> None:
        self._run(m.Reset())
        self.board.complete_reset()
        self.board.stream_sink = self._fifo_push
        self._reboot_state()
        self.address = self._stored_address()  # a new address takes effect at the reset

    def _ack_reset(self) -> None:
        self.board.reset_flag = False

    def _fifo_start(self) -> None:
        mask, flags, averaging, period = self.fifo_config
        reply = self._run(m.StreamStart(mask, flags, averaging, period))
        if isinstance(reply, m.StreamStartReply):
            self.fifo.clear()
            self.fifo_dropped = 0
            self.fifo_taken = 0
            self.fifo_capacity = max(1, self.board.tx_buffer_bytes // reply.sample_size)

    def _fifo_stop(self) -> None:
        if self.board.mutant == "fifo_stop_keeps_streaming":
            return
        reply = self._run(m.StreamStop())
        if isinstance(reply, m.StreamStopReply):
            self.fifo_taken = reply.samples_sent

    def _store_levels(self, mask: int, polarity: int, clipped: int, sums: tuple[int, ...], averaging: int) -> None:
        row = 0 if polarity == m.Polarity.SET else 1
        for axis, value in zip(m.mask_to_axes(mask), sums):
            self.levels[row][axis.value] = value
        self.level_info = (polarity, clipped, averaging)

    # --- registers ------------------------------------------------------------------------------
    def _read_who_am_i(self) -> bytes:
        return bytes([r.WHO_AM_I_VALUE])

    def _read_protocol_version(self) -> bytes:
        return bytes([max(self.board.versions)])

    def _info(self, start: int, end: int) -> bytes:
        return self.board.identify_reply().pack()[start:end]

    def _read_info_0(self) -> bytes:
        return self._info(0, 25)

    def _read_info_1(self) -> bytes:
        return self._info(25, 50)

    def _read_info_2(self) -> bytes:
        return self._info(50, 74)

    def _read_status(self) -> bytes:
        return bytes([self.status()])

    def _read_error(self) -> bytes:
        code, request, detail = self.error or (0, 0, 0)
        return r.pack(Reg.ERROR, code, request, detail)

    def _write_meas_config(self, data: bytes) -> None:
        self.meas_config = r.unpack(Reg.MEAS_CONFIG, self._exact(data, 3))

    def _read_meas_config(self) -> bytes:
        return r.pack(Reg.MEAS_CONFIG, *self.meas_config)

    def _read_state(self) -> bytes:
        reply, _ = self.board.execute(m.GetState())
        return reply.pack()

    def _write_seq_config(self, data: bytes) -> None:
        repeat, count = r.unpack(Reg.SEQ_CONFIG, self._exact(data, 3))
        self.seq_config = (repeat, min(count, m.MAX_SEQUENCE_STEPS))

    def _read_seq_config(self) -> bytes:
        return r.pack(Reg.SEQ_CONFIG, *self.seq_config)

    def _steps_page(self, page: int, data: bytes | None) -> bytes:
        base = page * r.SEQ_STEPS_PER_PAGE
        if data is not None:
            raw = self._exact(data, 16)
            values = r.unpack(self._STEP_PAGES[page], raw)
            for i in range(r.SEQ_STEPS_PER_PAGE):
                self.seq_steps[base + i] = m.SequenceStep(*values[3 * i:3 * i + 3])
            return b""
        steps = self.seq_steps[base:base + r.SEQ_STEPS_PER_PAGE]
        return r.pack(self._STEP_PAGES[page], *(v for s in steps for v in (s.op, s.arg_a, s.arg_b)))

    def _read_result_length(self) -> bytes:
        return r.pack(Reg.RESULT_LENGTH, len(self.result))

    def _write_result_page(self, data: bytes) -> None:
        self.result_page = self._exact(data, 1)[0]

    def _read_result_page(self) -> bytes:
        return bytes([self.result_page])

    def _read_result_data(self) -> bytes:
        start = self.result_page * r.MAX_REGISTER_DATA
        return self.result[start:start + r.MAX_REGISTER_DATA]

    def _read_levels(self) -> bytes:
        return r.LEVELS.pack(*self.levels[0], *self.levels[1], *self.level_info)

    def _dac(self, axis: int, data: bytes | None) -> bytes:
        if data is not None:
            (code,) = r.unpack(self._DACS[axis], self._exact(data, 4))
            self._run(m.SetCompensation(axis, code))
            return b""
        return r.pack(self._DACS[axis], self.board.sensor.dac_codes[axis])

    def _read_temperature(self) -> bytes:
        reply, _ = self.board.execute(m.ReadTemperature())
        if isinstance(reply, m.ErrorReply):
            raise Nack("no temperature sensor on this board")
        return reply.pack()

    def _read_accel(self) -> bytes:
        reply, _ = self.board.execute(m.ReadAccel(self.accel_averaging))
        if isinstance(reply, m.ErrorReply):
            raise Nack("no accelerometer on this board")
        return reply.pack()

    def _write_accel_averaging(self, data: bytes) -> None:
        (value,) = r.unpack(Reg.ACCEL_AVERAGING, self._exact(data, 2))
        if not 1 <= value <= 1024:
            self._refuse(m.ErrorCode.BAD_ARGUMENT, m.MessageType.READ_ACCEL, 1024)
            return
        self.accel_averaging = value

    def _read_accel_averaging(self) -> bytes:
        return r.pack(Reg.ACCEL_AVERAGING, self.accel_averaging)

    def _write_fifo_config(self, data: bytes) -> None:
        self.fifo_config = r.unpack(Reg.FIFO_CONFIG, self._exact(data, 8))

    def _read_fifo_config(self) -> bytes:
        return r.pack(Reg.FIFO_CONFIG, *self.fifo_config)

    def _sample_size(self) -> int:
        mask, flags, _, _ = self.fifo_config
        return m.stream_sample_size(mask, flags)

    def _read_fifo_status(self) -> bytes:
        oldest = self.fifo[0][0] if self.fifo else (self.board.stream.counter if self.board.stream else 0)
        taken = self.board.stream.sent if self.board.stream else self.fifo_taken
        return r.FIFO_STATUS.pack(len(self.fifo), self._sample_size(), oldest & 0xFFFFFFFF,
                                  self.fifo_dropped & 0xFFFFFFFF, taken & 0xFFFFFFFF)

    def _read_fifo_data(self) -> bytes:
        size = self._sample_size()
        fit = (r.MAX_REGISTER_DATA - 5) // size
        take = list(self.fifo)[:fit]
        first = take[0][0] if take else 0
        return r.pack(Reg.FIFO_DATA, first & 0xFFFFFFFF, len(take)) + b"".join(s for _, s in take)

    def _write_fifo_pop(self, data: bytes) -> None:
        first, count = r.unpack(Reg.FIFO_POP, self._exact(data, 5))
        # idempotent: only samples from ``first`` on are released, so a repeated pop is harmless
        while count and self.fifo and self.fifo[0][0] == first:
            self.fifo.popleft()
            first += 1
            count -= 1

    def _read_cal_info(self) -> bytes:
        reply, _ = self.board.execute(m.CalInfo())
        if isinstance(reply, m.ErrorReply):
            raise Nack("no calibration storage on this board")
        return reply.pack()

    def _write_cal_pointer(self, data: bytes) -> None:
        (self.cal_pointer,) = r.unpack(Reg.CAL_POINTER, self._exact(data, 2))

    def _read_cal_pointer(self) -> bytes:
        return r.pack(Reg.CAL_POINTER, self.cal_pointer)

    def _read_cal_data(self) -> bytes:
        if not self.board.has_storage:
            raise Nack("no calibration storage on this board")
        record = self.board.cal_store.active()
        if record is None:
            return b""
        return record.data[self.cal_pointer:self.cal_pointer + r.CAL_CHUNK]

    def _write_cal_write(self, data: bytes) -> None:
        if len(data) < 2 or len(data) > 2 + r.CAL_CHUNK:
            raise Nack("CAL_WRITE takes an offset and up to 24 bytes")
        (offset,) = r.unpack(Reg.CAL_WRITE, data)
        self._run(m.CalWriteData(offset, data[2:]))

    def _write_cal_command(self, data: bytes) -> None:
        op, length, crc, fmt = r.unpack(Reg.CAL_COMMAND, self._exact(data, 7))
        if op == r.CalOp.BEGIN:
            self._run(m.CalWriteBegin(length, crc, fmt))
        elif op == r.CalOp.COMMIT:
            self._run(m.CalWriteCommit())
        elif op == r.CalOp.ERASE:
            self._run(m.CalErase())
        else:
            self._refuse(m.ErrorCode.BAD_ARGUMENT, 0, op)

    def _write_address(self, data: bytes) -> None:
        new, key = self._exact(data, 2)
        if key != r.ADDRESS_CHANGE_KEY or not 0x08 <= new <= 0x77:
            self._refuse(m.ErrorCode.BAD_ARGUMENT, 0, new)
            return
        self.board.nvm.erase(ADDRESS_NVM_OFFSET, 1)
        self.board.nvm.write(ADDRESS_NVM_OFFSET, bytes([new]))  # stored; used from the next reset on (§7.1)

    @staticmethod
    def _exact(data: bytes, size: int) -> bytes:
        if len(data) != size:
            raise Nack(f"{len(data)} data bytes, the register holds {size}")
        return data


class FakeSMBus:
    """The part of smbus2.SMBus the I2C link uses, with a simulated board on the bus."""

    def __init__(self, target: I2CRegisterFile, bus: int = 0, *, nack_rate: float = 0.0, nack_at: int = 0,
                 bit_flip_rate: float = 0.0, seed: int = 1) -> None:
        self.target = target
        self.bus = bus
        self.pec = True
        self.transfers = 0
        self.nack_rate = nack_rate
        self.nack_at = nack_at
        self.bit_flip_rate = bit_flip_rate
        self.bits_flipped = 0
        self._rng = np.random.default_rng([seed, 0x12C])
        self.closed = False
        self.unplug_plan: tuple[float, float, float | None] | None = None  # (after, replug, gone since)

    # --- faults ---------------------------------------------------------------------------------
    def _flip_bits(self, data: bytes) -> bytes:
        if self.bit_flip_rate <= 0 or not data:
            return data
        bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))
        flips = self._rng.random(bits.size) < self.bit_flip_rate
        if not flips.any():
            return data
        self.bits_flipped += int(flips.sum())
        return np.packbits(bits ^ flips.astype(np.uint8)).tobytes()

    def _unplugged(self) -> bool:
        """unplug_after/replug_after: the board leaves the bus after N transfers, and comes back."""
        plan = self.unplug_plan
        if plan is None:
            return False
        after, replug, gone_since = plan
        now = self.target.board.clock.monotonic()
        if gone_since is None:
            if self.transfers < after:
                return False
            self.unplug_plan = (after, replug, now)
            return True
        if replug and now >= gone_since + replug:
            self.unplug_plan = None  # it happens once
            self.target.board.power_cycle()  # back on the bus: the board boots again
            self.target.reconnect()
            return False
        return True

    def _data_phase_nack(self) -> bool:
        if self.nack_at and self.transfers >= self.nack_at:
            return True
        return self.nack_rate > 0 and self._rng.random() < self.nack_rate

    # --- smbus2 interface -----------------------------------------------------------------------
    def i2c_rdwr(self, *msgs: Any) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        self.transfers += 1
        for msg in msgs:
            if msg.addr != self.target.address or self._unplugged():
                raise _nack_error(f"no device at 0x{msg.addr:02X}")
        nack = self._data_phase_nack()
        if len(msgs) == 1 and not msgs[0].flags & I2C_M_RD:
            if nack:
                raise _nack_error("data phase")
            try:
                self.target.write(self._flip_bits(bytes(msgs[0])))
            except Nack as exc:
                raise _nack_error(str(exc)) from None
            return
        if len(msgs) == 2 and not msgs[0].flags & I2C_M_RD and msgs[1].flags & I2C_M_RD and len(msgs[0]) == 1:
            if nack:
                raise _nack_error("data phase")
            reg = self._flip_bits(bytes(msgs[0]))[0]
            try:
                reply = self.target.read(reg)
            except Nack as exc:
                raise _nack_error(str(exc)) from None
            out = self._flip_bits(reply.ljust(msgs[1].len, b"\xff")[:msgs[1].len])
            ctypes.memmove(msgs[1].buf, out, len(out))
            return
        raise OSError(errno.EINVAL, "unsupported combination of I2C messages")

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self.read_i2c_block_data(i2c_addr, register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force: bool | None = None) -> None:
        self.write_i2c_block_data(i2c_addr, register, [value])

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: bool | None = None) -> list[int]:
        if length > SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        from smbus2 import i2c_msg
        write, read = i2c_msg.write(i2c_addr, [register]), i2c_msg.read(i2c_addr, length)
        self.i2c_rdwr(write, read)
        return [int(b) for b in bytes(read)]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int], force: bool | None = None) -> None:
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        from smbus2 import i2c_msg
        self.i2c_rdwr(i2c_msg.write(i2c_addr, [register, *data]))

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> FakeSMBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_UNPLUGGABLE: dict[str, FakeSMBus] = {}  # url -> bus, for boards that leave the bus and come back


def bus_for_url(url: str, clock=None) -> tuple[FakeSMBus, int]:
    """The fake bus a ``mock-i2c://[ADDR][?...]`` string describes, and the address the host uses."""
    netloc, config = parse_mock_url(url, scheme="mock-i2c", allow_netloc=True)
    if url in _UNPLUGGABLE:
        bus = _UNPLUGGABLE[url]
        bus.closed = False
        return bus, int(netloc, 0) if netloc else r.DEFAULT_ADDRESS
    if netloc:
        try:
            host_address = int(netloc, 0)
        except ValueError:
            raise MockConfigError(f"mock-i2c://{netloc}: the address must be a number such as 0x2c") from None
        if not 0x08 <= host_address <= 0x77:
            raise MockConfigError(f"mock-i2c://{netloc}: a 7-bit address is 0x08..0x77")
    else:
        host_address = r.DEFAULT_ADDRESS
    board = SimulatedBoard(config, clock=clock)
    target = I2CRegisterFile(board, config["board_address"])
    bus = FakeSMBus(target, nack_rate=config["nack_rate"], nack_at=config["nack_at"],
                    bit_flip_rate=config["bit_flip_rate"], seed=config["seed"])
    if config["unplug_after"]:
        bus.unplug_plan = (config["unplug_after"], config["replug_after"], None)
        _UNPLUGGABLE[url] = bus
    return bus, host_address
