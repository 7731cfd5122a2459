"""Property-based fuzzing of every parser: nothing but the project's own errors, no hang, bounded memory.

Bounded example counts keep CI quick; `fuzz/atheris_targets.py` runs the same targets for longer.
"""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.procedures.capture import CaptureFileError, parse_csv
from bench.station.limits import LimitsError, load_limits
from firmware_protocol import messages as m
from firmware_protocol import registers as r
from firmware_protocol.batch import decode_stream_buffer
from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
from firmware_protocol.framing import MAX_ENCODED_FRAME, Frame, FrameDecoder, FrameError
from mocks.config import MockConfigError, load_profile, parse_mock_url

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(st.lists(st.binary(max_size=2500), max_size=8))
def test_frame_decoder(chunks: list[bytes]) -> None:
    decoder = FrameDecoder()
    for chunk in chunks:
        for item in decoder.feed(chunk):
            assert isinstance(item, (Frame, FrameError))
            if isinstance(item, Frame):
                try:
                    m.decode_message(item)
                except m.MessageError:
                    pass
        assert decoder.pending <= MAX_ENCODED_FRAME + 2500 and len(decoder._buffer) <= MAX_ENCODED_FRAME


@FUZZ
@given(st.binary(max_size=4000), st.binary(max_size=64))
def test_batch_decoder(data: bytes, carry: bytes) -> None:
    result = decode_stream_buffer(data, carry=carry)
    assert result.samples >= 0 and len(result.rest) <= len(data) + len(carry)


@FUZZ
@given(st.integers(0, 255), st.binary(max_size=40))
def test_message_payloads(msg_type: int, payload: bytes) -> None:
    try:
        m.decode_message(Frame(msg_type, 1, payload))
    except m.MessageError:
        pass


@FUZZ
@given(st.integers(0x08, 0x77), st.binary(max_size=40), st.integers(0, 255), st.integers(0, 40))
def test_register_codec(address: int, wire: bytes, reg: int, length: int) -> None:
    try:
        r.decode_write(address, wire)
    except r.IntegrityError:
        pass
    try:
        r.decode_read_reply(address, reg, wire, length)
    except r.IntegrityError:
        pass


@FUZZ
@given(st.text(max_size=600))
def test_capture_csv(text: str) -> None:
    try:
        capture = parse_csv(text)
    except CaptureFileError:
        return
    assert len(capture.x) == len(capture.y) == len(capture.flagged) > 0


@FUZZ
@given(st.lists(st.sampled_from(["x", "y", "z", "heading_deg", "pitch_deg", "roll_deg", "flagged", "t"]),
                min_size=1, max_size=5),
       st.lists(st.lists(st.one_of(st.floats(allow_nan=True), st.text(max_size=3), st.integers()), max_size=6),
                max_size=6))
def test_capture_csv_shaped(header: list[str], rows: list[list]) -> None:
    text = ",".join(header) + "\n" + "\n".join(",".join(str(c) for c in row) for row in rows)
    try:
        parse_csv(text)
    except CaptureFileError:
        pass


TOML_VALUES = st.one_of(st.integers(-10 ** 6, 10 ** 6), st.floats(allow_nan=False), st.booleans(),
                        st.text(max_size=8), st.lists(st.integers(), max_size=2))


def _toml(table: dict) -> str:
    lines = []
    for key, value in table.items():
        lines.append(f"{key} = {json.dumps(value) if not isinstance(value, bool) else str(value).lower()}")
    return "\n".join(lines) + "\n"


@FUZZ
@given(st.dictionaries(st.sampled_from(["noise_a_per_m", "adc_bits", "axes", "profile", "seed", "bogus",
                                        "accelerometer", "heading_deg"]), TOML_VALUES, max_size=4))
def test_profiles(tmp_path_factory, table: dict) -> None:
    path = tmp_path_factory.mktemp("p") / "profile.toml"
    text = _toml(table)
    if "inf" in text or "nan" in text.lower():
        return  # json.dumps writes Infinity, which is not TOML at all (a decode error is still ours)
    path.write_text(text)
    try:
        load_profile(str(path))
    except MockConfigError:
        pass


@FUZZ
@given(st.text(max_size=120))
def test_mock_urls(tail: str) -> None:
    try:
        parse_mock_url("mock://" + tail)
    except MockConfigError:
        pass


@FUZZ
@given(st.text(max_size=400))
def test_limits_files(tmp_path_factory, text: str) -> None:
    path = tmp_path_factory.mktemp("l") / "limits.toml"
    path.write_text(text)
    try:
        load_limits(path)
    except LimitsError:
        pass


JSONISH = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
                       lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5),
                                                                                          children, max_size=4),
                       max_leaves=12)


@FUZZ
@given(st.dictionaries(st.sampled_from(["model", "dims", "offset", "matrix", "rotation", "unit", "n_points",
                                        "declination_deg", "format", "report", "x"]), JSONISH, max_size=6))
def test_calibration_json(data: dict) -> None:
    try:
        CalibrationRecord.from_json_dict(data)
    except CalibrationRecordError:
        pass


@FUZZ
@given(st.binary(min_size=340, max_size=360))
def test_calibration_record_bytes(data: bytes) -> None:
    try:
        record = CalibrationRecord.unpack(data)
    except CalibrationRecordError:
        return
    assert record.dims in (2, 3) and all(math.isfinite(x) for x in record.offset)


@FUZZ
@given(st.lists(st.text(alphabet="<>|:.,-0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz[] ",
                        max_size=60), max_size=6))
def test_grbl_replies(lines: list[str]) -> None:
    """Whatever a controller answers, the driver raises only its own errors (or succeeds)."""
    from drivers import CompassError
    from drivers.clock import ManualClock
    from drivers.grbl import GrblStage

    clock = ManualClock()
    replies = "".join(line + "\r\n" for line in lines).encode()

    class Wire:
        timeout = 0
        in_waiting = 0

        def __init__(self) -> None:
            self.data = bytearray(replies)

        def write(self, data: bytes) -> int:
            return len(data)

        def flush(self) -> None:
            pass

        def read(self, n: int = 1) -> bytes:
            if not self.data:
                clock.sleep(self.timeout or 0.05)
                return b""
            out, self.data = bytes(self.data[:64]), self.data[64:]
            return out

        def reset_input_buffer(self) -> None:
            pass

        def close(self) -> None:
            pass

    try:
        stage = GrblStage("fuzz", clock=clock, serial_instance=Wire(), reply_timeout_s=0.2, move_timeout_s=0.5)
        stage.move_to(10.0)
    except CompassError:
        pass
