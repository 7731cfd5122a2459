"""The board as an I2C target: register map and register-transaction codec (PROTOCOL.md §7).

Every transfer carries an SMBus PEC byte (CRC-8, polynomial 0x07, over every byte of the
transaction including the address bytes); every register wider than one byte also
carries a CRC-16/CCITT-FALSE over its register address and data, since PEC alone misses
some double-bit errors in long blocks. Pure: it builds and checks bytes, it moves none.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from .crc import crc16_ccitt_false

# clear of HMC5883 (0x1E), QMC5883 (0x0D), LIS3MDL (0x1C/0x1E), MMC56x3 (0x30), AK89xx (0x0C-0x0F), BMM150 (0x10-0x13)
DEFAULT_ADDRESS = 0x2C
WHO_AM_I_VALUE = 0xC5
MAX_REGISTER_DATA = 28  # data + CRC-16 + PEC stays within the SMBus 32-byte block
ADDRESS_CHANGE_KEY = 0xA5


class Reg(enum.IntEnum):
    """The I2C register map (PROTOCOL.md §7.3): addresses, with width and access in the comments."""

    WHO_AM_I = 0x00  # u8, RO
    PROTOCOL_VERSION = 0x01  # u8, RO
    INFO_0 = 0x10  # the IDENTIFY reply payload, bytes 0..24
    INFO_1 = 0x11  # bytes 25..49
    INFO_2 = 0x12  # bytes 50..73
    STATUS = 0x20  # u8, RO
    ERROR = 0x21  # u8 code, u8 request type, u16 detail; RO
    CONTROL = 0x22  # u8, WO, self-clearing command bits
    MEAS_CONFIG = 0x24  # u8 axes mask, u16 averaging; RW
    STATE = 0x26  # u8 polarity, i32 DAC x, y, z, u8 streaming; RO
    SEQ_CONFIG = 0x30  # u16 repeat, u8 step count; RW
    SEQ_STEPS_0 = 0x31  # steps 0..3, 4 bytes each (op, arg_a, arg_b u16); RW
    SEQ_STEPS_1 = 0x32  # steps 4..7
    SEQ_STEPS_2 = 0x33  # steps 8..11
    SEQ_STEPS_3 = 0x34  # steps 12..15
    RESULT_LENGTH = 0x38  # u16 bytes of the last sequence's result; RO
    RESULT_PAGE = 0x39  # u8 page index; RW
    RESULT_DATA = 0x3A  # 28 bytes of the result at page * 28 (fewer on the last page); RO
    LEVELS = 0x40  # i32 SET x, y, z, i32 RESET x, y, z, u8 polarity, u8 clipped mask, u16 averaging; RO
    DAC_X = 0x50  # i32 compensation DAC code; RW
    DAC_Y = 0x51
    DAC_Z = 0x52
    TEMPERATURE = 0x58  # i32 milli-degC; RO
    ACCEL = 0x59  # i32 x, y, z micro-g, mean of ACCEL_AVERAGING readings; RO
    ACCEL_AVERAGING = 0x5A  # u16; RW
    FIFO_CONFIG = 0x60  # u8 axes mask, u8 flags, u16 averaging, u32 period_us; RW
    FIFO_STATUS = 0x61  # u16 held, u16 sample size, u32 counter of the oldest, u32 dropped, u32 taken; RO
    FIFO_DATA = 0x62  # u32 counter of the first, u8 count, then whole samples (peek; RO)
    FIFO_POP = 0x63  # u32 counter of the first sample to release, u8 count; WO
    CAL_INFO = 0x70  # the CAL_INFO reply payload (14 bytes); RO
    CAL_POINTER = 0x71  # u16 offset into the active record for CAL_DATA reads; RW
    CAL_DATA = 0x72  # up to 24 bytes of the active record from CAL_POINTER; RO
    CAL_WRITE = 0x73  # u16 offset, then up to 24 bytes of the record being written; WO
    CAL_COMMAND = 0x74  # u8 op, u16 length, u16 record CRC, u16 format; WO
    ADDRESS = 0x7E  # u8 new 7-bit address, u8 0xA5; WO, effective after reset


class Status(enum.IntFlag):
    """Bits of the STATUS register (PROTOCOL.md §7.4)."""

    NONE = 0
    BUSY = 0x01
    DATA_READY = 0x02
    RESET = 0x04
    ERROR = 0x08
    FIFO_OVERFLOW = 0x10
    CAL_VALID = 0x20
    STREAMING = 0x40


class Control(enum.IntFlag):
    """Bits of the CONTROL register: the commands a write starts (PROTOCOL.md §7.4)."""

    FLIP_SET = 0x01
    FLIP_RESET = 0x02
    START_MEASUREMENT = 0x04  # READ_RAW at the present polarity, per MEAS_CONFIG
    START_SEQUENCE = 0x08  # RUN_SEQUENCE per SEQ_CONFIG and SEQ_STEPS_n
    RESET = 0x10
    ACK_RESET = 0x20  # clears Status.RESET (what IDENTIFY does on serial)
    FIFO_START = 0x40  # STREAM_START per FIFO_CONFIG
    FIFO_STOP = 0x80


class CalOp(enum.IntEnum):
    """Operations of the CAL_OP register (PROTOCOL.md §7.6)."""

    BEGIN = 1
    COMMIT = 2
    ERASE = 3


CAL_CHUNK = 24
SEQ_STEPS_PER_PAGE = 4


class Access(enum.Enum):
    """Which way a register can be transferred."""

    RO = "RO"
    WO = "WO"
    RW = "RW"

    @property
    def readable(self) -> bool:
        """A read of this register is answered."""
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        """A write to this register is taken."""
        return self is not Access.RO


@dataclass(frozen=True)
class RegisterSpec:
    """One register of the map, declared once: address, width, access, the layout of its fields, meaning.

    ``layout`` is a little-endian struct format of the fixed fields ("" for opaque bytes); a
    ``variable`` register carries up to ``size`` bytes (its ``layout``, if any, is the head of them).
    The host transport, the simulated register file and the C header ``kmz_registers.h``
    (tools/gen_c_headers.py) all derive from this table.
    """

    reg: Reg
    size: int
    access: Access
    layout: str
    doc: str
    variable: bool = False

    @property
    def fields(self) -> struct.Struct:
        """The struct of the fixed fields."""
        return struct.Struct(self.layout or "<")


_RO, _WO, _RW = Access.RO, Access.WO, Access.RW
_STEP_LAYOUT = "<" + "BBH" * SEQ_STEPS_PER_PAGE
REGISTERS: dict[Reg, RegisterSpec] = {spec.reg: spec for spec in (
    RegisterSpec(Reg.WHO_AM_I, 1, _RO, "<B", "0xC5 for this board"),
    RegisterSpec(Reg.PROTOCOL_VERSION, 1, _RO, "<B", "the protocol version the register file speaks"),
    RegisterSpec(Reg.INFO_0, 25, _RO, "", "the IDENTIFY reply payload, bytes 0..24"),
    RegisterSpec(Reg.INFO_1, 25, _RO, "", "the IDENTIFY reply payload, bytes 25..49"),
    RegisterSpec(Reg.INFO_2, 24, _RO, "", "the IDENTIFY reply payload, bytes 50..73"),
    RegisterSpec(Reg.STATUS, 1, _RO, "<B", "Status bits"),
    RegisterSpec(Reg.ERROR, 4, _RO, "<BBH", "u8 code, u8 request type, u16 detail of the last refusal"),
    RegisterSpec(Reg.CONTROL, 1, _WO, "<B", "Control bits: the command a write starts (self-clearing)"),
    RegisterSpec(Reg.MEAS_CONFIG, 3, _RW, "<BH", "u8 axes mask, u16 averaging of START_MEASUREMENT"),
    RegisterSpec(Reg.STATE, 14, _RO, "<BiiiB", "u8 polarity, i32 DAC x, y, z, u8 streaming"),
    RegisterSpec(Reg.SEQ_CONFIG, 3, _RW, "<HB", "u16 repeat, u8 step count of START_SEQUENCE"),
    RegisterSpec(Reg.SEQ_STEPS_0, 16, _RW, _STEP_LAYOUT, "sequence steps 0..3 (u8 op, u8 arg_a, u16 arg_b each)"),
    RegisterSpec(Reg.SEQ_STEPS_1, 16, _RW, _STEP_LAYOUT, "sequence steps 4..7"),
    RegisterSpec(Reg.SEQ_STEPS_2, 16, _RW, _STEP_LAYOUT, "sequence steps 8..11"),
    RegisterSpec(Reg.SEQ_STEPS_3, 16, _RW, _STEP_LAYOUT, "sequence steps 12..15"),
    RegisterSpec(Reg.RESULT_LENGTH, 2, _RO, "<H", "u16 bytes of the last sequence's result"),
    RegisterSpec(Reg.RESULT_PAGE, 1, _RW, "<B", "u8 page of the result RESULT_DATA shows"),
    RegisterSpec(Reg.RESULT_DATA, 28, _RO, "", "28 bytes of the result at page * 28 (fewer on the last page)",
                 variable=True),
    RegisterSpec(Reg.LEVELS, 28, _RO, "<6iBBH",
                 "i32 SET x, y, z, i32 RESET x, y, z, u8 polarity, u8 clipped mask, u16 averaging"),
    RegisterSpec(Reg.DAC_X, 4, _RW, "<i", "i32 compensation DAC code, x"),
    RegisterSpec(Reg.DAC_Y, 4, _RW, "<i", "i32 compensation DAC code, y"),
    RegisterSpec(Reg.DAC_Z, 4, _RW, "<i", "i32 compensation DAC code, z"),
    RegisterSpec(Reg.TEMPERATURE, 4, _RO, "<i", "i32 milli-degC"),
    RegisterSpec(Reg.ACCEL, 12, _RO, "<iii", "i32 x, y, z micro-g, the mean of ACCEL_AVERAGING readings"),
    RegisterSpec(Reg.ACCEL_AVERAGING, 2, _RW, "<H", "u16 accelerometer readings averaged"),
    RegisterSpec(Reg.FIFO_CONFIG, 8, _RW, "<BBHI", "u8 axes mask, u8 flags, u16 averaging, u32 period_us"),
    RegisterSpec(Reg.FIFO_STATUS, 16, _RO, "<HHIII",
                 "u16 held, u16 sample size, u32 counter of the oldest, u32 dropped, u32 taken"),
    RegisterSpec(Reg.FIFO_DATA, 28, _RO, "<IB", "u32 counter of the first, u8 count, then whole samples (a peek)",
                 variable=True),
    RegisterSpec(Reg.FIFO_POP, 5, _WO, "<IB", "u32 counter of the first sample to release, u8 count"),
    RegisterSpec(Reg.CAL_INFO, 14, _RO, "<BBIHHHH", "the CAL_INFO reply payload"),
    RegisterSpec(Reg.CAL_POINTER, 2, _RW, "<H", "u16 offset into the active record for CAL_DATA reads"),
    RegisterSpec(Reg.CAL_DATA, CAL_CHUNK, _RO, "", "up to 24 bytes of the active record from CAL_POINTER",
                 variable=True),
    RegisterSpec(Reg.CAL_WRITE, 2 + CAL_CHUNK, _WO, "<H", "u16 offset, then up to 24 bytes of the record being "
                 "written", variable=True),
    RegisterSpec(Reg.CAL_COMMAND, 7, _WO, "<BHHH", "u8 op, u16 length, u16 record CRC, u16 format"),
    RegisterSpec(Reg.ADDRESS, 2, _WO, "<BB", "u8 new 7-bit address, u8 0xA5; effective after reset"),
)}

# derived from the table; registers of one byte carry no CRC-16, every wider one does
REGISTER_SIZES: dict[Reg, int] = {reg: spec.size for reg, spec in REGISTERS.items()}
VARIABLE_LENGTH = {reg for reg, spec in REGISTERS.items() if spec.variable}  # up to the size above
LEVELS = REGISTERS[Reg.LEVELS].fields
FIFO_STATUS = REGISTERS[Reg.FIFO_STATUS].fields


def pack(reg: Reg, *values: int) -> bytes:
    """A register's fixed fields as bytes, by the layout the map declares.

    Raises:
        struct.error: the values do not fit the register's layout.
    """
    return REGISTERS[reg].fields.pack(*values)


def unpack(reg: Reg, data: bytes) -> tuple[int, ...]:
    """A register's fixed fields from its bytes (the head of a variable register).

    Raises:
        struct.error: fewer bytes than the layout needs.
    """
    values: tuple[int, ...] = REGISTERS[reg].fields.unpack_from(data)
    return values


def crc8_smbus(data: bytes | bytearray, crc: int = 0) -> int:
    """SMBus PEC: CRC-8, polynomial x^8 + x^2 + x + 1 (0x07), initial 0, no reflection."""
    for byte in bytes(data):
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


class IntegrityError(ValueError):
    """PEC or CRC-16 of a register transfer does not check: the transfer must be repeated."""


def is_wide(reg: int) -> bool:
    """Registers wider than one byte carry a CRC-16 over register address and data."""
    try:
        return REGISTER_SIZES[Reg(reg)] > 1
    except ValueError:
        return True  # an unknown register is treated as wide; the target refuses it anyway


def encode_write(address: int, reg: int, data: bytes) -> bytes:
    """The bytes of a register write after the address byte: reg, data, [CRC-16], PEC."""
    body = bytes([reg]) + bytes(data)
    if is_wide(reg):
        body += struct.pack("<H", crc16_ccitt_false(body))
    return body + bytes([crc8_smbus(bytes([address << 1]) + body)])


def decode_write(address: int, wire: bytes) -> tuple[int, bytes]:
    """The target's side of :func:`encode_write`: (reg, data); IntegrityError if damaged.

    Whether a CRC-16 is expected follows from the register: every register wider than
    one byte carries it (REGISTER_SIZES).
    """
    if len(wire) < 2:
        raise IntegrityError("register write shorter than register and PEC")
    if crc8_smbus(bytes([address << 1]) + wire[:-1]) != wire[-1]:
        raise IntegrityError("PEC mismatch on write")
    reg, data = wire[0], wire[1:-1]
    if not is_wide(reg):
        return reg, data
    if len(data) < 3:
        raise IntegrityError(f"write to register 0x{reg:02X} lacks its CRC-16")
    payload, (crc,) = data[:-2], struct.unpack("<H", data[-2:])
    if crc16_ccitt_false(bytes([reg]) + payload) != crc:
        raise IntegrityError("CRC-16 mismatch on write")
    return reg, payload


def read_length(reg: int, data_length: int) -> int:
    """Bytes the host reads back for ``data_length`` data bytes of ``reg``: data, [CRC-16], PEC."""
    return data_length + (2 if is_wide(reg) else 0) + 1


def encode_read_reply(address: int, reg: int, data: bytes) -> bytes:
    """What the target sends for a read of ``reg``: data, [CRC-16 over reg + data], PEC."""
    body = bytes(data)
    if is_wide(reg):
        body += struct.pack("<H", crc16_ccitt_false(bytes([reg]) + body))
    pec = crc8_smbus(bytes([address << 1, reg, (address << 1) | 1]) + body)
    return body + bytes([pec])


def decode_read_reply(address: int, reg: int, wire: bytes, data_length: int) -> bytes:
    """Check PEC and CRC-16 of a register read; the data, or IntegrityError."""
    if len(wire) != read_length(reg, data_length):
        raise IntegrityError(f"read of {len(wire)} bytes, expected {read_length(reg, data_length)}")
    if crc8_smbus(bytes([address << 1, reg, (address << 1) | 1]) + wire[:-1]) != wire[-1]:
        raise IntegrityError("PEC mismatch on read")
    data = wire[:data_length]
    if is_wide(reg):
        (crc,) = struct.unpack("<H", wire[data_length:data_length + 2])
        if crc16_ccitt_false(bytes([reg]) + data) != crc:
            raise IntegrityError("CRC-16 mismatch on read")
    return data

