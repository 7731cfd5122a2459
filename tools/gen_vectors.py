"""Regenerate the test vectors from the codec: run only when the protocol version changes.

    python -m tools.gen_vectors

The files are committed; the tests hold the codec to them, so any change to the bytes
of version 1 fails the tests instead of silently rewriting the contract.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from firmware_protocol import messages as m
from firmware_protocol.cobs import cobs_encode
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.framing import HEADER, MAX_PAYLOAD, Frame, encode_frame

HERE = Path(__file__).resolve().parent.parent / "firmware_protocol" / "vectors"  # where the committed vectors live

# (name, message, seq, flags): every type, zeros in payloads, a maximum-length frame
MESSAGES: list[tuple[str, m.Message, int, int]] = [
    ("ping_empty", m.Ping(), 1, 0),
    ("ping_zeros", m.Ping(bytes([0, 0, 0, 1, 0])), 2, 0),
    ("ping_max", m.Ping(bytes(range(64))), 0xFFFF, 0),
    ("identify", m.Identify(), 3, 0),
    ("flip_set", m.Flip(m.Polarity.SET), 4, 0),
    ("flip_reset", m.Flip(m.Polarity.RESET), 5, 0),
    ("set_compensation", m.SetCompensation(m.Axis.Y, -1234), 6, 0),
    ("set_compensation_zero", m.SetCompensation(m.Axis.X, 0), 0x0100, 0),
    ("read_raw", m.ReadRaw(0x03, 16), 7, 0),
    ("read_temperature", m.ReadTemperature(), 8, 0),
    ("read_accel", m.ReadAccel(4), 9, 0),
    ("run_sequence_flipped", m.RunSequence(1, (
        m.SequenceStep(m.SequenceOp.FLIP, m.Polarity.SET), m.SequenceStep(m.SequenceOp.SETTLE, 0, 50),
        m.SequenceStep(m.SequenceOp.SAMPLE, 0x03, 16), m.SequenceStep(m.SequenceOp.FLIP, m.Polarity.RESET),
        m.SequenceStep(m.SequenceOp.SETTLE, 0, 50), m.SequenceStep(m.SequenceOp.SAMPLE, 0x03, 16))), 10, 0),
    ("stream_start", m.StreamStart(0x07, int(m.StreamFlag.FLIP), 1, 1000), 11, 0),
    ("stream_stop", m.StreamStop(), 12, 0),
    ("cal_info", m.CalInfo(), 13, 0),
    ("cal_read", m.CalRead(0, 512), 14, 0),
    ("cal_write_begin", m.CalWriteBegin(100, 0xBEEF, 1), 15, 0),
    ("cal_write_data", m.CalWriteData(0, bytes([1, 0, 2, 0, 0, 3])), 16, 0),
    ("cal_write_commit", m.CalWriteCommit(), 17, 0),
    ("cal_erase", m.CalErase(), 18, 0),
    ("reset", m.Reset(), 19, 0),
    ("get_state", m.GetState(), 20, 0),
    # responses
    ("ping_reply", m.PingReply(b"\x00hello\x00"), 2, 0x01),
    ("identify_reply", m.IdentifyReply(1, 0, 1, 0, "SIM-00000001", 7, 0x07, 0x07, 16, 16, 2.048, 100.0, 5.0,
                                       10.0, 22.0, 22.0, 22.0, 1.0, 100, 50, 1024, 65535, 1008), 3, 0x01),
    ("flip_reply", m.FlipReply(m.Polarity.SET), 4, 0),
    ("set_compensation_reply", m.SetCompensationReply(m.Axis.Y, -1234), 6, 0),
    ("read_raw_reply", m.ReadRawReply(0x03, 16, m.Polarity.SET, 0, (218624, -16)), 7, 0x04),
    ("read_raw_reply_clipped", m.ReadRawReply(0x07, 1, m.Polarity.RESET, 0x04, (0, -1, 32767)), 7, 0),
    ("read_temperature_reply", m.ReadTemperatureReply(-12500), 8, 0),
    ("read_accel_reply", m.ReadAccelReply(0, 500000, -1000000), 9, 0),
    ("run_sequence_reply", m.RunSequenceReply(1, (0x03, 0x03), (
        m.SequenceSample(1, 0, (218624, 120000)), m.SequenceSample(2, 0, (-100000, 0)))), 10, 0),
    ("stream_start_reply", m.StreamStartReply(26, 38, 1000), 11, 0x02),
    ("stream_stop_reply", m.StreamStopReply(1234, 5), 12, 0),
    ("cal_info_reply", m.CalInfoReply(1, 0, 3, 100, 0xBEEF, 1, 1008), 13, 0x04),
    ("cal_info_reply_empty", m.CalInfoReply(0, 0xFF, 0, 0, 0, 0, 1008), 13, 0),
    ("cal_read_reply", m.CalReadReply(0, bytes([0, 1, 2, 3, 0])), 14, 0x04),
    ("cal_write_begin_reply", m.CalWriteBeginReply(), 15, 0),
    ("cal_write_data_reply", m.CalWriteDataReply(0, 6), 16, 0),
    ("cal_write_commit_reply", m.CalWriteCommitReply(4), 17, 0x04),
    ("cal_erase_reply", m.CalEraseReply(), 18, 0),
    ("reset_reply", m.ResetReply(), 19, 0),
    ("get_state_reply", m.GetStateReply(2, 100, -100, 0, 0), 20, 0),
    ("error_reply", m.ErrorReply(m.MessageType.READ_ACCEL, m.ErrorCode.NOT_FITTED, 0), 9, 0),
    ("error_unsupported_version", m.ErrorReply(m.MessageType.IDENTIFY, m.ErrorCode.UNSUPPORTED_VERSION, 0x0101),
     3, 0x01),
]


def _stream_max() -> m.StreamData:
    size = m.stream_sample_size(0x03, m.StreamFlag.FLIP)
    count = m.stream_samples_per_frame(0x03, m.StreamFlag.FLIP)
    data = b"".join(bytes(i % 251 for i in range(k, k + size)) for k in range(count))
    return m.StreamData(4_000_000_000, count, 0x03, int(m.StreamFlag.FLIP), 17, data)


def _raw_frame(msg_type: int, seq: int, payload: bytes, crc_xor: int = 0, length: int | None = None) -> bytes:
    raw = HEADER.pack(1, msg_type, 0, seq, len(payload) if length is None else length) + payload
    crc = crc16_ccitt_false(raw) ^ crc_xor
    return cobs_encode(raw + crc.to_bytes(2, "little")) + b"\x00"


def message_cases() -> list[dict[str, Any]]:
    cases = []
    all_messages = MESSAGES + [
        ("stream_data_small", m.StreamData(7, 2, 0x01, 0, 0, bytes.fromhex("10000000c409" "eeffffffc409")), 0, 0x02),
        ("stream_data_max_frame", _stream_max(), 0xFFFE, 0x02),
    ]
    for name, message, seq, flags in all_messages:
        wire = m.encode_message(message, seq, flags)
        cases.append({"name": name, "message": m.message_to_dict(message), "seq": seq, "flags": flags,
                      "wire": wire.hex()})
    return cases


def error_cases() -> list[dict[str, Any]]:
    good = m.encode_message(m.Ping(b"abc"), 42)
    too_big = encode_frame(Frame(0x01, 1, b"\x01" * MAX_PAYLOAD))[:-1] + b"\x01" * 8 + b"\x00"
    return [
        {"name": "bad_crc", "wire": _raw_frame(0x01, 42, b"abc", crc_xor=0x0001).hex(), "error": "crc"},
        {"name": "truncated", "wire": (good[:-3] + b"\x00").hex(), "error": "cobs"},
        {"name": "length_mismatch", "wire": _raw_frame(0x01, 42, b"abc", length=5).hex(), "error": "length"},
        {"name": "short", "wire": (cobs_encode(b"\x01\x02\x03") + b"\x00").hex(), "error": "short"},
        {"name": "oversize", "wire": too_big.hex(), "error": "oversize"},
        # PROTOCOL.md 2.5: a header length above 1024 whose bytes all arrived stuffs to at least 1039 bytes
        {"name": "length_above_1024_all_bytes_there", "wire": _raw_frame(0x01, 7, b"\x01" * 1025).hex(),
         "error": "oversize"},
        {"name": "unknown_type", "wire": _raw_frame(0x3E, 1, b"").hex(), "error": "unknown_type"},
    ]


COBS_CASES = [  # the published examples (Cheshire and Baker; the Wikipedia table)
    ("00", "0101"),
    ("0000", "010101"),
    ("00110000", "0102110101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
    (bytes(range(0x01, 0xFF)).hex(), "ff" + bytes(range(0x01, 0xFF)).hex()),
    (bytes(range(0x00, 0xFF)).hex(), "01ff" + bytes(range(0x01, 0xFF)).hex()),
    (bytes(range(0x01, 0x100)).hex(), "ff" + bytes(range(0x01, 0xFF)).hex() + "02ff"),
    (bytes(range(0x02, 0x100)).hex() + "00", "ff" + bytes(range(0x02, 0x100)).hex() + "0101"),
    (bytes(range(0x03, 0x100)).hex() + "0001", "fe" + bytes(range(0x03, 0x100)).hex() + "0201"),
]


def _record_cases() -> list[dict[str, Any]]:
    """Calibration records of every format (§5.1) and records a reader refuses, with what a reader that
    corrects open-loop readings does with each (a board that reports its own heading)."""
    import dataclasses
    import math
    import struct

    from firmware_protocol.calibration import CalibrationRecord

    def identity(n: int) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(1.0 if i == j else 0.0 for j in range(n)) for i in range(n))

    flat = CalibrationRecord(model="ELLIPSE", dims=2, offset=(6.0, -3.5), matrix=((1.04, 0.03), (0.03, 0.93)),
                             heading_offset_deg=-1.25, field_strength=18.8, residual_rms=0.0011, coverage=1.0,
                             n_points=36, created_unix_s=1797350400.0, created_by="vectors", board_serial="SIM-1",
                             format=1)
    solid = CalibrationRecord(model="ELLIPSOID", dims=3, offset=(6.0, -3.5, 2.25),
                              matrix=((1.04, 0.03, -0.01), (0.03, 0.93, 0.02), (-0.01, 0.02, 1.01)),
                              accel_alignment=((0.9999, 0.0, 0.0141), (0.0, 1.0, 0.0), (-0.0141, 0.0, 0.9999)),
                              declination_deg=4.34, field_strength=48.0, residual_rms=0.0021, coverage=0.96,
                              n_points=160, created_unix_s=1797350400.0, created_by="vectors", board_serial="SIM-2",
                              calibration_temperature_c=24.5)
    feedback = dataclasses.replace(solid, measurement_mode="feedback", forced=True, board_serial="SIM-3")
    good = [
        ("format1_ellipse", flat),
        ("format2_open_loop_ellipsoid", solid),
        ("format2_feedback_forced", feedback),
        ("format3_feedback_coil_tempcos_xyz", feedback.with_coil_tempcos({"x": 0.0103, "y": 0.0097, "z": 0.0101})),
        ("format3_feedback_coil_tempcos_xy", dataclasses.replace(
            flat, format=2, measurement_mode="feedback", calibration_temperature_c=-10.0).with_coil_tempcos(
            {"x": 0.0112, "y": 0.0088})),
        ("format3_open_loop_no_coil_tempco", dataclasses.replace(solid, format=3)),
    ]
    out: list[dict[str, Any]] = []
    for name, record in good:
        out.append({"name": name, "record": record.pack().hex(),
                    "open_loop_reader": "loads" if record.measurement_mode == "open_loop" else "refuses_mode",
                    "calibration": record.to_json_dict()})

    def patched(record: CalibrationRecord, *edits: tuple[str, int, Any]) -> bytes:
        data = bytearray(record.pack())
        for fmt, at, value in edits:
            struct.pack_into(fmt, data, at, value)
        return bytes(data)

    xy = dict(good)["format3_feedback_coil_tempcos_xy"]
    xyz = dict(good)["format3_feedback_coil_tempcos_xyz"]
    bad = [
        ("format3_coil_tempco_in_open_loop", patched(xy, ("<B", 360, 0)), "refuses", "open_loop record"),
        ("format3_z_coil_tempco_in_2d", patched(xy, ("<d", 380, 0.01)), "refuses", "2-D record"),
        ("format3_coil_tempco_beyond_limit", patched(xyz, ("<d", 372, 0.5)), "refuses", "0.5 %/K is not within"),
        ("format3_coil_tempco_infinite", patched(xyz, ("<d", 364, math.inf)), "refuses", "inf %/K is not within"),
        ("format3_cut_to_format2_size", xyz.pack()[:364], "refuses", "364 bytes, format 3 has 388"),
        ("format2_with_format3_size", solid.pack() + bytes.fromhex("000000000000f87f") * 3, "refuses",
         "388 bytes, format 2 has 364"),
        ("format4_unknown", patched(xyz, ("<H", 0, 4)) + bytes(24), "refuses", "record format 4"),
        ("format2_unknown_flag", patched(solid, ("<B", 361, 2)), "refuses", "record flags 0x02"),
        ("format2_reserved_not_zero", patched(solid, ("<H", 362, 1)), "refuses", "reserved field"),
    ]
    for name, data, reader, error in bad:
        out.append({"name": name, "record": data.hex(), "open_loop_reader": reader, "error": error})
    return out


def main() -> None:
    (HERE / "records.json").write_text(json.dumps(_record_cases(), indent=1) + "\n")
    (HERE / "messages.json").write_text(json.dumps(message_cases(), indent=1) + "\n")
    (HERE / "frame_errors.json").write_text(json.dumps(error_cases(), indent=1) + "\n")
    (HERE / "cobs.json").write_text(json.dumps([{"decoded": d, "encoded": e} for d, e in COBS_CASES],
                                               indent=1) + "\n")
    (HERE / "crc.json").write_text(json.dumps([{"input_ascii": "123456789", "crc16_ccitt_false": "29b1"},
                                               {"input_ascii": "", "crc16_ccitt_false": "ffff"}], indent=1) + "\n")
    write_i2c()


def i2c_cases() -> list[dict[str, Any]]:
    """Register transactions as a bus analyser shows them after the address byte, PEC included."""
    import struct as _struct

    from firmware_protocol import registers as r

    a = r.DEFAULT_ADDRESS
    writes = [
        ("control_flip_set", r.Reg.CONTROL, bytes([r.Control.FLIP_SET])),
        ("control_start_sequence", r.Reg.CONTROL, bytes([r.Control.START_SEQUENCE])),
        ("dac_y", r.Reg.DAC_Y, _struct.pack("<i", -1234)),
        ("meas_config", r.Reg.MEAS_CONFIG, _struct.pack("<BH", 0x03, 16)),
        ("seq_config", r.Reg.SEQ_CONFIG, _struct.pack("<HB", 1, 6)),
        ("result_page", r.Reg.RESULT_PAGE, bytes([1])),
        ("cal_write", r.Reg.CAL_WRITE, _struct.pack("<H", 24) + bytes(range(24))),
        ("cal_command_commit", r.Reg.CAL_COMMAND, _struct.pack("<BHHH", r.CalOp.COMMIT, 0, 0, 0)),
        ("fifo_pop", r.Reg.FIFO_POP, _struct.pack("<IB", 100, 1)),
        ("address", r.Reg.ADDRESS, bytes([0x2D, r.ADDRESS_CHANGE_KEY])),
    ]
    reads = [
        ("who_am_i", r.Reg.WHO_AM_I, bytes([r.WHO_AM_I_VALUE])),
        ("status_reset_cal_valid", r.Reg.STATUS, bytes([r.Status.RESET | r.Status.CAL_VALID])),
        ("error_not_fitted", r.Reg.ERROR, _struct.pack("<BBH", m.ErrorCode.NOT_FITTED, m.MessageType.READ_ACCEL, 0)),
        ("temperature", r.Reg.TEMPERATURE, _struct.pack("<i", 25000)),
        ("levels", r.Reg.LEVELS, r.LEVELS.pack(218624, -16, 0, -218624, 16, 0, 2, 0, 16)),
        ("fifo_status", r.Reg.FIFO_STATUS, r.FIFO_STATUS.pack(3, 18, 1000, 2, 1005)),
        ("info_0", r.Reg.INFO_0, m.IdentifyReply(1, 0, 1, 0, "SIM-00000001", 7, 0x07, 0x07, 16, 16, 2.048, 100.0,
                                                5.0, 10.0, 22.0, 22.0, 22.0, 1.0, 100, 50, 1024, 65535,
                                                1008).pack()[:25]),
    ]
    out = []
    for name, reg, data in writes:
        out.append({"name": name, "address": a, "reg": int(reg), "kind": "write", "data": data.hex(),
                    "wire": r.encode_write(a, reg, data).hex()})
    for name, reg, data in reads:
        out.append({"name": name, "address": a, "reg": int(reg), "kind": "read", "data": data.hex(),
                    "wire": r.encode_read_reply(a, reg, data).hex()})
    return out


def write_i2c() -> None:
    (HERE / "i2c.json").write_text(json.dumps(i2c_cases(), indent=1) + "\n")
    (HERE / "crc8_smbus.json").write_text(json.dumps([{"input_ascii": "123456789", "crc8_smbus": "f4"}],
                                                     indent=1) + "\n")


if __name__ == "__main__":
    main()
