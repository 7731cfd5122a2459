"""Calibration record formats 1 and 2 (PROTOCOL.md §5.1), checked against the table's offsets."""

from __future__ import annotations

import math
import struct

import pytest

from firmware_protocol.calibration import RECORD_FORMAT, CalibrationRecord, CalibrationRecordError

IDENT = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]


def _format1_bytes() -> bytes:
    # Built field by field from the §5.1 table, not through the codec.
    out = bytearray(352)
    struct.pack_into("<HBB", out, 0, 1, 2, 2)  # format 1, ELLIPSE, dims 2
    struct.pack_into("<3d", out, 4, 1.0, 2.0, 0.0)
    struct.pack_into("<9d", out, 28, *IDENT)
    struct.pack_into("<9d", out, 100, *IDENT)
    struct.pack_into("<9d", out, 172, *IDENT)
    struct.pack_into("<d", out, 244, 3.5)
    struct.pack_into("<d", out, 252, math.nan)
    struct.pack_into("<I", out, 284, 40)
    out[296:299] = b"A/m"
    out[336:340] = b"SN01"
    return bytes(out)


def test_format_1_stays_readable_and_counts_as_open_loop() -> None:
    record = CalibrationRecord.unpack(_format1_bytes())
    assert record.format == 1 and record.model == "ELLIPSE" and record.heading_offset_deg == 3.5
    assert record.measurement_mode == "open_loop" and record.forced is False
    assert record.calibration_temperature_c is None and record.board_serial == "SN01"
    assert record.pack() == _format1_bytes()  # and it is kept as it was


def test_format_2_fields_sit_where_the_table_says() -> None:
    record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                               calibration_temperature_c=24.75, measurement_mode="feedback", forced=True)
    data = record.pack()
    assert RECORD_FORMAT == 2 and len(data) == 364
    assert struct.unpack_from("<H", data, 0) == (2,)
    assert struct.unpack_from("<dBBH", data, 352) == (24.75, 1, 1, 0)
    assert data[:2] + data[2:352] != _format1_bytes()
    assert CalibrationRecord.unpack(data) == record
    back = CalibrationRecord.from_json_dict(record.to_json_dict())
    assert back == record and record.to_json_dict()["measurement_mode"] == "feedback"
    unknown = CalibrationRecord(model="NONE", dims=2, offset=(0.0, 0.0), matrix=((1.0, 0.0), (0.0, 1.0)))
    assert math.isnan(struct.unpack_from("<d", unknown.pack(), 352)[0])
    assert unknown.pack()[360:362] == b"\x00\x00"  # open loop, not forced


@pytest.mark.parametrize("patch, fragment", [
    ((360, b"\x02"), "measurement mode code 2"),
    ((361, b"\x02"), "record flags"),
])
def test_format_2_unknown_codes_are_refused(patch: tuple[int, bytes], fragment: str) -> None:
    data = bytearray(CalibrationRecord(model="NONE", dims=2, offset=(0.0, 0.0),
                                       matrix=((1.0, 0.0), (0.0, 1.0))).pack())
    data[patch[0]:patch[0] + 1] = patch[1]
    with pytest.raises(CalibrationRecordError, match=fragment):
        CalibrationRecord.unpack(bytes(data))


def test_format_1_cannot_carry_format_2_fields() -> None:
    with pytest.raises(CalibrationRecordError, match="format 2"):
        CalibrationRecord(model="NONE", dims=2, offset=(0.0, 0.0), matrix=((1.0, 0.0), (0.0, 1.0)), format=1,
                          measurement_mode="feedback")
    with pytest.raises(CalibrationRecordError, match="352"):
        CalibrationRecord.unpack(_format1_bytes() + bytes(12))
    with pytest.raises(CalibrationRecordError, match="format 3"):
        CalibrationRecord.unpack(b"\x03\x00" + bytes(350))
