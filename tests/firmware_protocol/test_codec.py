"""The wire contract: CRC, COBS and every committed test vector, both ways."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from firmware_protocol import messages as m
from firmware_protocol.cobs import CobsDecodeError, cobs_decode, cobs_encode, cobs_max_encoded_length
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.framing import (
    MAX_ENCODED_FRAME,
    MAX_PAYLOAD,
    Frame,
    FrameDecodeError,
    FrameErrorKind,
    decode_frame,
    encode_frame,
)

VECTORS = Path(__file__).parents[2] / "firmware_protocol" / "vectors"


def _load(name: str) -> list[dict]:
    return json.loads((VECTORS / name).read_text())


def test_crc_check_value() -> None:
    # the catalogued check value of CRC-16/CCITT-FALSE
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    for case in _load("crc.json"):
        assert crc16_ccitt_false(case["input_ascii"].encode()) == int(case["crc16_ccitt_false"], 16)


def test_crc_continues_over_chunks() -> None:
    assert crc16_ccitt_false(b"6789", crc16_ccitt_false(b"12345")) == 0x29B1


@pytest.mark.parametrize("case", _load("cobs.json"), ids=lambda c: c["decoded"][:12])
def test_published_cobs_examples(case: dict) -> None:
    decoded, encoded = bytes.fromhex(case["decoded"]), bytes.fromhex(case["encoded"])
    assert cobs_encode(decoded) == encoded
    assert cobs_decode(encoded) == decoded
    assert len(encoded) <= cobs_max_encoded_length(len(decoded))


@pytest.mark.parametrize("bad", [b"", b"\x05\x01\x02", b"\x02\x00", b"\x00"])
def test_cobs_rejects_malformed(bad: bytes) -> None:
    with pytest.raises(CobsDecodeError):
        cobs_decode(bad)


@pytest.mark.parametrize("case", _load("messages.json"), ids=lambda c: c["name"])
def test_message_vector_both_ways(case: dict) -> None:
    # PROTOCOL.md R9-vectors
    message = m.message_from_dict(case["message"])
    wire = bytes.fromhex(case["wire"])
    assert m.encode_message(message, case["seq"], case["flags"]) == wire
    frame = decode_frame(wire)
    assert (frame.seq, frame.flags) == (case["seq"], case["flags"])
    assert m.decode_message(frame) == message


def test_vectors_cover_every_message_type() -> None:
    names = {case["message"]["type"] for case in _load("messages.json")}
    assert names == {cls.__name__ for cls in m.ALL_MESSAGES.values()}


def test_vectors_hold_zero_bytes_and_a_maximum_frame() -> None:
    cases = _load("messages.json")
    payloads = [decode_frame(bytes.fromhex(c["wire"])).payload for c in cases]
    assert sum(1 for p in payloads if 0 in p) >= 10
    longest = max(len(bytes.fromhex(c["wire"])) for c in cases)
    payload = max(len(decode_frame(bytes.fromhex(c["wire"])).payload) for c in cases)
    assert payload > MAX_PAYLOAD - 32  # a stream frame filled to its capacity
    assert longest <= MAX_ENCODED_FRAME + 1


@pytest.mark.parametrize("case", _load("frame_errors.json"), ids=lambda c: c["name"])
def test_error_vectors(case: dict) -> None:
    # PROTOCOL.md R9-frame-error-vectors R2.5-drop-order
    wire = bytes.fromhex(case["wire"])
    if case["error"] == "unknown_type":
        frame = decode_frame(wire)
        with pytest.raises(m.UnknownMessageType):
            m.decode_message(frame)
        return
    with pytest.raises(FrameDecodeError) as info:
        decode_frame(wire)
    assert info.value.error.kind == FrameErrorKind(case["error"])


def test_frame_built_by_hand_from_protocol_md() -> None:
    """SET_COMPENSATION y -1234, seq 6, as PROTOCOL.md §2 and §4.4 lay it out, byte by byte."""
    payload = bytes([1]) + (-1234).to_bytes(4, "little", signed=True)
    raw = bytes([1, 0x04, 0]) + (6).to_bytes(2, "little") + len(payload).to_bytes(2, "little") + payload
    raw += crc16_ccitt_false(raw).to_bytes(2, "little")
    # stuff by hand: split at zeros, each group prefixed with its length + 1
    groups = raw.split(b"\x00")
    stuffed = b"".join(bytes([len(g) + 1]) + g for g in groups) + b"\x00"
    assert all(len(g) < 254 for g in groups)
    assert m.encode_message(m.SetCompensation(m.Axis.Y, -1234), 6) == stuffed


def test_identify_reply_layout_is_74_bytes() -> None:
    assert m.IdentifyReply.STRUCT.size == 74  # PROTOCOL.md §4.2


def test_oversize_payload_is_refused_on_encode() -> None:
    with pytest.raises(ValueError):
        encode_frame(Frame(0x01, 1, bytes(MAX_PAYLOAD + 1)))


def test_stream_sample_layout() -> None:
    data = struct.pack("<iiiih", 10, -10, 20, -20, 2512) * 3
    msg = m.StreamData(5, 3, 0x03, int(m.StreamFlag.FLIP), 0, data)
    assert msg.samples() == [((10, -10, 20, -20), 2512)] * 3
    assert m.stream_sample_size(0x03, m.StreamFlag.FLIP) == 18
    assert m.stream_samples_per_frame(0x03, m.StreamFlag.FLIP) == (1024 - 12) // 18


def test_identify_reply_at_the_offsets_of_protocol_md() -> None:
    """PROTOCOL.md §4.2, each field written at its offset in the table (not through the codec's struct)."""
    p = bytearray(74)
    p[0] = 1  # protocol_version
    p[1:4] = bytes([0, 1, 2])  # firmware major, minor, patch
    p[4:20] = b"SIM-0000002A".ljust(16, b"\x00")
    p[20:24] = (7).to_bytes(4, "little")  # boot_counter
    p[24], p[25], p[26], p[27] = 0b011, 0b110, 16, 12  # axes x+y; temperature and calibration; ADC, DAC bits
    for offset, value in ((28, 2.048), (32, 100.0), (36, 5.0), (40, 10.0), (44, 22.0), (48, 21.5), (52, 0.0),
                          (56, 1.0)):
        p[offset:offset + 4] = struct.pack("<f", value)
    p[60:64] = (100).to_bytes(4, "little")  # conversion_time_us
    p[64:68] = (50).to_bytes(4, "little")  # flip_settle_us
    p[68:70] = (1024).to_bytes(2, "little")  # max_payload
    p[70:72] = (65535).to_bytes(2, "little")  # max_averaging: min(65535, 2^(32-16))
    p[72:74] = (1008).to_bytes(2, "little")  # cal_capacity
    r = m.IdentifyReply.unpack(bytes(p))
    assert (r.protocol_version, r.firmware_major, r.firmware_minor, r.firmware_patch) == (1, 0, 1, 2)
    assert r.serial_number == "SIM-0000002A" and r.boot_counter == 7
    assert (r.axes_mask, r.features, r.adc_bits, r.dac_bits) == (0b011, 0b110, 16, 12)
    assert (r.adc_full_scale_v, r.preamp_gain, r.sensor_supply_v, r.dac_full_scale_ma) == \
        pytest.approx((2.048, 100.0, 5.0, 10.0), rel=1e-7)
    assert (r.coil_field_factor_x_a_per_m_per_ma, r.coil_field_factor_y_a_per_m_per_ma,
            r.coil_field_factor_z_a_per_m_per_ma, r.flip_current_a) == (22.0, 21.5, 0.0, 1.0)
    assert (r.conversion_time_us, r.flip_settle_us, r.max_payload, r.max_averaging, r.cal_capacity) == \
        (100, 50, 1024, 65535, 1008)
    assert r.pack() == bytes(p)


def test_read_raw_reply_at_the_offsets_of_protocol_md() -> None:
    """PROTOCOL.md §4.5: u8 mask, u16 averaging, u8 polarity, u8 clipped, then an i32 sum per axis, x first."""
    payload = bytes([0b101]) + (64).to_bytes(2, "little") + bytes([2, 0b100]) + \
        (-123456).to_bytes(4, "little", signed=True) + (2**31 - 1).to_bytes(4, "little", signed=True)
    r = m.ReadRawReply.unpack(payload)
    assert (r.axes_mask, r.averaging, r.polarity, r.clipped_mask) == (0b101, 64, 2, 0b100)
    assert r.sums == (-123456, 2**31 - 1)  # x, then z: y is not in the mask
    assert r.pack() == payload
