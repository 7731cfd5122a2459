"""Conformance: replay PROTOCOL.md's transcripts (firmware_protocol/vectors/transcripts.json) against a board.

Each transcript is a sequence of requests and the replies the spec requires (written by hand from
the text, §9.2). Over serial the requests go out as raw frames with the sequence numbers and
versions the transcript names; over I2C they go through the register map (§7) as the host's
RegisterTransport sends them, and the register-level steps poke registers directly. A check
passes when every reply matches, "*" matching anything, "$name" standing for the board's own
IDENTIFY figures, {"of": V, "within": T} any number within T of V. Read-only unless ``destructive``:
calibration writes and RESET only then, and the board's calibration is put back afterwards. With
``sensor_model`` (a board running §9.3's conformance sensor model) reading values are checked too:
``expect_model`` overrides the wildcards of a reply, ``model_sample`` every stream sample.
"""

from __future__ import annotations

import json
import random
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import firmware_protocol
from drivers import CompassBoard, CompassError, DeviceError
from drivers.board import BoardInfo, BoardState
from drivers.board import request_work_s as board_request_work_s
from drivers.i2c_link import I2CLink
from drivers.register_transport import RegisterTransport
from drivers.transport import ByteLink, FramedTransport
from firmware_protocol import messages as m
from firmware_protocol.cobs import cobs_encode
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.framing import HEADER, MAX_PAYLOAD, Frame, FrameDecoder, HeaderFlag, encode_frame

TRANSCRIPTS = Path(firmware_protocol.__file__).with_name("vectors") / "transcripts.json"
STEP_DEADLINE_S = 1.0  # a step's reply: §6's 20 ms + work + the host's slack, generously
ATTEMPTS = 3  # a lost frame is resent with the same seq (the board's cache answers, §3.3)
QUIET_S = 0.15  # how long "no reply" is listened for
BUSY_POLL_S = 0.002  # §4.20: a BUSY request is resent unchanged after at least 1 ms ...
BUSY_LIMIT_S = 2.0  # ... for up to 2 s
WILDCARD = "*"
_VAR = re.compile(r"^\$([a-z_0-9]+)([+-]\d+)?$")
FLAG_BITS = {"reset": HeaderFlag.RESET, "streaming": HeaderFlag.STREAMING, "cal_valid": HeaderFlag.CAL_VALID}


WIRE_LOG_LIMIT = 4096  # bytes of a failing step's traffic kept for the report, each way
ANSWER_BOUND_S = 0.020  # §6 R6-answer-time: a board starts answering within 20 ms plus the work
ANSWER_ALLOWANCE_S = 0.020  # §6: the host's allowance for what lies between board and measurement (default)
LINE_BITS_PER_S = 115200 / 10  # §6's default line, 8N1: the line time of both frames is not the board's
TIMED_TRIES = 5  # §6: a timed step over its bound is sent up to four times more; the fastest answer counts
TIMED_GAP_S = 0.25  # ... each at least this long after the last (a host's scheduling hiccup passes meanwhile)


@dataclass(frozen=True)
class AnswerTiming:
    """How the checker judges PROTOCOL.md §6's answer time (R6-answer-time) on the host's clock.

    ``time_scale``: how many times slower than wall time the board's clock runs (1 for a real board; an
    emulator on a loaded host runs slower); ``allowance_s``: what the path between board and host adds
    (a USB serial adapter's latency timer, the host's scheduler).
    """

    time_scale: float = 1.0
    allowance_s: float = ANSWER_ALLOWANCE_S

    def limit_s(self, work_s: float) -> float:
        """The longest answer time that passes: (20 ms + work) x time scale + allowance."""
        return (ANSWER_BOUND_S + work_s) * self.time_scale + self.allowance_s


@dataclass(frozen=True)
class CheckResult:
    """One transcript's outcome: the PROTOCOL.md rule ids it exercises, and on a FAIL the failing step's bytes."""

    check: str
    section: str
    result: str  # PASS, FAIL or SKIPPED
    seen: str
    rules: tuple[str, ...] = ()
    sent_hex: str = ""  # a FAIL: what went to the board in the failing step (serial: frames; I2C: the request)
    received_hex: str = ""  # ... and what came back
    figures: tuple[tuple[str, float | str], ...] = ()  # measured figures (a timed check: the answer time, its bound)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"check": self.check, "section": self.section, "rules": list(self.rules),
                               "result": self.result, "seen": self.seen}
        if self.figures:
            out["figures"] = dict(self.figures)
        if self.result == "FAIL":
            out.update(sent_hex=self.sent_hex, received_hex=self.received_hex)
        return out


@dataclass
class WireLog:
    """The bytes of the step being run, each way (capped), for a failure's report."""

    sent: bytearray = field(default_factory=bytearray)
    received: bytearray = field(default_factory=bytearray)

    def out(self, data: bytes) -> None:
        self.sent += data[: max(0, WIRE_LOG_LIMIT - len(self.sent))]

    def back(self, data: bytes) -> None:
        self.received += data[: max(0, WIRE_LOG_LIMIT - len(self.received))]

    def clear(self) -> None:
        self.sent.clear()
        self.received.clear()


