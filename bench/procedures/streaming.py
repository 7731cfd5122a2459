"""Recording a stream at wire speed: raw levels (and derived fields) to CSV as they come, with
the loss counted from the sample counter and held against the board's own drop count."""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from bench.algorithms import kmz52
from bench.procedures.measure import (
    COIL_REFERENCE_TEMPERATURE_C,
    CoilTempcos,
    CoilTempcoSource,
    codes_per_a_per_m_nominal,
)
from drivers import CompassBoard
from firmware_protocol.messages import Axis, StreamFlag, mask_to_axes

READ_EVERY_S = 0.02
DRAIN_SLACK_S = 0.25  # PROTOCOL.md §4.10: after the stop, the backlog's line time + 2 periods + this
OVERRUN_S = 1.0  # a stream ends within its seconds plus this (issue 29)
LINE_BYTES_PER_S = 11_520  # the slowest line the host assumes when it does not know the baud rate (115200 8N1)


def drain_deadline_s(outstanding_samples: int, sample_size: int, period_us: int, samples_per_frame: int) -> float:
    """How long to read on after STREAM_STOP for the samples the reply counts as sent but not yet here."""
    frames = -(-max(outstanding_samples, 0) // max(samples_per_frame, 1))
    wire_bytes = max(outstanding_samples, 0) * sample_size * 1.01 + frames * 24
    return wire_bytes / LINE_BYTES_PER_S + 2 * period_us * 1e-6 + DRAIN_SLACK_S


class LineSink(Protocol):
    """Where the CSV text goes: a text file, or bench.common.output.PartialFile."""

    def write(self, text: str, /) -> int: ...


@dataclass
class StreamReport:
    seconds: float = 0.0
    samples_received: int = 0
    samples_lost: int = 0  # gaps in the counter
    board_dropped: int = 0  # what the board says it dropped
    board_sent: int = 0
    wire_bytes: int = 0
    payload_bytes: int = 0
    bad_frames: int = 0
    host_cpu_s: float = 0.0
    sample_period_us: int = 0
    first_counter: int | None = None
    extra: dict = field(default_factory=dict)

    @property
    def rate_per_s(self) -> float:
        return self.samples_received / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "samples_received": self.samples_received, "samples_lost": self.samples_lost,
                "board_dropped": self.board_dropped, "board_sent": self.board_sent,
                "achieved_rate_per_s": self.rate_per_s, "sample_period_us": self.sample_period_us,
                "wire_bytes": self.wire_bytes, "payload_bytes": self.payload_bytes,
                "payload_fraction": (self.payload_bytes / self.wire_bytes) if self.wire_bytes else None,
                "bad_frames": self.bad_frames, "host_cpu_s": self.host_cpu_s,
                "host_cpu_s_per_sample": (self.host_cpu_s / self.samples_received) if self.samples_received else None,
                **self.extra}


def stop_quietly(board: CompassBoard) -> None:
    """Stop the board's stream on the way out of an error or Ctrl-C, without hiding the first error."""
    try:
        board.stop_stream()
        board.transport.discard_stream()
    except Exception:  # noqa: BLE001 - the original error is what the user must see
        pass


