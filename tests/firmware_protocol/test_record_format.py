"""Calibration record formats 1, 2 and 3 (PROTOCOL.md §5.1), checked against the table's offsets."""

from __future__ import annotations

import json
import math
import struct

import pytest

from firmware_protocol.calibration import (
    RECORD_FORMAT,
    RECORD_FORMATS,
    RECORD_SIZES,
    CalibrationRecord,
    CalibrationRecordError,
)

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
    struct.pack_into("<d", out, 260, 18.8)  # field_strength: > 0 (5.1's field ranges)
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
                               field_strength=18.8, calibration_temperature_c=24.75, measurement_mode="feedback",
                               forced=True)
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
    with pytest.raises(CalibrationRecordError, match="format 3 has 388"):
        CalibrationRecord.unpack(b"\x03\x00" + bytes(350))
    with pytest.raises(CalibrationRecordError, match="format 4"):
        CalibrationRecord.unpack(b"\x04\x00" + bytes(386))


# --- format 3: each compensation coil's own field-factor tempco ----------------------------------------

def _format2_bytes(fmt: int = 2, temp: float = 24.75, mode: int = 1, flags: int = 0) -> bytes:
    # §5.1's table: format 1's layout with the format field set, then bytes 352..363.
    out = bytearray(_format1_bytes()) + bytearray(12)
    struct.pack_into("<H", out, 0, fmt)
    struct.pack_into("<d", out, 352, temp)
    out[360], out[361] = mode, flags  # 362..363 reserved, 0
    return bytes(out)


def _format3_bytes(x: float, y: float, z: float, **kw: float) -> bytes:
    # §5.1's table: format 2 with format 3 in bytes 0..1, then f64 at 364, 372 and 380, 388 bytes in all.
    out = bytearray(_format2_bytes(3, **kw)) + bytearray(24)  # type: ignore[arg-type]
    struct.pack_into("<d", out, 364, x)
    struct.pack_into("<d", out, 372, y)
    struct.pack_into("<d", out, 380, z)
    return bytes(out)


def _feedback(**kw: object) -> CalibrationRecord:
    """The record _format1_bytes holds, measured in feedback mode at 24.75 degC (format left to the codec)."""
    return CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                             heading_offset_deg=3.5, field_strength=18.8, n_points=40, board_serial="SN01",
                             calibration_temperature_c=24.75,
                             measurement_mode="feedback", **kw)  # type: ignore[arg-type]


def test_format_3_fields_sit_where_the_table_says() -> None:
    record = _feedback(coil_tempco_x_pct_per_k=0.0103, coil_tempco_y_pct_per_k=0.0097)
    assert record.format == 3 and 3 in RECORD_FORMATS and RECORD_SIZES[3] == 388
    assert record.pack() == _format3_bytes(0.0103, 0.0097, math.nan)
    back = CalibrationRecord.unpack(_format3_bytes(0.0103, 0.0097, math.nan))
    assert back == record and back.coil_tempco_z_pct_per_k is None
    assert back.measured_coil_tempcos() == {"x": 0.0103, "y": 0.0097}


def test_format_3_round_trips_bytes_json_record() -> None:
    # PROTOCOL.md R5.1-json
    data3 = bytearray(_format3_bytes(0.0101, -0.0002, 0.0099))  # _format1_bytes is 2-D: made 3-D here
    data3[3] = 3
    record = CalibrationRecord.unpack(bytes(data3))
    assert (record.coil_tempco_x_pct_per_k, record.coil_tempco_y_pct_per_k,
            record.coil_tempco_z_pct_per_k) == (0.0101, -0.0002, 0.0099)
    doc = json.loads(json.dumps(record.to_json_dict()))
    assert doc["format"] == 3 and doc["coil_tempco_z_pct_per_k"] == 0.0099
    assert CalibrationRecord.from_json_dict(doc) == record
    assert CalibrationRecord.from_json_dict(doc).pack() == bytes(data3)
    unset = CalibrationRecord.unpack(_format3_bytes(math.nan, math.nan, math.nan))
    assert unset.format == 3 and unset.measured_coil_tempcos() == {}  # another writer's: read, kept as it was
    assert unset.pack() == _format3_bytes(math.nan, math.nan, math.nan)
    assert json.loads(json.dumps(unset.to_json_dict()))["coil_tempco_x_pct_per_k"] is None


