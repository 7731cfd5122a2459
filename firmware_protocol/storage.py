"""Calibration storage container: two slots, a generation counter and CRCs (PROTOCOL.md §5).

Pure functions over the bytes of a non-volatile memory image, shared by the simulated
board and by host-side checks. What a record *holds* is defined elsewhere (the
calibration record); here it is opaque bytes with a format number.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from . import precompiled
from .crc import crc16_ccitt_false

SLOT_MAGIC = b"KMZC"
SLOT_HEADER = struct.Struct("<4sIHHHH")  # magic, generation, format, length, record crc, header crc
SLOT_HEADER_SIZE = SLOT_HEADER.size  # 16
SLOT_SIZE = 1024  # the slot of a board with the largest capacity (every version-1 board)
SLOT_COUNT = 2
RECORD_CAPACITY = SLOT_SIZE - SLOT_HEADER_SIZE  # 1008: the largest cal_capacity
STORAGE_SIZE = SLOT_SIZE * SLOT_COUNT
ERASED_BYTE = 0xFF
ERASED_GENERATION = 0xFFFFFFFF
RETIRED_MAGIC_UNIT = bytes(8)  # programmed over the first 8 bytes of the older slot after a commit


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class SlotHeader:
    """The header of a calibration slot: generation, record format, length and CRC (PROTOCOL.md §5)."""

    generation: int
    record_format: int
    length: int
    record_crc: int

    def pack(self) -> bytes:
        """The header's bytes, its own CRC included."""
        head = struct.pack("<4sIHHH", SLOT_MAGIC, self.generation, self.record_format, self.length,
                           self.record_crc)
        return head + struct.pack("<H", crc16_ccitt_false(head))


@dataclass(frozen=True)
class StoredRecord:
    """A valid record found in a slot, with its header."""

    slot: int
    header: SlotHeader
    data: bytes


_DATACLASS_CODE.close()  # the last dataclass of this module is made


def slot_size(capacity: int = RECORD_CAPACITY) -> int:
    """Bytes of one slot of a board whose cal_capacity is ``capacity``: the header and the record (§5)."""
    if not 0 < capacity <= RECORD_CAPACITY:
        raise ValueError(f"cal_capacity {capacity} is outside 1..{RECORD_CAPACITY}")
    return SLOT_HEADER_SIZE + capacity


def storage_size(capacity: int = RECORD_CAPACITY) -> int:
    """Bytes of both slots: what the calibration storage occupies, slot 1 right after slot 0."""
    return SLOT_COUNT * slot_size(capacity)


def slot_offset(slot: int, capacity: int = RECORD_CAPACITY) -> int:
    """Where slot ``slot`` starts in the storage image."""
    return slot * slot_size(capacity)


def parse_slot(image: bytes, slot: int, capacity: int = RECORD_CAPACITY) -> StoredRecord | None:
    """The record in ``slot`` if its header and data are intact, else None."""
    base = slot_offset(slot, capacity)
    raw = bytes(image[base:base + slot_size(capacity)])
    if len(raw) < SLOT_HEADER_SIZE:
        return None
    magic, generation, record_format, length, record_crc, header_crc = SLOT_HEADER.unpack_from(raw)
    if magic != SLOT_MAGIC or crc16_ccitt_false(raw[:SLOT_HEADER_SIZE - 2]) != header_crc:
        return None
    if generation == ERASED_GENERATION or length > capacity:
        return None
    data = raw[SLOT_HEADER_SIZE:SLOT_HEADER_SIZE + length]
    if crc16_ccitt_false(data) != record_crc:
        return None
    return StoredRecord(slot, SlotHeader(generation, record_format, length, record_crc), data)


def active_record(image: bytes, capacity: int = RECORD_CAPACITY) -> StoredRecord | None:
    """The valid record with the highest generation, or None when no slot is valid."""
    records = [r for r in (parse_slot(image, s, capacity) for s in range(SLOT_COUNT)) if r is not None]
    if not records:
        return None
    return max(records, key=lambda r: r.header.generation)


def target_slot(image: bytes, capacity: int = RECORD_CAPACITY) -> int:
    """The slot a new record goes to: never the active one."""
    active = active_record(image, capacity)
    return 0 if active is None else 1 - active.slot


def next_generation(image: bytes, capacity: int = RECORD_CAPACITY) -> int:
    """The generation the next committed record gets (one past the active one, 1 when none)."""
    active = active_record(image, capacity)
    return 1 if active is None else active.header.generation + 1