@dataclass(frozen=True)
class FeedbackHold:
    """A stream in feedback mode: the currents a feedback reading at rest nulled the field with,
    held through the stream, and the scale reference taken then (the loop gain: bridge scale over
    nominal, measured from the loop's own current steps).

    The board does not close the loop itself, so each sample's field is the held coil field
    (its factor corrected to the sample's temperature) plus what the bridge sees beyond it,
    scaled by the reference: H = -k(T) I + r / g. What the board turned since the reference
    is in r, whose scale drifts with the bridge's -0.31 %/K from the reference temperature on.
    """

    current_ma: tuple[float, ...]
    coil_factor_25_a_per_m_per_ma: tuple[float, ...]
    loop_gain: tuple[float, ...]
    temperature_c: float
    coil_tempcos: CoilTempcos | None = None  # what the coil factor is corrected with (None: the note's 0.01 %/K)

    def tempcos_pct_per_k(self, axes: tuple[Axis, ...]) -> np.ndarray:
        """Per axis, the coil tempco the fields are converted with (0 without a temperature sensor)."""
        if self.coil_tempcos is None:
            return np.full(len(axes), kmz52.COIL_TEMPCO_PCT_PER_K)
        return np.array([self.coil_tempcos.of(a) or 0.0 for a in axes])

    def metadata(self, axes: tuple[Axis, ...]) -> str:
        names = [a.name.lower() for a in axes]
        lines = ["measurement_mode: feedback", "unit: A/m",
                 "scale_reference: held coil currents and the loop gain measured at rest before the stream",
                 f"reference_temperature_c: {self.temperature_c:.3f}"]
        lines += [f"loop_gain_{n}: {g:.6f}" for n, g in zip(names, self.loop_gain, strict=True)]
        tempcos = self.coil_tempcos or CoilTempcos(axes, tuple(self.tempcos_pct_per_k(axes)), CoilTempcoSource.NOMINAL)
        lines += [f"{key}: {value}" for key, value in tempcos.metadata().items()]
        return "".join(f"# {line}\n" for line in lines)

    def fields(self, signal_a_per_m: np.ndarray, temperature_c: np.ndarray, axes: tuple[Axis, ...]) -> np.ndarray:
        """Per sample and axis (``axes``, the hold's): the feedback field from the nominal-scale signal and
        the temperature, the coil factor corrected with the hold's coil tempcos."""
        dt = np.atleast_1d(temperature_c)[:, None] - COIL_REFERENCE_TEMPERATURE_C
        tempco = self.tempcos_pct_per_k(axes)[None, :]
        k = np.array(self.coil_factor_25_a_per_m_per_ma)[None, :] * (1.0 + tempco / 100.0 * dt)
        return -k * np.array(self.current_ma) + signal_a_per_m / np.array(self.loop_gain)


def _header(axes: tuple[Axis, ...], flip: bool, feedback: FeedbackHold | None = None) -> str:
    cols = ["counter"]
    for a in axes:
        n = a.name.lower()
        cols += [f"{n}_set_code", f"{n}_reset_code"] if flip else [f"{n}_code"]
    cols.append("temperature_c")
    if flip:
        cols += [f"{a.name.lower()}_field_a_per_m" for a in axes]
    if feedback is not None:
        cols += [f"current_{a.name.lower()}_ma" for a in axes]
    return (feedback.metadata(axes) if feedback is not None else "") + ",".join(cols) + "\n"


