"""The board's serial transmit side: a queue of bytes on their way to the host, paced as a UART would.

The firmware queues replies and stream frames; each entry leaves when it is ready and, with a
line rate (key line_baud), when the UART has shifted it out. A reply overtakes stream frames the
UART has not begun (the C firmware's priority queue; with reply_overtakes_stream also on an
unpaced line), so a backlog of samples never holds an answer past its deadline.
"""

from __future__ import annotations

from collections import deque


class SerialLine:
    """Bytes queued for the host: (time due, bytes, stream samples in them), oldest first."""

    def __init__(self, *, line_baud: int, start_s: float, reply_overtakes_stream: bool = False) -> None:
        self.byte_time_s = 10.0 / line_baud if line_baud else 0.0  # 8N1: ten bits a byte
        self.reply_overtakes_stream = reply_overtakes_stream
        self._queue: deque[tuple[float, bytes, int]] = deque()
        self.pending_bytes = 0
        self.free_at = start_s  # when the UART finishes what it was given

    def clear(self) -> None:
        """Power gone: whatever was queued is lost."""
        self._queue.clear()
        self.pending_bytes = 0

    def put(self, data: bytes, ready: float, samples: int = 0) -> None:
        """Queue ``data`` (a reply when ``samples`` is 0, else a stream frame of that many samples)."""
        if not self.byte_time_s:
            self._put_unpaced(data, ready, samples)
            return
        duration = len(data) * self.byte_time_s
        if samples == 0 and self._overtake(data, ready, duration):
            return
        start = max(ready, self.free_at)
        self.free_at = start + duration
        self._queue.append((self.free_at, data, samples))
        self.pending_bytes += len(data)

    def _put_unpaced(self, data: bytes, ready: float, samples: int) -> None:
        i = len(self._queue)
        if samples == 0 and self.reply_overtakes_stream:
            while i > 0 and self._queue[i - 1][2]:  # whole stream frames the host has not read yet
                i -= 1
        self._queue.insert(i, (ready, data, samples))
        self.pending_bytes += len(data)

    def _overtake(self, data: bytes, ready: float, duration: float) -> bool:
        """Put a reply before the first stream frame the UART has not begun; False if there is none."""
        for i, (due, queued, n) in enumerate(self._queue):
            begins = due - len(queued) * self.byte_time_s
            if n and begins > ready:
                entries = list(self._queue)
                later = [(d + duration, q, k) for d, q, k in entries[i:]]
                self._queue = deque(entries[:i] + [(max(ready, begins) + duration, data, 0)] + later)
                self.free_at += duration
                self.pending_bytes += len(data)
                return True
        return False

    def take(self, now: float, max_bytes: int | None = None) -> bytes:
        """The bytes due by ``now`` (at most ``max_bytes``; a part-sent entry stays, no longer a whole frame)."""
        out = bytearray()
        while self._queue and self._queue[0][0] <= now:
            due, data, samples = self._queue[0]
            if max_bytes is not None and len(out) + len(data) > max_bytes:
                take = max_bytes - len(out)
                if take <= 0:
                    break
                out += data[:take]
                self._queue[0] = (due, data[take:], 0)  # partly sent: no longer discardable
                self.pending_bytes -= take
                break
            out += data
            self._queue.popleft()
            self.pending_bytes -= len(data)
        return bytes(out)

    def next_due(self) -> float | None:
        """When the oldest queued bytes are due, or None."""
        return self._queue[0][0] if self._queue else None

    def idle(self, t: float) -> bool:
        """Nothing queued, or the UART done with all of it by ``t``."""
        return not self._queue or self.free_at <= t