class Mismatch(Exception):
    """A reply differs from what the transcript requires."""


def load_transcripts(path: Path = TRANSCRIPTS) -> list[dict[str, Any]]:
    doc = json.loads(path.read_text(encoding="utf-8"))
    if doc.get("format") != 1:
        raise ValueError(f"{path}: transcript format {doc.get('format')!r}, this tool reads 1")
    return list(doc["transcripts"])


# --- values: the board's figures, wildcards, comparison -----------------------------------------

def board_variables(board: CompassBoard, link: str, version: int) -> dict[str, int]:
    """What "$name" stands for on this board (PROTOCOL.md §9.2)."""
    info = board.info
    mask = sum(a.bit for a in info.axes)
    unfitted = next((1 << i for i in range(3) if not mask & (1 << i)), 0)
    features = int(info.accelerometer) | int(info.temperature) << 1 | int(info.calibration_storage) << 2
    half = 1 << (info.dac_bits - 1)
    out = {"max_averaging": info.max_averaging, "max_payload": info.max_payload, "cal_capacity": info.cal_capacity,
           "axes_mask": mask, "unfitted_mask": unfitted, "features": features, "dac_half": half,
           "dac_half_neg": -half, "version": version, "boot_counter": info.boot_counter,
           "highest_version": info.protocol_version if link == "i2c" else version}
    for size in (6, 10, 14, 18, 26):
        out[f"spf_{size}"] = (info.max_payload - m.StreamData.HEAD.size) // size
    frame = 9 + info.max_payload  # §2.4: header, payload, CRC; stuffing adds one byte in 254 (rounded up)
    out["max_block"] = frame + -(-frame // 254)
    out["max_chunk"] = min(512, info.max_payload - 2)
    out["averaging_16"] = min(16, info.max_averaging)  # a READ_RAW with work to time (§6), on any board
    out["work_xy"] = 2 * info.conversion_time_us  # §4.9: one sample of x and y, averaging 1
    out["flip_work_xy"] = 2 * (2 * info.conversion_time_us + info.flip_settle_us)  # ... with FLIP
    return out


def resolve(value: Any, variables: dict[str, int]) -> Any:
    """Replace "$name[+-K]" by the board's figure, recursively; other values stay."""
    if isinstance(value, dict):
        return {k: resolve(v, variables) for k, v in value.items()}
    if isinstance(value, list):
        return [resolve(v, variables) for v in value]
    if isinstance(value, str):
        hex_var = value.endswith("_hex") and value.startswith("$")
        match = _VAR.match(value[:-4] if hex_var else value)
        if match and match.group(1) in variables:
            number = variables[match.group(1)] + int(match.group(2) or 0)
            return f"{number:02x}" if hex_var else number
    return value


def _within(expected: Any, actual: Any) -> bool | None:
    """{"of": V, "within": T} or {"at_least": V} against a number: True or False; None for another form."""
    if not (isinstance(expected, dict) and set(expected) in ({"of", "within"}, {"at_least"})):
        return None
    if isinstance(actual, bool) or not isinstance(actual, (int, float)):
        return False
    if "at_least" in expected:
        return actual >= expected["at_least"]
    return abs(actual - expected["of"]) <= expected["within"]


def compare(expected: Any, actual: Any, where: str = "") -> None:
    """Raise Mismatch naming the first field that differs; "*" matches anything."""
    if isinstance(expected, str) and expected == WILDCARD:
        return
    close = _within(expected, actual)
    if close is not None:
        if close:
            return
        if "at_least" in expected:
            raise Mismatch(f"{where or 'reply'} = {actual!r}, expected at least {expected['at_least']}")
        raise Mismatch(f"{where or 'reply'} = {actual!r}, expected {expected['of']} ± {expected['within']} "
                       f"(the sensor model, §9.3)")
    if isinstance(expected, dict) and isinstance(actual, dict):
        _compare_fields(expected, actual, where)
        return
    if isinstance(expected, list) and isinstance(actual, list):
        _compare_items(expected, actual, where)
        return
    if isinstance(expected, float) or isinstance(actual, float):
        if float(expected) == float(actual):
            return
    elif expected == actual:
        return
    raise Mismatch(f"{where or 'reply'} = {actual!r}, expected {expected!r}")


def _compare_fields(expected: dict[str, Any], actual: dict[str, Any], where: str) -> None:
    if set(expected) != set(actual):
        raise Mismatch(f"{where or 'reply'} has fields {sorted(actual)}, expected {sorted(expected)}")
    for key, value in expected.items():
        compare(value, actual[key], f"{where}.{key}" if where else key)


def _compare_items(expected: list[Any], actual: list[Any], where: str) -> None:
    if len(expected) != len(actual):
        raise Mismatch(f"{where}: {len(actual)} items, expected {len(expected)}")
    for i, (e, a) in enumerate(zip(expected, actual)):
        compare(e, a, f"{where}[{i}]")


def _describe(message: dict[str, Any] | None) -> str:
    if message is None:
        return "no reply"
    if message.get("type") == "ErrorReply":
        try:
            name = m.ErrorCode(message["code"]).name
        except ValueError:
            name = f"code {message['code']}"
        return f"ERROR {name} (detail {message['detail']})"
    return str(message.get("type"))


def request_work_s(send: dict[str, Any], info: BoardInfo) -> float:
    """The work PROTOCOL.md §6 grants a step's request on top of its 20 ms (the driver's own figure of it)."""
    return board_request_work_s(m.message_from_dict(send), info)


def _line_s(n_bytes: int) -> float:
    return n_bytes / LINE_BITS_PER_S


# --- the wire: how a step reaches the board ------------------------------------------------------

@dataclass
class StreamLog:
    """Stream frames received while a transcript's stream runs (with their frame seq on serial)."""

    frames: list[tuple[int, m.StreamData]] = field(default_factory=list)
    running: bool = False


class SerialWire:
    """Raw frames on the board's byte link: this transcript's seq and version, resent on loss."""

    link_name = "serial"

    def __init__(self, board: CompassBoard) -> None:
        self.board = board
        link = board.transport.link
        if isinstance(link, I2CLink):
            raise TypeError("the serial conformance wire needs a serial board")
        self.link: ByteLink = link
        self.clock = board.clock
        transport = board.transport
        if not isinstance(transport, FramedTransport):
            raise TypeError("the serial conformance wire needs a serial board")
        self.version = transport.version
        self.decoder = FrameDecoder()
        self.base = random.randrange(0x10000)
        self.counter = 1000
        self.stream = StreamLog()
        self.log = WireLog()
        self.max_payload = board.info.max_payload
        self.too_long: list[str] = []  # §2.4: frames whose payload exceeds the announced max_payload
        self.answer_s: float | None = None  # the last exchange's answer time (§6), None without a reply
        self._read_at = 0.0

    def _seq(self, step: dict[str, Any]) -> int:
        if "seq" in step:
            return (self.base + int(step["seq"])) & 0xFFFF
        self.counter += 1
        return (self.base + self.counter) & 0xFFFF

    def _frames(self, timeout_s: float) -> list[Frame]:
        """The non-stream frames of one read; every stream frame in it is kept, after a reply too."""
        out = []
        data = self.link.read(timeout_s)
        self._read_at = self.clock.monotonic()
        self.log.back(data)
        for item in self.decoder.feed(data):
            if not isinstance(item, Frame):
                continue
            if len(item.payload) > self.max_payload:
                self.too_long.append(f"a frame of type 0x{item.msg_type:02X} with a {len(item.payload)}-byte payload; "
                                     f"the board announced max_payload {self.max_payload} (§2.4)")
            if item.msg_type == m.MessageType.STREAM_DATA:
                self._keep(item)
                continue
            out.append(item)
        return out

    def _keep(self, frame: Frame) -> None:
        try:
            data = m.decode_message(frame)
        except m.MessageError:
            return
        if isinstance(data, m.StreamData):
            self.stream.frames.append((frame.seq, data))

    def exchange(self, msg_type: int, payload: bytes, step: dict[str, Any]) -> tuple[dict | None, int, int]:
        """Send one request; (reply as a dict or None, header flags, header version)."""
        seq = self._seq(step)
        version = int(step.get("version", self.version))
        wire = _frame_bytes(msg_type, seq, payload, version)
        busy_until = self.clock.monotonic() + BUSY_LIMIT_S
        self.answer_s = None
        first_sent: float | None = None
        attempt = 0
        while attempt < ATTEMPTS:
            attempt += 1
            frame = self._attempt(wire, seq, msg_type)
            if first_sent is None:
                first_sent = self._sent_at
            if frame is not None and self.answer_s is None:  # §6: from the first send, less both frames' line time
                self.answer_s = max(0.0, self._read_at - first_sent - _line_s(len(wire) + _wire_size(frame)))
            if frame is None:
                continue
            reply = m.message_to_dict(m.decode_message(frame))
            if reply.get("code") == m.ErrorCode.BUSY and reply["type"] == "ErrorReply" and \
                    self.clock.monotonic() < busy_until:
                self.clock.sleep(BUSY_POLL_S)  # §4.20: not executed, not cached; the same request again
                attempt = 0
                continue
            return reply, frame.flags, frame.version
        return None, 0, 0

    def _attempt(self, wire: bytes, seq: int, msg_type: int) -> Frame | None:
        wanted = {msg_type | m.RESPONSE_BIT, int(m.MessageType.ERROR)}
        self.log.out(wire)
        self.link.write(wire)
        self._sent_at = self.clock.monotonic()
        deadline = self._sent_at + STEP_DEADLINE_S
        while self.clock.monotonic() < deadline:
            for frame in self._frames(min(0.05, max(deadline - self.clock.monotonic(), 0.0))):
                if frame.seq == seq and frame.msg_type in wanted:
                    return frame
        return None

    def silent(self, wire: bytes) -> str | None:
        """Send bytes that must not be answered; what came back instead, or None."""
        self.log.out(wire)
        self.link.write(wire)
        deadline = self.clock.monotonic() + QUIET_S
        while self.clock.monotonic() < deadline:
            for frame in self._frames(0.02):
                return f"a frame of type 0x{frame.msg_type:02X} came back"
        return None

    def wait(self, seconds: float) -> None:
        deadline = self.clock.monotonic() + seconds
        while self.clock.monotonic() < deadline:
            self._frames(min(0.02, max(deadline - self.clock.monotonic(), 0.0)))

    def drain(self, samples: int) -> None:
        """After STREAM_STOP: read on until every sample the reply counts has come (§4.10)."""
        deadline = self.clock.monotonic() + 2.0
        while self.clock.monotonic() < deadline and sum(d.sample_count for _, d in self.stream.frames) < samples:
            self._frames(0.02)
        self.wait(0.05)


def _wire_size(frame: Frame) -> int:
    """The bytes a frame took on the line (stuffed, with its delimiter)."""
    return len(encode_frame(frame))


def _frame_bytes(msg_type: int, seq: int, payload: bytes, version: int) -> bytes:
    """A request frame; one longer than any frame may be (§2.4: a long request) is built by hand, as no host does."""
    if len(payload) <= MAX_PAYLOAD:
        return encode_frame(Frame(msg_type=msg_type, seq=seq, payload=payload, version=version))
    raw = HEADER.pack(version, msg_type, 0, seq, len(payload) & 0xFFFF) + payload
    return cobs_encode(raw + struct.pack("<H", crc16_ccitt_false(raw))) + b"\x00"


class I2CWire:
    """The register map through the host's RegisterTransport, and raw register access."""

    link_name = "i2c"

    def __init__(self, board: CompassBoard) -> None:
        self.board = board
        transport = board.transport
        if not isinstance(transport, RegisterTransport):
            raise TypeError("the I2C conformance wire needs an I2C board")
        self.transport = transport
        link = board.transport.link
        if not isinstance(link, I2CLink):
            raise TypeError("the I2C conformance wire needs an I2C board")
        self.link: I2CLink = link
        self.clock = board.clock
        self.version = board.info.protocol_version
        self.stream = StreamLog()
        self.log = WireLog()
        self.too_long: list[str] = []  # frames are a serial matter (§2.4); the FIFO's records are register-sized

    def exchange(self, message: m.Message) -> tuple[dict | None, int, int]:
        """The request through the register map; the log holds its payload and the reply's (register traffic
        itself is the transport's)."""
        self.log.out(bytes([int(message.TYPE)]) + message.pack())
        try:
            reply = self.transport.request(message, idempotent=True, work_s=0.1).message
            if isinstance(reply, m.ErrorReply) and reply.code == 0:  # the transport saw STATUS.RESET: once more
                reply = self.transport.request(message, idempotent=True, work_s=0.1).message
        except DeviceError as exc:
            reply = m.ErrorReply(int(message.TYPE), exc.code, exc.detail)
        except CompassError as exc:
            raise Mismatch(f"{type(exc).__name__}: {exc}") from None
        self.log.back(bytes([int(reply.TYPE)]) + reply.pack())
        return m.message_to_dict(reply), self.transport.last_flags, self.version

    def wait(self, seconds: float) -> None:
        deadline = self.clock.monotonic() + seconds
        while self.clock.monotonic() < deadline:
            self.collect()
            self.clock.sleep(min(0.01, max(deadline - self.clock.monotonic(), 0.0)))

    def collect(self) -> None:
        if self.stream.running or self.transport.stream_running:
            for frame in self.transport.stream_frames(0.0):
                self.stream.frames.append((len(self.stream.frames), frame))

    def drain(self, samples: int) -> None:
        deadline = self.clock.monotonic() + 2.0
        while self.clock.monotonic() < deadline and sum(d.sample_count for _, d in self.stream.frames) < samples:
            before = len(self.stream.frames)
            for frame in self.transport.stream_frames(0.02):
                self.stream.frames.append((len(self.stream.frames), frame))
            if len(self.stream.frames) == before:
                break


# --- one transcript ------------------------------------------------------------------------------

def _needs_met(needs: list[str], board: CompassBoard, sensor_model: bool = False) -> str | None:
    """None when the board has what the transcript needs, else why not."""
    info = board.info
    mask = sum(a.bit for a in info.axes)
    if "sensor_model" in needs and not sensor_model:
        return "needs a board running the conformance sensor model (§9.3): --sensor-model"
    have = {
        "sensor_model": sensor_model,
        "temperature_sensor": info.temperature, "no_temperature_sensor": not info.temperature,
        "accelerometer": info.accelerometer, "no_accelerometer": not info.accelerometer,
        "calibration_storage": info.calibration_storage, "no_calibration_storage": not info.calibration_storage,
        "unfitted_axis": mask != 7, "no_z_axis": not mask & 4, "averaging_limit": info.max_averaging <= 1024,
    }
    for need in needs:
        if not have.get(need, False):
            return f"needs {need.replace('_', ' ')}"
    return None


class Replay:
    """Runs transcripts on one board over one wire."""

    def __init__(self, board: CompassBoard, wire: SerialWire | I2CWire, *, sensor_model: bool = False,
                 timing: AnswerTiming = AnswerTiming()) -> None:
        self.board = board
        self.wire = wire
        self.sensor_model = sensor_model  # the board runs §9.3's model: reading values are checked too
        self.timing = timing
        self.timings: list[tuple[str, float, float]] = []  # a transcript's timed steps: (request, answer s, bound s)
        self.link = wire.link_name
        self.variables = board_variables(board, self.link, wire.version)
        self.version_range: int | None = None
        self.last_stop_sent = 0
        self.last_stop_dropped = 0

    # steps ---------------------------------------------------------------------------------------
    def _message_step(self, step: dict[str, Any]) -> str:
        send = resolve(step["send"], self.variables)
        expect = resolve(step.get("expect"), self.variables)
        if self.link == "i2c" and isinstance(expect, dict) and "expect_i2c" in step:
            expect = {**expect, **resolve(step["expect_i2c"], self.variables)}
        if self.sensor_model and isinstance(expect, dict) and "expect_model" in step:
            expect = {**expect, **resolve(step["expect_model"], self.variables)}
        reply, flags, version = self._send(send, {**step, **resolve(
            {k: step[k] for k in ("version", "seq") if k in step}, self.variables)})
        self._check_version_range(expect, reply, version)
        if "expect_any" in step:
            return self._any_of(resolve(step["expect_any"], self.variables), reply)
        if expect is None:
            if reply is not None:
                raise Mismatch(f"expected no reply, got {_describe(reply)}")
            return "no reply"
        if reply is None:
            raise Mismatch(f"{send.get('type', send.get('msg_type'))}: no reply within {STEP_DEADLINE_S} s "
                           f"({ATTEMPTS} attempts)")
        try:
            compare(expect, reply)
        except Mismatch as exc:
            raise Mismatch(f"{send.get('type', 'request')}: {_describe(reply)}: {exc}") from None
        wanted_flags = step.get("flags_i2c", step.get("flags", {})) if self.link == "i2c" else step.get("flags", {})
        self._check_flags(wanted_flags, flags)
        if "reply_version" in step and self.link == "serial":
            want = resolve(step["reply_version"], self.variables)
            if version != want:
                raise Mismatch(f"reply written in version {version}, expected {want}")
        self._track_stream(send, reply)
        if step.get("timed"):
            return self._judge_answer_time(send, step)
        return _describe(reply)

    def _judge_answer_time(self, send: dict[str, Any], step: dict[str, Any]) -> str:
        """§6 R6-answer-time on a timed step: a step over its bound is sent again (each time a new seq, TIMED_GAP_S
        after the last), up to TIMED_TRIES in all, and the fastest answer counts."""
        if not isinstance(self.wire, SerialWire):
            raise Mismatch("a timed step runs on serial only (§6, R6-answer-measure)")
        name = str(send.get("type"))
        work_s = request_work_s(send, self.board.info)
        bound_s = self.timing.limit_s(work_s)
        answers = [] if self.wire.answer_s is None else [self.wire.answer_s]
        again = {k: v for k, v in step.items() if k != "seq"}
        tries = 1
        while tries < TIMED_TRIES and (not answers or min(answers) > bound_s):
            self.wire.wait(TIMED_GAP_S)
            self._send(send, again)
            tries += 1
            if self.wire.answer_s is not None:
                answers.append(self.wire.answer_s)
        if not answers:
            raise Mismatch(f"{name}: no reply to time")
        best = min(answers)
        self.timings.append((name, best, bound_s))
        said = (f"{name} answered in {best * 1e3:.1f} ms (fastest of {tries}); §6 allows "
                f"{bound_s * 1e3:.1f} ms: (20 ms + {work_s * 1e3:.1f} ms of work) x time scale "
                f"{self.timing.time_scale:g} + allowance {self.timing.allowance_s * 1e3:g} ms")
        if best > bound_s:
            raise Mismatch(said)
        return said

    def timing_figures(self) -> tuple[tuple[str, float | str], ...]:
        """The timed step closest to its bound: its request, answer time and bound (ms); () when none was timed."""
        if not self.timings:
            return ()
        name, answer_s, bound_s = max(self.timings, key=lambda t: t[1] / t[2])
        return (("request", name), ("answer_ms", round(answer_s * 1e3, 3)), ("bound_ms", round(bound_s * 1e3, 3)),
                ("timed_steps", len(self.timings)), ("time_scale", self.timing.time_scale),
                ("allowance_ms", round(self.timing.allowance_s * 1e3, 3)))

    @staticmethod
    def _any_of(allowed: list[Any], reply: dict | None) -> str:
        """§9.2 ``expect_any``: where PROTOCOL.md allows either, any one of the replies (``None``: no reply)."""
        for expect in allowed:
            if expect is None and reply is None:
                return "no reply (allowed)"
            if expect is not None and reply is not None:
                try:
                    compare(expect, reply)
                    return f"{_describe(reply)} (allowed)"
                except Mismatch:
                    continue
        wanted = " or ".join(_describe(e) for e in allowed)
        raise Mismatch(f"{_describe(reply)}; allowed: {wanted}")

    def _send(self, send: dict[str, Any], step: dict[str, Any]) -> tuple[dict | None, int, int]:
        if isinstance(self.wire, SerialWire):
            if "msg_type" in send:
                msg_type = int(send["msg_type"])
            else:
                msg_type = int(m.MESSAGE_CLASSES[send["type"]].TYPE)
            payload = bytes.fromhex(step["payload"]) if "payload" in step else m.message_from_dict(send).pack()
            if "payload_size" in step:  # a payload of a length the board announced (zeros after the given bytes)
                size = int(resolve(step["payload_size"], self.variables))
                payload = payload + bytes(max(0, size - len(payload)))
            return self.wire.exchange(msg_type, payload, step)
        return self.wire.exchange(m.message_from_dict(send))

    def _check_version_range(self, expect: Any, reply: dict | None, version: int) -> None:
        """"$version_range": the board's (min | max << 8), the same every time, holding the version spoken."""
        if not isinstance(expect, dict) or expect.get("detail") != "$version_range" or reply is None:
            return
        detail = int(reply.get("detail", 0))
        low, high = detail & 0xFF, detail >> 8
        if self.version_range is None:
            if not low <= self.variables["version"] <= high or version != high:
                raise Mismatch(f"UNSUPPORTED_VERSION says {low}..{high} (header version {version}), yet the board "
                               f"speaks version {self.variables['version']}")
            self.version_range = detail
        expect["detail"] = self.version_range
        self.variables["highest_version"] = high
        self.variables["lowest_version"] = low

    def _check_flags(self, wanted: dict[str, int], flags: int) -> None:
        for name, value in wanted.items():
            if value == WILDCARD:
                continue
            have = int(bool(flags & FLAG_BITS[name]))
            if have != value:
                raise Mismatch(f"flag {name.upper()} is {have}, expected {value}")

    def _track_stream(self, send: dict[str, Any], reply: dict[str, Any]) -> None:
        if send.get("type") == "StreamStart" and reply.get("type") == "StreamStartReply":
            self.wire.stream = StreamLog(running=True)
        elif send.get("type") == "StreamStop" and reply.get("type") == "StreamStopReply":
            if self.wire.stream.running:
                self.last_stop_sent = int(reply["samples_sent"])
                self.last_stop_dropped = int(reply["samples_dropped"])
                self.wire.drain(self.last_stop_sent)
            self.wire.stream.running = False

    def _stream_check(self, spec: dict[str, Any]) -> str:
        frames = self.wire.stream.frames
        total = sum(d.sample_count for _, d in frames)
        if total != self.last_stop_sent:
            raise Mismatch(f"{total} samples in {len(frames)} frames, the STREAM_STOP reply counts "
                           f"{self.last_stop_sent} sent")
        if total < spec.get("min_samples", 1):
            raise Mismatch(f"only {total} samples arrived")
        expected_counter = missing = 0
        for i, (seq, data) in enumerate(frames):
            if data.first_counter != expected_counter:
                missing += data.first_counter - expected_counter
                # a gap only of samples the board counted dropped by the time it stopped (a frame's own
                # dropped_total may lag: over I2C it is read from FIFO_STATUS before the samples)
                if not (spec.get("drops_allowed") and expected_counter < data.first_counter and
                        missing <= self.last_stop_dropped):
                    raise Mismatch(f"frame {i} starts at sample {data.first_counter}, expected {expected_counter} "
                                   f"({missing} missing, the STREAM_STOP reply counts {self.last_stop_dropped} "
                                   f"dropped)")
            expected_counter = data.first_counter
            if self.link == "serial" and seq != i:
                raise Mismatch(f"frame {i} has seq {seq}: frame seq counts from 0 (§4.9)")
            if data.axes_mask != spec["axes_mask"] or data.stream_flags != spec["stream_flags"]:
                raise Mismatch(f"frame {i}: axes 0x{data.axes_mask:X} flags 0x{data.stream_flags:X}")
            if len(data.data) != data.sample_count * spec["sample_size"] or \
                    (data.dropped_total and not spec.get("drops_allowed")):
                raise Mismatch(f"frame {i}: {len(data.data)} bytes for {data.sample_count} samples, "
                               f"dropped {data.dropped_total}")
            if "temperature" in spec:
                _check_temperature(i, data, spec["sample_size"], int(spec["temperature"]))
            expected_counter += data.sample_count
        if self.sensor_model and "model_sample" in spec:
            _check_model_samples(frames, spec)
            return f"{total} samples in {len(frames)} frames, counters and seq consecutive from 0, values as §9.3"
        return f"{total} samples in {len(frames)} frames, counters and seq consecutive from 0"

    def _register_step(self, step: dict[str, Any]) -> str:
        from drivers.i2c_link import I2CNackError
        link = self.wire.link
        if not isinstance(link, I2CLink):
            raise Mismatch("a register step runs on an I2C board only")
        if "reg_read" in step:
            reg = int(step["reg_read"])
            want = resolve(step["expect_data"], self.variables)
            size = _register_size(reg)
            try:
                got = link.read(reg, size if size else 1).hex()
            except (I2CNackError, KeyError, ValueError):
                got = None
            if got != want:
                raise Mismatch(f"register 0x{reg:02X} reads {got or 'NACK'}, expected {want or 'NACK'}")
            return f"0x{reg:02X}: {got or 'NACK'}"
        reg = int(step["reg_write"])
        try:
            link.write(reg, bytes.fromhex(step["data"]), retry=False)
            acked = True
        except I2CNackError:
            acked = False
        if acked != step["expect_ack"]:
            raise Mismatch(f"write of 0x{reg:02X} {'ACKed' if acked else 'NACKed'}")
        return f"0x{reg:02X} {'ACK' if acked else 'NACK'}"

    def _status_step(self, wanted: dict[str, int]) -> str:
        from firmware_protocol.registers import Reg, Status
        status = self.wire.link.read(Reg.STATUS)[0]
        bits = {"streaming": Status.STREAMING, "error": Status.ERROR, "reset": Status.RESET, "busy": Status.BUSY}
        for name, value in wanted.items():
            if int(bool(status & bits[name])) != value:
                raise Mismatch(f"STATUS 0x{status:02X}: {name.upper()} is not {value}")
        return f"STATUS 0x{status:02X}"

    def _wait_boot(self) -> str:
        deadline = self.board.clock.monotonic() + max(self.board.reset_wait_s, 2.0)
        while self.board.clock.monotonic() < deadline:
            try:
                reply, _, _ = self._send({"type": "GetState"}, {})
            except Mismatch:
                reply = None
            if reply is not None:
                return "the board answers again"
        raise Mismatch("the board did not answer within the boot time after RESET")

    def run_step(self, step: dict[str, Any]) -> str:
        if self.link not in step.get("links", [self.link]):
            return "not on this link"
        if "wait_ms" in step:
            self.wire.wait(step["wait_ms"] / 1000.0)
            return f"waited {step['wait_ms']} ms"
        if "stream_check" in step:
            return self._stream_check(step["stream_check"])
        if "wait_boot" in step:
            return self._wait_boot()
        if "raw" in step:
            assert isinstance(self.wire, SerialWire)
            prefix = int(resolve(step.get("prefix", 0), self.variables))
            got = self.wire.silent(b"\xff" * prefix + bytes.fromhex(step["raw"]))
            if got:
                raise Mismatch(f"a damaged frame was answered: {got}")
            return "not answered"
        if "reg_read" in step or "reg_write" in step:
            return self._register_step(step)
        if "status" in step:
            return self._status_step(step["status"])
        return self._message_step(step)

    def prologue(self) -> None:
        """The state every transcript starts from: no stream, DAC codes 0, polarity SET."""
        self._send({"type": "StreamStop"}, {})
        self.wire.stream = StreamLog()
        self.wire.wait(0.05)
        for axis in self.board.info.axes:
            self._send({"type": "SetCompensation", "axis": axis.value, "dac_code": 0}, {})
        self._send({"type": "Flip", "polarity": 1}, {})

    def run(self, transcript: dict[str, Any]) -> CheckResult:
        name, section, rules = transcript["name"], "§" + transcript["section"], tuple(transcript.get("rules", ()))
        self.prologue()
        self.timings = []
        seen = ""
        for i, step in enumerate(transcript["steps"], 1):
            self.wire.log.clear()
            self.wire.too_long.clear()
            try:
                seen = self.run_step(step)
                if self.wire.too_long:
                    raise Mismatch(self.wire.too_long[0])
            except Mismatch as exc:
                return CheckResult(name, section, "FAIL", f"step {i}: {exc}", rules, self.wire.log.sent.hex(),
                                   self.wire.log.received.hex(), self.timing_figures())
        steps = f"{len(transcript['steps'])} steps"
        if self.timings:
            figures = dict(self.timing_figures())
            return CheckResult(name, section, "PASS", f"{steps}; {len(self.timings)} answers timed, the closest to "
                               f"its bound {figures['request']} {figures['answer_ms']:.1f} ms of "
                               f"{figures['bound_ms']:.1f} ms", rules, figures=self.timing_figures())
        return CheckResult(name, section, "PASS", f"{steps}; last: {seen}", rules)


def _check_model_samples(frames: list[tuple[int, m.StreamData]], spec: dict[str, Any]) -> None:
    """Every sample's level sums and temperature (§4.9's layout) against the model's values."""
    size = spec["sample_size"]
    layout = struct.Struct("<" + "i" * ((size - 2) // 4) + "h")
    wanted = spec["model_sample"]
    for i, (_, data) in enumerate(frames):
        for k in range(data.sample_count):
            values = list(layout.unpack_from(data.data, k * size))
            try:
                compare(wanted, values, "sample")
            except Mismatch as exc:
                raise Mismatch(f"frame {i}, sample {data.first_counter + k}: {exc}") from None


def _check_temperature(i: int, data: m.StreamData, size: int, wanted: int) -> None:
    """Every sample's i16 temperature, the last two bytes of each sample (§4.9)."""
    for k in range(data.sample_count):
        (temperature,) = struct.unpack_from("<h", data.data, k * size + size - 2)
        if temperature != wanted:
            raise Mismatch(f"frame {i}, sample {data.first_counter + k}: temperature {temperature}, expected "
                           f"{wanted} (§4.9)")


def _register_size(reg: int) -> int:
    from firmware_protocol import registers as r
    try:
        return r.REGISTER_SIZES[r.Reg(reg)]
    except ValueError:
        return 0


def starting_state(board: CompassBoard) -> None:
    """PROTOCOL.md §9.2's starting state without RESET: no stream, DAC 0 on every fitted axis, polarity SET.

    However the board was left (a feedback loop's currents after ``heading``, a stream whose host
    was interrupted or killed, a station run), this puts it where the board suite and the
    transcripts start, and checks that GET_STATE agrees.

    Raises:
        CompassError: the board refused or did not answer; or it reports another state afterwards.
    """
    if _at_start(board.get_state()):
        return  # one request when nothing needs doing (the suite calls this around every test)
    board.stop_stream()
    board.stream_frames(0.0)
    board.transport.discard_stream()  # every transport has it (drivers.transport.Transport)
    for axis in board.info.axes:
        board.set_compensation(axis, 0)
    board.flip(m.Polarity.SET)
    state = board.get_state()
    if not _at_start(state):
        raise CompassError(f"the board does not reach the starting state (PROTOCOL.md 9.2): GET_STATE reports "
                           f"polarity {state.polarity.name}, DAC codes {state.dac_codes}, "
                           f"streaming {state.streaming}; expected SET, all 0, no stream")


def _at_start(state: BoardState) -> bool:
    return not state.streaming and state.polarity == m.Polarity.SET and not any(state.dac_codes)


def wire_for(board: CompassBoard) -> SerialWire | I2CWire:
    from drivers.register_transport import RegisterTransport
    return I2CWire(board) if isinstance(board.transport, RegisterTransport) else SerialWire(board)


def run_conformance(board: CompassBoard, *, destructive: bool = False, transcripts: list[dict] | None = None,
                    progress: Callable[[CheckResult], None] | None = None,
                    sensor_model: bool = False, timing: AnswerTiming = AnswerTiming()) -> list[CheckResult]:
    """Every transcript for this board's link: PASS, FAIL or SKIPPED (with why), in order.

    ``sensor_model``: the board runs PROTOCOL.md §9.3's conformance sensor model (the simulator's
    ``profile=conformance``, the C firmware's host builds), so reading values are checked as well.
    ``timing``: how the answer time of the timed steps is judged (§6; an emulator's slower clock).
    """
    wire = wire_for(board)
    replay = Replay(board, wire, sensor_model=sensor_model, timing=timing)
    saved = _save_calibration(board) if destructive else None
    results: list[CheckResult] = []
    try:
        for transcript in transcripts if transcripts is not None else load_transcripts():
            result = _one(replay, transcript, destructive)
            results.append(result)
            if progress:
                progress(result)
    finally:
        _leave_clean(board, replay, saved)
    return results


def _one(replay: Replay, transcript: dict[str, Any], destructive: bool) -> CheckResult:
    name, section, rules = transcript["name"], "§" + transcript["section"], tuple(transcript.get("rules", ()))
    if replay.link not in transcript["links"]:
        return CheckResult(name, section, "SKIPPED", f"{' and '.join(transcript['links'])} only", rules)
    if transcript.get("destructive") and not destructive:
        return CheckResult(name, section, "SKIPPED", "changes the board (calibration or reset): --destructive", rules)
    why = _needs_met(transcript.get("needs", []), replay.board, replay.sensor_model)
    if why:
        return CheckResult(name, section, "SKIPPED", why, rules)
    try:
        return replay.run(transcript)
    except (Mismatch, CompassError, m.MessageError) as exc:
        return CheckResult(name, section, "FAIL", f"{type(exc).__name__}: {exc}", rules,
                           replay.wire.log.sent.hex(), replay.wire.log.received.hex())


def _save_calibration(board: CompassBoard) -> tuple[int, bytes] | None:
    if not board.info.calibration_storage:
        return None
    return board.cal_read()


def _leave_clean(board: CompassBoard, replay: Replay, saved: tuple[int, bytes] | None) -> None:
    """No stream, DAC 0, the calibration the board had (after a destructive run)."""
    try:
        replay.prologue()
        board.identify()
        if saved is not None:
            board.cal_write(saved[1], saved[0])
    except CompassError:
        pass


def table(results: list[CheckResult]) -> str:
    width = max([len(r.check) for r in results] + [5])
    lines = [f"{'check':{width}s}  {'section':14s}  {'result':7s}  seen"]
    lines += [f"{r.check:{width}s}  {r.section:14s}  {r.result:7s}  {r.seen}" for r in results]
    passed = sum(r.result == "PASS" for r in results)
    failed = sum(r.result == "FAIL" for r in results)
    skipped = sum(r.result == "SKIPPED" for r in results)
    lines.append(f"{passed} passed, {failed} failed, {skipped} skipped")
    return "\n".join(lines)
