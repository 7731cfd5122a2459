"""The board's stream engine (PROTOCOL.md §4.9): samples fall due on the period, fill frames, leave or drop.

The same shape as the C firmware's stream in board.c: a sample is taken when it falls due in
simulated time; over serial, samples gather into STREAM_DATA frames that go out when full, or
part-filled after the flush delay once the line is idle; a sample that does not fit the transmit
buffer is dropped and counted, and no frame spans the gap. Over I2C the samples go to the FIFO
(the ``sink``). The engine asks its host (the board) for the samples and the frame flags.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from firmware_protocol import messages as m
from firmware_protocol import precompiled
from firmware_protocol.clock import Clock, SystemClock

from .line import SerialLine

STREAM_FLUSH_S = 0.02  # a partly filled stream frame goes out after this long
MAX_CATCH_UP_S = 0.1  # the most of the past the stream simulation works off at once: a backlog that fits
# the transmit buffer even at the fastest stream, so the catching up itself never fills it


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass
class Stream:
    """One running stream: what STREAM_START asked for and where the engine stands."""

    axes: tuple[int, ...]
    flags: int
    averaging: int
    period_s: float
    next_time: float
    counter: int = 0
    sent: int = 0
    dropped: int = 0
    frame_seq: int = 0
    pending: bytearray | None = None
    pending_first: int = 0
    pending_count: int = 0
    pending_since: float = 0.0
    version: int = 1  # the STREAM_START's: the frames are written in it (PROTOCOL.md §3.4)

    @property
    def axes_mask(self) -> int:
        """The axes as a mask."""
        return sum(1 << a for a in self.axes)


_DATACLASS_CODE.close()  # the last dataclass of this module is made


class StreamHost(Protocol):
    """What the engine needs of the board: the line, the buffer, a sample and the frame flags."""

    line: SerialLine
    tx_buffer_bytes: int
    max_payload: int
    mutant: str  # a planted bug of mocks/mutants.py (empty: none)
    stream_sink: Callable[[int, bytes], bool] | None

    def stream_sample(self, stream: Stream, at_s: float | None = None) -> bytes:
        """One sample's bytes (levels, then temperature), taken at ``at_s`` (its due time; None: now)."""
        ...

    def frame_flags(self) -> int:
        """The header flags of a frame sent now."""
        ...


class StreamEngine:
    """Schedules the samples of the running stream and turns them into frames or FIFO entries."""

    def __init__(self, host: StreamHost, clock: Clock) -> None:
        self.host = host
        self.clock = clock
        self.current: Stream | None = None

    def start(self, stream: Stream) -> None:
        """Run ``stream`` from now on."""
        self.current = stream

    def stop(self, now: float) -> Stream | None:
        """Take the samples due by ``now``, send the part-filled frame, end the stream; returns it."""
        if self.current is None:
            return None
        self.service(now)
        self.flush(now)
        stream, self.current = self.current, None
        return stream

    def next_times(self) -> list[float]:
        """When the engine next has something to do (a sample due, a part-filled frame to flush)."""
        s = self.current
        if s is None:
            return []
        times = [s.next_time]
        if s.pending_count:  # a partial frame leaves after the flush delay, once the line is idle
            times.append(max(s.pending_since + STREAM_FLUSH_S, self.host.line.free_at))
        return times

    def _slip_what_real_time_lost(self, s: Stream, now: float) -> None:
        """The machine running the simulation fell behind real time (its CPU, not the board's physics).

        A real board's firmware keeps its own time; this one's runs only while the machine runs it, so the
        board's time stood still meanwhile: the schedule slips, no sample is skipped and none is counted
        as dropped (the board's own drops are a full transmit buffer or FIFO). The backlog worked off at
        once stays within MAX_CATCH_UP_S, so the simulation stays responsive.
        """
        if now - s.next_time > MAX_CATCH_UP_S and isinstance(self.clock, SystemClock):
            s.next_time = now - MAX_CATCH_UP_S

    def service(self, now: float) -> None:
        """Take every sample due by ``now``."""
        s = self.current
        if s is None:
            return
        self._slip_what_real_time_lost(s, now)
        per_frame = m.stream_samples_per_frame(s.axes_mask, s.flags, 1024 if self.host.mutant ==
                                               "frame_over_max_payload" else self.host.max_payload)
        frame_wire = self.host.max_payload + 16  # upper bound of one full frame on the wire
        while s.next_time <= now:
            t = s.next_time
            s.next_time += s.period_s
            if self.host.stream_sink is not None:
                self._to_fifo(s, t)
                continue
            room = self.host.tx_buffer_bytes - self.host.line.pending_bytes - (len(s.pending) if s.pending else 0)
            if room < frame_wire // per_frame + 16:
                # the ring buffer is full: every sample due until now is lost, and counted; the frame begun
                # goes out first, so no frame spans the gap (PROTOCOL.md §4.9)
                self.flush(t)
                missed = int((now - s.next_time) // s.period_s) + 2
                s.dropped += missed
                s.counter += missed
                s.next_time = t + missed * s.period_s
                break
            if self.host.mutant == "sample_skipped_uncounted" and s.counter % 50 == 49:
                self.flush(t)
                s.counter += 1  # the sample is lost and not counted in dropped_total
                continue
            if s.pending is None:
                s.pending, s.pending_first, s.pending_count, s.pending_since = bytearray(), s.counter, 0, t
            s.pending += self.host.stream_sample(s, t)  # the field as it was when the sample fell due
            s.pending_count += 1
            s.counter += 1
            if s.pending_count >= per_frame:
                self.flush(t)
        if s.pending_count and now >= s.pending_since + STREAM_FLUSH_S and self.host.line.idle(now):
            self.flush(now)  # a partial frame goes out only while the line is idle

    def _to_fifo(self, s: Stream, t: float) -> None:
        assert self.host.stream_sink is not None
        if self.host.stream_sink(s.counter, self.host.stream_sample(s, t)):
            s.sent += 1
        else:
            s.dropped += 1
        s.counter += 1

    def flush(self, t: float) -> None:
        """Send the part-filled frame, if there is one, at time ``t``."""
        s = self.current
        if s is None or not s.pending_count or s.pending is None:
            return
        msg = m.StreamData(s.pending_first & 0xFFFFFFFF, s.pending_count, s.axes_mask, s.flags,
                           s.dropped & 0xFFFFFFFF, bytes(s.pending))
        wire = m.encode_message(msg, s.frame_seq & 0xFFFF, self.host.frame_flags(), version=s.version)
        s.frame_seq += 1
        s.sent += s.pending_count
        self.host.line.put(wire, t, s.pending_count)
        s.pending, s.pending_count = None, 0


def sample_struct(stream: Stream) -> struct.Struct:
    """The layout of one sample: i32 per level (two per axis when flipped), then i16 temperature."""
    return struct.Struct(f"<{len(stream.axes) * (2 if stream.flags & m.StreamFlag.FLIP else 1)}ih")
