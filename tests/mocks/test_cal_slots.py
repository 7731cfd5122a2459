"""The simulator's calibration slots are PROTOCOL.md §5's: two slots of 16 + cal_capacity bytes, slot 1 right
after slot 0, so a small part's storage (cal_capacity below 1008) is laid out as the text says. The image is
read byte by byte at the offsets §5 gives, the header unpacked from §5's table, not through the storage module."""

from __future__ import annotations

import struct

import pytest

from drivers import CompassError
from firmware_protocol import messages as m
from firmware_protocol.calibration import RECORD_FORMAT, CalibrationRecord
from firmware_protocol.crc import crc16_ccitt_false
from tests.conftest import open_sim

RECORD = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                           field_strength=18.0, board_serial="SLOTS")


def _header(image: bytes, at: int) -> tuple[bytes, int, int, int, int, int]:
    """§5's header table: magic, generation, record format, length, record CRC, header CRC."""
    magic, generation, fmt, length, record_crc, header_crc = struct.unpack_from("<4sIHHHH", image, at)
    return magic, generation, fmt, length, record_crc, header_crc


@pytest.mark.parametrize("capacity", [464, 1008])
def test_slots_are_header_plus_cal_capacity(link, capacity) -> None:
    board, sim = open_sim(f"mock://?profile=ideal&cal_capacity={capacity}", link=link)
    assert board.info.cal_capacity == capacity
    record = RECORD.pack()
    assert len(record) <= capacity
    board.cal_write(record, RECORD_FORMAT)  # generation 1: slot 0 (no slot was valid)
    board.cal_write(record, RECORD_FORMAT)  # generation 2: the other slot, slot 1
    slot_1 = 16 + capacity  # slot 1 right after slot 0 (§5)
    image = sim.nvm.read(0, 2 * slot_1 + 16)
    magic, generation, fmt, length, record_crc, header_crc = _header(image, slot_1)
    assert (magic, generation, fmt, length) == (b"KMZC", 2, RECORD_FORMAT, len(record))
    assert record_crc == crc16_ccitt_false(record) and header_crc == crc16_ccitt_false(image[slot_1:slot_1 + 14])
    assert image[slot_1 + 16:slot_1 + 16 + len(record)] == record
    assert image[:8] == bytes(8)  # slot 0, the older copy, retired: magic and generation programmed to zero
    assert board.cal_info().capacity == capacity
    assert board.cal_read() == (RECORD_FORMAT, record)


def test_a_record_longer_than_a_small_part_holds_is_refused_before_anything_is_erased(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&cal_capacity=300", link=link)
    record = RECORD.pack()
    assert len(record) > 300
    board.cal_write(record[:90], RECORD_FORMAT)  # something fits
    with pytest.raises(CompassError, match="300"):
        board.cal_write(record, RECORD_FORMAT)
    assert board.cal_read() == (RECORD_FORMAT, record[:90])  # the record it had is still there


def test_the_board_itself_refuses_a_length_beyond_its_capacity(link) -> None:
    """Past the host's own check, on the wire: §4.13's BAD_ARGUMENT with the capacity as detail."""
    from drivers import DeviceError
    board, _ = open_sim("mock://?profile=ideal&cal_capacity=300", link=link)
    with pytest.raises(DeviceError) as caught:
        board.transport.request(m.CalWriteBegin(301, 0, RECORD_FORMAT), idempotent=True, work_s=0.1)
    assert (caught.value.code, caught.value.detail) == (m.ErrorCode.BAD_ARGUMENT, 300)


def test_the_largest_record_fits_the_smallest_slot_the_text_shows(link) -> None:
    """A format 3 record (PROTOCOL.md §5.1: 388 bytes) in a cal_capacity 464 slot, its header saying format 3."""
    board, sim = open_sim("mock://?profile=ideal&cal_capacity=464", link=link)
    record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                               measurement_mode="feedback", coil_tempco_x_pct_per_k=0.0104,
                               coil_tempco_y_pct_per_k=0.0096).pack()
    assert len(record) == 388
    board.cal_write(record, 3)
    magic, generation, fmt, length, record_crc, _ = _header(sim.nvm.read(0, 16), 0)
    assert (magic, generation, fmt, length) == (b"KMZC", 1, 3, 388) and record_crc == crc16_ccitt_false(record)
    assert sim.nvm.read(16, 388) == record
    assert board.cal_read() == (3, record)