def test_a_record_without_coil_tempcos_is_format_2_byte_for_byte() -> None:
    record = _feedback()
    assert record.format == RECORD_FORMAT == 2 and record.pack() == _format2_bytes()
    assert record.measured_coil_tempcos() == {}
    doc = record.to_json_dict()  # a format 2 file carries no new keys: an older tool still reads it
    assert not [k for k in doc if k.startswith("coil_tempco")]
    assert CalibrationRecord.unpack(_format2_bytes()) == record
    dropped = _feedback(coil_tempco_x_pct_per_k=0.01).with_coil_tempcos(None)
    assert dropped.format == 2 and dropped.pack() == _format2_bytes()
    assert record.with_coil_tempcos({"y": 0.0105}).pack() == _format3_bytes(math.nan, 0.0105, math.nan)


@pytest.mark.parametrize("kw, fragment", [
    ({"coil_tempco_x_pct_per_k": math.nan}, r"coil_tempco_x_pct_per_k nan %/K is not within -0\.1\.\.0\.1"),
    ({"coil_tempco_y_pct_per_k": math.inf}, r"coil_tempco_y_pct_per_k inf %/K is not within"),
    ({"coil_tempco_x_pct_per_k": 0.1001},
     r"0\.1001 %/K is not within -0\.1\.\.0\.1 %/K \(the note's coil tempco is 0\.01"),
    ({"coil_tempco_y_pct_per_k": -0.2}, r"-0\.2 %/K is not within"),
    ({"coil_tempco_x_pct_per_k": "0.01"}, "coil_tempco_x_pct_per_k must be a number"),
    ({"coil_tempco_x_pct_per_k": True}, "coil_tempco_x_pct_per_k must be a number"),
    ({"coil_tempco_x_pct_per_k": 0.01, "measurement_mode": "open_loop"},
     "set in an open_loop record: a coil's tempco corrects feedback readings only"),
    ({"coil_tempco_z_pct_per_k": 0.01}, r"coil_tempco_z_pct_per_k is set in a 2-D record \(dims 2, no z coil\)"),
    ({"coil_tempco_x_pct_per_k": 0.01, "format": 2}, "record format 2 holds no coil tempco .* use format 3"),
    ({"coil_tempco_y_pct_per_k": 0.01, "format": 1}, "record format 1 holds no .* use format 3"),
    ({"coil_tempco_y_pct_per_k": 0.01, "format": 1, "measurement_mode": "open_loop"},
     "record format 1 holds no coil tempco"),
])
def test_coil_tempcos_a_record_cannot_hold_are_refused(kw: dict, fragment: str) -> None:
    # PROTOCOL.md R5.1-ranges
    fields = {"model": "ELLIPSE", "dims": 2, "offset": (0.0, 0.0), "matrix": ((1.0, 0.0), (0.0, 1.0)),
              "measurement_mode": "feedback", **kw}
    with pytest.raises(CalibrationRecordError, match=fragment) as info:
        CalibrationRecord(**fields)
    assert "\n" not in str(info.value)
    doc = dict(fields, offset=[0.0, 0.0], matrix=[[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(CalibrationRecordError, match=fragment):  # the same from a JSON file
        CalibrationRecord.from_json_dict(doc)


def test_format_3_bytes_a_record_cannot_hold_are_refused() -> None:
    with pytest.raises(CalibrationRecordError, match="0.5 %/K is not within"):
        CalibrationRecord.unpack(_format3_bytes(0.5, math.nan, math.nan))
    with pytest.raises(CalibrationRecordError, match="open_loop record"):
        CalibrationRecord.unpack(_format3_bytes(0.01, math.nan, math.nan, mode=0))
    with pytest.raises(CalibrationRecordError, match="2-D record"):
        CalibrationRecord.unpack(_format3_bytes(math.nan, math.nan, 0.01))
    with pytest.raises(CalibrationRecordError, match="388 bytes, format 2 has 364"):
        CalibrationRecord.unpack(_format2_bytes() + bytes(24))
    with pytest.raises(CalibrationRecordError, match="364 bytes, format 3 has 388"):
        CalibrationRecord.unpack(_format3_bytes(0.01, 0.01, math.nan)[:364])


def test_coil_tempcos_for_an_unknown_axis_are_refused() -> None:
    with pytest.raises(CalibrationRecordError, match="axis 'w': the coils are x, y, z"):
        _feedback().with_coil_tempcos({"w": 0.01})


# --- vectors/records.json (PROTOCOL.md §9): what other implementations are held to -------------------

def _record_vectors() -> list[dict]:
    from pathlib import Path

    import firmware_protocol
    return json.loads((Path(firmware_protocol.__file__).with_name("vectors") / "records.json").read_text())


@pytest.mark.parametrize("case", _record_vectors(), ids=lambda c: c["name"])
def test_record_vectors_read_and_write_as_they_say(case: dict) -> None:
    # PROTOCOL.md R5.1-format-read R9-record-vectors
    data = bytes.fromhex(case["record"])
    if "error" in case:
        with pytest.raises(CalibrationRecordError, match=case["error"]):
            CalibrationRecord.unpack(data)
        return
    record = CalibrationRecord.unpack(data)
    assert record == CalibrationRecord.from_json_dict(case["calibration"])
    assert CalibrationRecord.from_json_dict(case["calibration"]).pack() == data
    assert len(data) == {1: 352, 2: 364, 3: 388}[struct.unpack_from("<H", data)[0]]  # §5.1's sizes
    # what a reader of open-loop readings does follows from byte 360 (§5.1), not from the codec
    mode = data[360] if len(data) > 352 else 0
    assert case["open_loop_reader"] == ("loads" if mode == 0 else "refuses_mode")


def test_record_vectors_hold_every_format_and_the_format_3_offsets() -> None:
    cases = {c["name"]: c for c in _record_vectors()}
    formats = {struct.unpack_from("<H", bytes.fromhex(c["record"]))[0] for c in cases.values() if "calibration" in c}
    assert formats == {1, 2, 3}
    xyz = bytes.fromhex(cases["format3_feedback_coil_tempcos_xyz"]["record"])
    assert struct.unpack_from("<3d", xyz, 364) == (0.0103, 0.0097, 0.0101)  # §5.1: 364, 372, 380
    assert xyz[360] == 1  # a feedback record


def _spec_table() -> list[tuple[int, str, str]]:
    """(offset, type, field) of each row of PROTOCOL.md §5.1's record table, as the text has them."""
    from pathlib import Path

    import firmware_protocol
    text = (Path(firmware_protocol.__file__).with_name("PROTOCOL.md")).read_text(encoding="utf-8")
    section = text.split("### 5.1 ", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].isdigit():
            rows.append((int(cells[0]), cells[1], cells[2]))
    return rows


_SPEC_TYPES = {"u8": "B", "u16": "H", "u32": "I", "f64": "d"}


def test_every_field_of_a_format_3_record_sits_where_the_spec_table_says() -> None:
    """Each row of the text's table read from the packed bytes at its offset, with its type, against the value
    the record holds: the layout is the text's, whatever the codec's struct strings say."""
    record = CalibrationRecord(
        model="ELLIPSOID_ALIGNED", dims=3, offset=(1.5, -2.25, 0.125),
        matrix=((1.01, 0.02, -0.003), (0.02, 0.97, 0.01), (-0.003, 0.01, 1.02)),
        rotation=((0.9998, -0.02, 0.0), (0.02, 0.9998, 0.0), (0.0, 0.0, 1.0)),
        accel_alignment=((0.999, 0.0, 0.04), (0.0, 1.0, 0.0), (-0.04, 0.0, 0.999)), heading_offset_deg=0.75,
        declination_deg=4.34, field_strength=47.9, residual_rms=0.0012, coverage=0.94, n_points=160,
        created_unix_s=1797350400.5, created_by="spec table", board_serial="SIM-7", calibration_temperature_c=-12.5,
        measurement_mode="feedback", forced=True, coil_tempco_x_pct_per_k=0.0103, coil_tempco_y_pct_per_k=0.0097,
        coil_tempco_z_pct_per_k=0.0101)
    data = record.pack()
    doc = record.to_json_dict()
    rows = _spec_table()
    assert [r[2] for r in rows[-3:]] == ["coil_tempco_x_pct_per_k", "coil_tempco_y_pct_per_k",
                                         "coil_tempco_z_pct_per_k"]
    end = 0
    for offset, kind, name in rows:
        assert offset == end, f"{name}: the table leaves a gap or an overlap at {end}"
        if kind.startswith("char["):
            size = int(kind[5:-1])
            assert data[offset:offset + size].rstrip(b"\x00").decode() == doc[name], name
        else:
            base, _, count = kind.partition(" ×")
            n = int(count or 1)
            values = struct.unpack_from(f"<{n}{_SPEC_TYPES[base]}", data, offset)
            size = struct.calcsize(f"<{n}{_SPEC_TYPES[base]}")
            expected = {"model": 5, "measurement_mode": 1, "flags": 1, "reserved": 0}.get(name, doc.get(name))
            if isinstance(expected, list):
                expected = [x for row in expected for x in (row if isinstance(row, list) else [row])]
            assert list(values) == (expected if isinstance(expected, list) else [expected]), name
        end = offset + size
    assert end == len(data) == 388  # §5.1: a format 3 record is 388 bytes, the table's last row ends there
