"""The simulated board's firmware: the serial protocol served over the forward physics.

`SimulatedBoard` is fed the bytes the host sends and queues the bytes it answers, each
with the time at which a real board would have it on the line (conversion, settle and
flip times). Transports (the in-process pyserial handler, the pty and TCP servers)
move those bytes; nothing here does I/O except the optional NVM file.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from firmware_protocol import messages as m
from firmware_protocol import storage
from firmware_protocol.clock import Clock, SystemClock
from firmware_protocol.framing import MAX_PAYLOAD, Frame, FrameDecoder, HeaderFlag

from .cal_store import CalibrationStore
from .config_types import MockConfig
from .errors import BoardError
from .faults import FaultPlan
from .line import SerialLine
from .nvm import Nvm, PowerCut
from .physics import Environment, HeadingTimeline, SensorModel, TrueParameters, draw_parameters
from .stream_engine import Stream, StreamEngine, sample_struct

FIRMWARE_VERSION = (0, 1, 0)
COMMAND_LATENCY_S = 50e-6  # parse, dispatch and answer
LATE_ANSWER_S = 0.050  # mutant answer_late: a reply held back this long (PROTOCOL.md §6 allows 20 ms + the work)
BOOT_COUNTER_OFFSET = storage.STORAGE_SIZE
NVM_SIZE = storage.STORAGE_SIZE + 64


_STORAGE_REQUESTS = frozenset({m.MessageType.CAL_INFO, m.MessageType.CAL_READ, m.MessageType.CAL_WRITE_BEGIN,
                               m.MessageType.CAL_WRITE_DATA, m.MessageType.CAL_WRITE_COMMIT, m.MessageType.CAL_ERASE})


def max_averaging(adc_bits: int, advertised: int = 0) -> int:
    """Largest count whose sum of full-scale codes still fits an int32 (PROTOCOL.md §4.5), or less if advertised."""
    limit = min(0xFFFF, 1 << (32 - adc_bits))
    return min(limit, advertised) if advertised else limit


TEMPERATURE_ABSENT_CDEG = -32768  # a stream sample's temperature on a board without a sensor (PROTOCOL.md §4.9)


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


class SimulatedBoard:
    def __init__(self, config: MockConfig, clock: Clock | None = None) -> None:
        self.config = config
        self.clock: Clock = clock or SystemClock()
        self.params: TrueParameters = draw_parameters(config)
        self.env = Environment.from_config(config)
        self.env.clock = self.clock
        self.nvm = Nvm(NVM_SIZE, config["nvm_file"] or None)
        self._noise_seed = config["seed"]
        self._boot_time = self.clock.monotonic()
        self.boot_counter = 0
        self._busy_until = self._boot_time
        self.tx_buffer_bytes: int = config["tx_buffer_bytes"]
        self.line = SerialLine(line_baud=config["line_baud"], start_s=self._boot_time,
                               reply_overtakes_stream=config["reply_overtakes_stream"])
        self.stream_sink: Callable[[int, bytes], bool] | None = None  # I2C: the FIFO takes samples
        # the serial front end's unplug plan (unplug_after, replug_after), and the turntable's motion total for
        # the control endpoint's stats; set by mocks.protocol_mock and mocks.server
        self.unplug_plan: tuple[float, float] | None = None
        self.turntable_motion_s: Callable[[], float] = lambda: 0.0
        self.grbl: Any = None  # the simulated GRBL turning this board (mock --pty --grbl), for control commands
        self.powered = True
        self.hung = False  # the firmware stopped (hang_after): powered, silent, until power-cycled
        self.faults = FaultPlan(config)  # lost and damaged bytes, stalls, brown-outs: a random stream of their own
        self.commands = 0
        self.work_s_total = 0.0  # time the board spent working: the physics' share of a host's run
        self.max_payload = int(config.get("max_payload", MAX_PAYLOAD))
        self.streams = StreamEngine(self, self.clock)
        self.cal_store = CalibrationStore(self.nvm, max_payload=self.max_payload,
                                          power_cut_at_byte=config["power_cut_at_byte"],
                                          capacity=int(config.get("cal_capacity", storage.RECORD_CAPACITY)))
        self.versions = (1, 2) if self.max_payload >= MAX_PAYLOAD else (2,)  # v1 requires 1024 (§2.4)
        self.mutant = str(config.get("mutant", ""))  # a planted bug (mocks/mutants.py); empty: none
        self.cal_store.mutant = self.mutant
        self._block_bytes = 0  # mutant block_tail_taken: bytes since the last delimiter
        self.has_temperature = bool(config.get("temperature_sensor", True))
        self.has_storage = bool(config.get("calibration_storage", True))
        self.max_averaging = max_averaging(self.params.adc_bits, int(config.get("max_averaging", 0)))
        self.boot_s = float(config.get("boot_ms", 0.0)) / 1000.0
        self._request_version = max(self.versions)  # the version being answered; I2C: the highest
        # the dispatcher: every request type and its handler, checked complete at construction
        self._handlers: dict[m.MessageType, Callable[[Any], tuple[m.Message, float]]] = {
            m.MessageType.PING: self._on_ping,
            m.MessageType.IDENTIFY: self._on_identify,
            m.MessageType.FLIP: self._on_flip,
            m.MessageType.SET_COMPENSATION: self._on_set_compensation,
            m.MessageType.READ_RAW: self._on_read_raw,
            m.MessageType.READ_TEMPERATURE: self._on_read_temperature,
            m.MessageType.READ_ACCEL: self._on_read_accel,
            m.MessageType.RUN_SEQUENCE: self._on_run_sequence,
            m.MessageType.STREAM_START: self._on_stream_start,
            m.MessageType.STREAM_STOP: self._on_stream_stop,
            m.MessageType.CAL_INFO: self._on_cal_info,
            m.MessageType.CAL_READ: self._on_cal_read,
            m.MessageType.CAL_WRITE_BEGIN: self._on_cal_write_begin,
            m.MessageType.CAL_WRITE_DATA: self._on_cal_write_data,
            m.MessageType.CAL_WRITE_COMMIT: self._on_cal_write_commit,
            m.MessageType.CAL_ERASE: self._on_cal_erase,
            m.MessageType.RESET: self._on_reset,
            m.MessageType.GET_STATE: self._on_get_state,
        }
        self._power_up()

    # --- life cycle -----------------------------------------------------------------------
    def _power_up(self) -> None:
        self.cal_store.power_up()
        (stored,) = struct.unpack("<I", self.nvm.read(BOOT_COUNTER_OFFSET, 4))
        self.boot_counter = 1 if stored == 0xFFFFFFFF else stored + 1
        self.nvm.write(BOOT_COUNTER_OFFSET, struct.pack("<I", self.boot_counter))
        rng = np.random.default_rng([self._noise_seed, 1, self.boot_counter])
        self.sensor = SensorModel(self.params, self.env, rng)
        self.sensor.upset_at = int(self.config.get("upset_flip_after", 0)) if self.boot_counter_at_start() else 0
        self.polarity = m.Polarity.SET
        self.sensor.flip(+1)
        self.reset_flag = self.mutant != "reset_flag_not_set"
        self.decoder = FrameDecoder()
        self.streams.current = None
        self._last_request: tuple[int, int, int, bytes] | None = None  # version, type, seq, payload
        self._last_reply: bytes = b""
        self._reset_pending = False
        self._deaf_until = self.clock.monotonic() + self.boot_s  # booting: bytes sent now are lost

    # --- transport side -------------------------------------------------------------------
    def boot_counter_at_start(self) -> bool:
        """True on the first power-up of this simulation (faults that happen once do not recur)."""
        if not hasattr(self, "_first_boot"):
            self._first_boot = self.boot_counter
        return self.boot_counter == self._first_boot

    @property
    def bytes_damaged(self) -> int:
        """Bytes the line's faults lost or corrupted so far."""
        return self.faults.bytes_damaged

    def power_cycle(self) -> None:
        """Switch the board off and on: volatile state is gone, the NVM keeps what was programmed."""
        self.powered = True
        self.hung = False
        self.line.clear()
        self._power_up()

    def power_off(self) -> None:
        """Cut the supply (a power switch): the board hears and says nothing until :meth:`power_on`."""
        self.powered = False
        self.streams.current = None
        self.line.clear()

    def power_on(self) -> None:
        """Restore the supply: an unpowered board boots (boot counter + 1); a powered one is left as it is,
        hung or not (only a cycle through off clears a hang)."""
        if not self.powered:
            self.power_cycle()

    def receive(self, data: bytes) -> None:
        """Bytes from the host; answers are queued for :meth:`read_output`."""
        if not self.powered:
            return  # a board without power hears nothing
        if self.boot_s and self.clock.monotonic() < self._deaf_until:
            return  # still booting: deaf
        data = self.faults.damage(data)
        if self.mutant == "block_tail_taken":
            data = self._wrapped_buffer(data)
        for item in self.decoder.feed(data):
            if isinstance(item, Frame):
                self._handle(item)
            # bad frames are dropped silently: the host retries on its deadline

    def _wrapped_buffer(self, data: bytes) -> bytes:
        """Mutant block_tail_taken: a receive buffer whose index wraps to 0 at the frame limit, so the bytes
        after an over-long block's limit begin a block of their own."""
        out = bytearray()
        limit = 9 + self.max_payload + -(-(9 + self.max_payload) // 254)
        for byte in data:
            self._block_bytes = 0 if byte == 0 else self._block_bytes + 1
            if self._block_bytes > limit:
                out.append(0)
                self._block_bytes = 1
            out.append(byte)
        return bytes(out)

    def read_output(self, max_bytes: int | None = None) -> bytes:
        """Bytes due on the line by now (stream frames generated as time passed)."""
        now = self.clock.monotonic()
        self._service_stream(now)
        return self.faults.damage(self.line.take(now, max_bytes))

    def next_output_time(self) -> float | None:
        """When the next bytes will be due, or None if nothing is pending or streaming."""
        due = self.line.next_due()
        times = [] if due is None else [due]
        times += self.streams.next_times()
        return min(times) if times else None

    def output_pending(self) -> int:
        """Bytes queued for the host and not yet read."""
        return self.line.pending_bytes

    def _queue(self, data: bytes, ready: float, samples: int = 0) -> None:
        self.line.put(data, ready, samples)

    def line_idle(self, t: float) -> bool:
        """The serial line has sent everything by ``t``."""
        return self.line.idle(t)

    # --- run-time control (not part of the board protocol) ---------------------------------
    def set_runtime(self, key: str, value: float) -> None:
        from .config import KEY_BY_NAME, RUNTIME_KEYS, MockConfigError, _coerce, did_you_mean
        if key == "sensitivity_scale":
            if not (1e-3 <= value <= 1e3):
                raise MockConfigError(f"sensitivity_scale={value!r} is out of range, expected 0.001..1000")
            self.env.sensitivity_scale = float(value)
            return
        if key not in RUNTIME_KEYS:
            settable = RUNTIME_KEYS + ("sensitivity_scale", "field_a_per_m")
            raise MockConfigError(f"{key!r} cannot be set at run time{did_you_mean(key, settable)}; settable: "
                                  f"{', '.join(settable)}")
        if key == "heading_deg" and (self.env.heading_motion is None or isinstance(self.env.heading_motion,
                                                                                   HeadingTimeline)):
            # set from outside: kept with its time, so samples computed later see the heading of their moment
            # (an in-process turntable drives heading_motion itself)
            if self.env.heading_motion is None:
                self.env.heading_motion = HeadingTimeline(self.env.heading_deg)
            self.env.heading_motion.add(self.clock.monotonic(), float(value))
        setattr(self.env, key, _coerce(KEY_BY_NAME[key], value, "control"))

    def set_field_override(self, field: tuple[float, float, float] | None) -> None:
        self.env.field_override_a_per_m = None if field is None else (float(field[0]), float(field[1]),
                                                                       float(field[2]))

    def true_field_at_sensors(self) -> tuple[float, ...]:
        """External field along each fitted sensor axis, A/m (coil field excluded)."""
        return tuple(float(np.array(self.params.sensor_directions[i]) @ self.sensor.field_at_board())
                     for i in range(self.params.n_axes))

    # --- protocol ---------------------------------------------------------------------------
    def active_calibration(self) -> storage.StoredRecord | None:
        """The valid calibration record (the I2C front end's CAL_VALID bit reads it too)."""
        return self.cal_store.active()

    def frame_flags(self) -> int:
        """The header flags of a frame sent now (PROTOCOL.md §2.2)."""
        flags = HeaderFlag.NONE
        if self.reset_flag:
            flags |= HeaderFlag.RESET
        if self.stream is not None:
            flags |= HeaderFlag.STREAMING
        if self.active_calibration() is not None:
            flags |= HeaderFlag.CAL_VALID
        return int(flags)

    def _handle(self, frame: Frame) -> None:
        now = self.clock.monotonic()
        start = max(now, self._busy_until)
        key = (frame.version, frame.msg_type, frame.seq, frame.payload)  # PROTOCOL.md §3.3
        if self._last_request == key and self._last_reply and self.mutant != "retry_executed_again":
            self._queue(self._last_reply, start + COMMAND_LATENCY_S)  # a retry: answer again, do not redo
            return
        work_s = 0.0
        version = frame.version
        if self.mutant == "long_request_cut_short" and frame.msg_type == m.MessageType.PING:
            frame = Frame(msg_type=frame.msg_type, seq=frame.seq, payload=frame.payload[:64], version=frame.version)
        if frame.version not in self.versions:
            version = max(self.versions)  # the error's header carries the board's highest version (§3.4)
            reply: m.Message = m.ErrorReply(frame.msg_type, m.ErrorCode.UNSUPPORTED_VERSION,
                                            min(self.versions) | (max(self.versions) << 8))
        else:
            cls = m.REQUESTS.get(frame.msg_type)
            if cls is None and self.mutant == "unknown_type_dropped" and frame.msg_type >= 0x40:
                return
            if cls is None:
                reply = m.ErrorReply(frame.msg_type, m.ErrorCode.UNKNOWN_TYPE, 0)
            else:
                try:
                    if len(frame.payload) > self.max_payload:
                        raise m.MessageError("longer than this board's max_payload")
                    request = cls.unpack(frame.payload)
                except (m.MessageError, struct.error):
                    reply = m.ErrorReply(frame.msg_type, m.ErrorCode.BAD_LENGTH, self._length_detail(frame))
                else:
                    try:
                        if self.mutant == "reply_in_highest_version":
                            version = max(self.versions)
                        self._request_version = version
                        reply, work_s = self.execute(request)
                    except PowerCut:
                        return  # dead: no answer, ever, until power_cycle()
        ready = start + COMMAND_LATENCY_S + work_s + (LATE_ANSWER_S if self.mutant == "answer_late" else 0.0)
        self._busy_until = ready
        self.work_s_total += COMMAND_LATENCY_S + work_s
        wire = m.encode_message(reply, frame.seq, self.frame_flags(), version=version)  # in the request's version
        self._last_request, self._last_reply = key, wire
        self._queue(wire, ready + self.faults.stall_s)
        self.complete_reset()

    def execute(self, request: m.Message) -> tuple[m.Message, float]:
        """Run one request as the firmware's dispatcher does, for any front end (serial or I2C).

        Returns the reply (an ErrorReply when refused) and the seconds of work it took. After
        a RESET request the front end sends its reply, then calls :meth:`complete_reset`.
        """
        if not self.powered:
            raise PowerCut("the board has no power")
        if self.hung:
            raise PowerCut("the firmware hangs")  # no answer, as a board without power
        self.commands += 1
        if self.faults.hangs_at(self.commands) and self.boot_counter_at_start():
            self.hung = True  # once per simulation: after the power cycle that clears it, the board works
            self.streams.current = None
            raise PowerCut("the firmware hangs")
        if self.faults.brown_out_after(self.commands):
            self._reset_pending = True  # a brown-out right after this command: its reply still goes out
        handler = self._handlers[m.MessageType(request.TYPE)]
        try:
            if request.TYPE in _STORAGE_REQUESTS and not self.has_storage:
                raise BoardError(m.ErrorCode.NOT_FITTED)  # PROTOCOL.md §4.2: no calibration storage
            return handler(request)
        except BoardError as exc:
            return m.ErrorReply(int(request.TYPE), exc.code, exc.detail), 0.0
        except PowerCut:
            self.powered = False
            self.line.clear()
            raise

    def complete_reset(self) -> None:
        if self._reset_pending:
            self._reset_pending = False
            self._power_up()

    # each handler returns (reply, seconds of work)
    def _on_ping(self, req: m.Ping) -> tuple[m.Message, float]:
        return m.PingReply(req.data), 0.0

    def identify_reply(self) -> m.IdentifyReply:
        p = self.params
        features = m.Feature(0)
        if self.has_temperature:
            features |= m.Feature.TEMPERATURE
        if self.has_storage:
            features |= m.Feature.CAL_STORAGE
        if p.accelerometer:
            features |= m.Feature.ACCELEROMETER
        k = p.coil_field_factor_a_per_m_per_ma
        return m.IdentifyReply(
            self._request_version, *FIRMWARE_VERSION, p.serial_number, self.boot_counter,
            (1 << p.n_axes) - 1, int(features), p.adc_bits, p.dac_bits,
            _f32(p.adc_full_scale_v), _f32(self.config["preamp_gain"]), _f32(p.supply_v),
            _f32(p.dac_full_scale_ma), _f32(k[0]), _f32(k[1]), _f32(k[2]), _f32(p.flip_current_a),
            p.conversion_time_us, p.flip_settle_us, self.max_payload, self.max_averaging,
            self.cal_store.capacity if self.has_storage else 0)

    def _on_identify(self, req: m.Identify) -> tuple[m.Message, float]:
        reply = self.identify_reply()
        self.reset_flag = False
        return reply, 0.0

    def _polarity(self, value: int) -> m.Polarity:
        try:
            return m.Polarity(value)
        except ValueError:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, value) from None

    def _on_flip(self, req: m.Flip) -> tuple[m.Message, float]:
        self._not_streaming()
        polarity = self._polarity(req.polarity)
        self._do_flip(polarity)
        return m.FlipReply(polarity), self.params.flip_settle_us * 1e-6

    def _do_flip(self, polarity: m.Polarity) -> None:
        self.polarity = polarity
        self.sensor.flip(polarity.sign)

    def _on_set_compensation(self, req: m.SetCompensation) -> tuple[m.Message, float]:
        if not 0 <= req.axis < 3:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, req.axis)
        if req.axis >= self.params.n_axes:
            raise BoardError(m.ErrorCode.NOT_FITTED, req.axis)
        half = 1 << (self.params.dac_bits - 1)
        if not -half <= req.dac_code < half and self.mutant != "dac_code_unchecked":
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, 0)
        self.sensor.dac_codes[req.axis] = req.dac_code
        return m.SetCompensationReply(req.axis, req.dac_code), 0.0

    def _axes(self, mask: int) -> tuple[int, ...]:
        if mask == 0 or mask & ~0x07:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, mask)
        if mask >> self.params.n_axes:
            raise BoardError(m.ErrorCode.NOT_FITTED, mask)
        return tuple(a.value for a in m.mask_to_axes(mask))

    def _averaging(self, count: int) -> int:
        if not 1 <= count <= self.max_averaging:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, self.max_averaging)
        return count

    def _conversion_s(self, axes: tuple[int, ...], count: int) -> float:
        return len(axes) * count * self.params.conversion_time_us * 1e-6

    def _on_read_raw(self, req: m.ReadRaw) -> tuple[m.Message, float]:
        self._not_streaming()
        if self.mutant == "read_raw_averaging_first":
            self._averaging(req.averaging)
        axes = self._axes(req.axes_mask)
        count = self._averaging(req.averaging)
        sums, clipped = self.sensor.convert(axes, count)
        return m.ReadRawReply(req.axes_mask, count, self.polarity, clipped, tuple(sums)), \
            self._conversion_s(axes, count)

    def _on_read_temperature(self, req: m.ReadTemperature) -> tuple[m.Message, float]:
        if not self.has_temperature:
            raise BoardError(m.ErrorCode.NOT_FITTED)
        return m.ReadTemperatureReply(int(round(self.env.now_temperature_c() * 1000))), \
            self.params.conversion_time_us * 1e-6

    def _on_read_accel(self, req: m.ReadAccel) -> tuple[m.Message, float]:
        if not self.params.accelerometer:
            raise BoardError(m.ErrorCode.NOT_FITTED)
        if not 1 <= req.averaging <= 1024:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, 1024)
        mean = np.mean([self.sensor.accelerometer_g() for _ in range(req.averaging)], axis=0)
        ug = tuple(int(round(v * 1e6)) for v in mean)
        return m.ReadAccelReply(*ug), req.averaging * 1e-3

    def _on_run_sequence(self, req: m.RunSequence) -> tuple[m.Message, float]:
        self._not_streaming()
        if req.repeat < 1 or not 1 <= len(req.steps) <= m.MAX_SEQUENCE_STEPS:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT)
        masks: list[int] = []
        for step in req.steps:
            if step.op == m.SequenceOp.FLIP:
                self._polarity(step.arg_a)
            elif step.op == m.SequenceOp.SETTLE:
                pass
            elif step.op == m.SequenceOp.SAMPLE:
                self._axes(step.arg_a)
                self._averaging(step.arg_b)
                masks.append(step.arg_a)
            else:
                raise BoardError(m.ErrorCode.BAD_ARGUMENT, step.op)
        size = 3 + len(masks) + req.repeat * sum(2 + 4 * bin(mask).count("1") for mask in masks)
        if size > self.max_payload:
            raise BoardError(m.ErrorCode.PAYLOAD_TOO_LARGE, self.max_payload)
        samples = []
        work = 0.0
        for _ in range(req.repeat):
            for step in req.steps:
                if step.op == m.SequenceOp.FLIP:
                    self._do_flip(m.Polarity(step.arg_a))
                    work += self.params.flip_settle_us * 1e-6
                elif step.op == m.SequenceOp.SETTLE:
                    work += step.arg_b * 1e-6
                else:
                    axes = self._axes(step.arg_a)
                    sums, clipped = self.sensor.convert(axes, step.arg_b)
                    samples.append(m.SequenceSample(self.polarity, clipped, tuple(sums)))
                    work += self._conversion_s(axes, step.arg_b)
        return m.RunSequenceReply(req.repeat, tuple(masks), tuple(samples)), work

    # --- streaming ---------------------------------------------------------------------------
    def _not_streaming(self) -> None:
        if self.stream is not None:
            raise BoardError(m.ErrorCode.STREAMING)

    def _length_detail(self, frame: Frame) -> int:
        """BAD_LENGTH's detail (§4): 0, but the largest chunk for an oversize CAL_WRITE_DATA chunk within
        max_payload (§4.14, R4.14-chunk-size)."""
        chunk = m.cal_chunk_limit(self.max_payload)
        if frame.msg_type == m.MessageType.CAL_WRITE_DATA and 2 + chunk < len(frame.payload) <= self.max_payload:
            return chunk
        return 0

    def _sample_time_s(self, axes: tuple[int, ...], flags: int, averaging: int) -> float:
        per = self._conversion_s(axes, averaging)
        if flags & m.StreamFlag.FLIP:
            return 2 * (per + self.params.flip_settle_us * 1e-6)
        return per

    def _on_stream_start(self, req: m.StreamStart) -> tuple[m.Message, float]:
        self._not_streaming()  # PROTOCOL.md §4.9: stop the running stream first
        axes = self._axes(req.axes_mask)
        if req.stream_flags & ~int(m.StreamFlag.FLIP):
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, req.stream_flags)
        averaging = self._averaging(req.averaging)
        minimum = self._sample_time_s(axes, req.stream_flags, averaging)
        period = max(minimum, req.period_us * 1e-6)
        now = self.clock.monotonic()
        self.streams.start(Stream(axes, req.stream_flags, averaging, period, next_time=now + period,
                                  version=self._request_version))
        size = m.stream_sample_size(req.axes_mask, req.stream_flags)
        return m.StreamStartReply(size, m.stream_samples_per_frame(req.axes_mask, req.stream_flags,
                                                                   self.max_payload),
                                  0 if self.mutant == "period_zero_echoed" and req.period_us == 0
                                  else int(round(period * 1e6))), 0.0

    @property
    def stream(self) -> Stream | None:
        """The running stream, or None."""
        return self.streams.current

    @stream.setter
    def stream(self, value: Stream | None) -> None:
        self.streams.current = value

    def service(self) -> None:
        """Let simulated time act (stream samples fall due); front ends call it before reading."""
        self._service_stream(self.clock.monotonic())

    def _service_stream(self, now: float) -> None:
        self.streams.service(now)

    def _on_stream_stop(self, req: m.StreamStop) -> tuple[m.Message, float]:
        stream = self.streams.stop(self.clock.monotonic())
        if stream is None:
            return m.StreamStopReply(0, 0), 0.0
        if self.mutant == "flip_stream_ends_set":
            self._do_flip(m.Polarity.SET)
        return m.StreamStopReply(stream.sent, stream.dropped), 0.0

    def stream_sample(self, stream: Stream, at_s: float | None = None) -> bytes:
        """One stream sample taken at ``at_s`` (its due time; None: now): the levels (flipped pairs with
        FLIP), then the temperature. A table turning the board meanwhile has it where it was then."""
        self.env.sample_time_s = at_s
        try:
            levels = self._stream_levels(stream)
        finally:
            self.env.sample_time_s = None
        return sample_struct(stream).pack(*levels, self._stream_temperature_cdeg())

    def _stream_temperature_cdeg(self) -> int:
        if not self.has_temperature:
            return 0 if self.mutant == "stream_temperature_zero" else TEMPERATURE_ABSENT_CDEG
        return int(round(self.env.now_temperature_c() * 100))

    def _stream_levels(self, s: Stream) -> list[int]:
        if not s.flags & m.StreamFlag.FLIP:
            sums, _ = self.sensor.convert(s.axes, s.averaging)
            return sums
        self._do_flip(m.Polarity.SET)
        set_sums, _ = self.sensor.convert(s.axes, s.averaging)
        self._do_flip(m.Polarity.RESET)
        reset_sums, _ = self.sensor.convert(s.axes, s.averaging)
        out: list[int] = []
        for a, b in zip(set_sums, reset_sums):
            out += [a, b]
        return out

    # --- calibration storage: the store holds the slots and the write in progress ---------------
    def _on_cal_info(self, req: m.CalInfo) -> tuple[m.Message, float]:
        return self.cal_store.info(), 0.0

    def _on_cal_read(self, req: m.CalRead) -> tuple[m.Message, float]:
        return self.cal_store.read(req), 0.0

    def _on_cal_write_begin(self, req: m.CalWriteBegin) -> tuple[m.Message, float]:
        self._not_streaming()
        return self.cal_store.begin(req), 0.005

    def _on_cal_write_data(self, req: m.CalWriteData) -> tuple[m.Message, float]:
        return self.cal_store.data(req), len(req.data) * 20e-6

    def _on_cal_write_commit(self, req: m.CalWriteCommit) -> tuple[m.Message, float]:
        return self.cal_store.commit(), 0.002

    def _on_cal_erase(self, req: m.CalErase) -> tuple[m.Message, float]:
        self._not_streaming()
        return self.cal_store.erase(), 0.01

    def _on_reset(self, req: m.Reset) -> tuple[m.Message, float]:
        self._reset_pending = True
        return m.ResetReply(), 0.0

    def _on_get_state(self, req: m.GetState) -> tuple[m.Message, float]:
        c = self.sensor.dac_codes
        return m.GetStateReply(self.polarity, c[0], c[1], c[2], int(self.stream is not None)), 0.0