def record_stream(board: CompassBoard, seconds: float, *, csv: LineSink | None = None, flip: bool = True,
                  averaging: int = 1, period_us: int = 0, axes=None,
                  progress: Callable[[float, float, str], None] | None = None,
                  feedback: FeedbackHold | None = None) -> StreamReport:
    """Stream for ``seconds`` (the board's clock), writing each batch to ``csv`` as it arrives.

    ``feedback``: the board holds these coil currents (set before the call) and each row's field
    is the feedback field with the coil currents beside it; flipping stays on."""
    if feedback is not None and not flip:
        raise ValueError("a feedback stream flips: the loop nulls the flipped signal")
    info = board.info
    config = board.start_stream(axes, flip=flip, averaging=averaging, period_us=period_us)
    report = StreamReport(sample_period_us=config.period_us)
    per_code = codes_per_a_per_m_nominal(info)
    if csv is not None:
        csv.write(_header(config.axes, flip, feedback))
    expected: int | None = None
    clock = board.clock
    cpu0 = time.process_time()
    start = clock.monotonic()
    bytes0 = board.transport.bytes_in

    def take(result) -> None:
        nonlocal expected
        report.bad_frames += result.bad_blocks
        for batch in result.batches:
            n = len(batch)
            if not n:
                continue
            counter = batch.counter.astype(np.int64)
            if report.first_counter is None:
                report.first_counter = int(counter[0])
            previous = np.concatenate([[(expected if expected is not None else counter[0]) - 1], counter[:-1]])
            report.samples_lost += int(np.sum(((counter - previous) % (1 << 32)) - 1))  # the counter wraps at 2^32
            expected = int(counter[-1]) + 1
            report.samples_received += n
            report.board_dropped = max(report.board_dropped, batch.dropped_total)
            report.payload_bytes += n * (batch.levels.shape[1] * 4 + 2)
            if csv is not None:
                cols = [counter[:, None], batch.levels, (batch.temperature_centi_c / 100.0)[:, None]]
                fmt = ["%d"] * (1 + batch.levels.shape[1]) + ["%.2f"]
                if batch.stream_flags & StreamFlag.FLIP:
                    # the levels are sums of `averaging` conversions (PROTOCOL.md): the field is of their mean
                    signal = (batch.levels[:, 0::2] - batch.levels[:, 1::2]) / 2.0 / config.averaging
                    if feedback is not None:
                        cols.append(feedback.fields(signal / per_code, batch.temperature_centi_c / 100.0,
                                                    config.axes))
                        cols.append(np.tile(np.array(feedback.current_ma), (n, 1)))
                        fmt += ["%.5f"] * signal.shape[1] + ["%.6f"] * signal.shape[1]
                    else:
                        cols.append(signal / per_code)
                        fmt += ["%.5f"] * signal.shape[1]
                buf = io.StringIO()
                np.savetxt(buf, np.hstack([c.astype(float) if c.dtype.kind == "f" else c for c in cols]), fmt=fmt,
                           delimiter=",")
                csv.write(buf.getvalue())

    last_note = start
    try:
        while True:
            now = clock.monotonic()
            if now - start >= seconds:
                break
            take(board.read_stream_batch(min(0.05, max(seconds - (now - start), 0.0))))
            # let ~20 ms of stream collect between reads: one decode call per few frames, not per byte
            # (the line keeps filling the OS buffer meanwhile; the board's ring buffer holds seconds)
            clock.sleep(max(0.0, READ_EVERY_S - (clock.monotonic() - now)))
            if progress and now - last_note >= 0.25:
                last_note = now
                progress(now - start, seconds, f"{report.samples_received} samples, {report.samples_lost} lost")
    except BaseException:
        stop_quietly(board)  # Ctrl-C or an error: never leave the board streaming
        raise
    sent, dropped = board.stop_stream()
    drain_deadline = clock.monotonic() + drain_deadline_s(sent - report.samples_received, config.sample_size,
                                                          config.period_us, config.samples_per_frame)
    # past --seconds plus OVERRUN_S only while samples still arrive: a line that corrupts most frames would
    # have the drain wait for samples that never arrive whole (they are counted lost)
    overrun_at = start + seconds + OVERRUN_S - DRAIN_SLACK_S
    while report.samples_received < sent and clock.monotonic() < drain_deadline:
        before = report.samples_received
        take(board.read_stream_batch(0.05))  # what the board queued before it answered the stop
        if clock.monotonic() >= overrun_at and report.samples_received == before:
            break
    report.seconds = clock.monotonic() - start
    report.board_sent, report.board_dropped = sent, dropped
    # every sample the board took is accounted for: received, or lost (a gap, or never arrived)
    report.samples_lost = (sent + dropped) - report.samples_received
    report.wire_bytes = board.transport.bytes_in - bytes0 or report.payload_bytes
    report.host_cpu_s = time.process_time() - cpu0
    report.extra["mode"] = "feedback" if feedback is not None else "open_loop"
    report.extra["axes"] = "".join(a.name.lower() for a in mask_to_axes(sum(a.bit for a in config.axes)))
    if progress:
        progress(seconds, seconds, f"{report.samples_received} samples, {report.samples_lost} lost")
    return report
