"""The incremental decoder: resynchronisation after garbage, bounded memory, any chunking."""

from __future__ import annotations

import random
import tracemalloc

from firmware_protocol import messages as m
from firmware_protocol.framing import MAX_ENCODED_FRAME, Frame, FrameDecoder, FrameError, FrameErrorKind


def _frames(n: int) -> list[bytes]:
    return [m.encode_message(m.Ping(bytes([i % 7, 0, i % 251])), seq=i + 1) for i in range(n)]


def _decoded_seqs(items: list) -> list[int]:
    return [f.seq for f in items if isinstance(f, Frame)]


def test_every_frame_back_whatever_the_chunking() -> None:
    wire = b"".join(_frames(200))
    rng = random.Random(1)
    decoder = FrameDecoder()
    out: list = []
    pos = 0
    while pos < len(wire):
        step = rng.randint(1, 40)
        out += decoder.feed(wire[pos:pos + step])
        pos += step
    assert _decoded_seqs(out) == list(range(1, 201))
    assert decoder.errors == 0


def test_garbage_bursts_cost_at_most_one_frame_each() -> None:
    rng = random.Random(7)
    frames = _frames(300)
    stream = bytearray()
    bursts = 0
    for i, frame in enumerate(frames):
        if i % 10 == 5:
            stream += bytes(rng.randrange(256) for _ in range(rng.randint(1, 60)))
            bursts += 1
        stream += frame
    out = FrameDecoder().feed(bytes(stream))
    got = _decoded_seqs(out)
    assert got == sorted(got)  # nothing duplicated or reordered
    assert len(frames) - len(got) <= bursts
    # a burst containing no 0x00 merges with the next frame only: everything else survives
    assert len(got) >= len(frames) - bursts


def test_corrupted_bytes_never_yield_a_wrong_frame() -> None:
    rng = random.Random(3)
    frames = _frames(400)
    good = {bytes(f) for f in frames}
    stream = bytearray(b"".join(frames))
    for _ in range(60):
        stream[rng.randrange(len(stream))] ^= 1 << rng.randrange(8)
    out = FrameDecoder().feed(bytes(stream))
    for item in out:
        if isinstance(item, Frame):
            assert m.encode_message(m.decode_message(item), item.seq) in good
    assert any(isinstance(i, FrameError) for i in out)


def test_oversized_run_is_dropped_and_memory_stays_bounded() -> None:
    decoder = FrameDecoder()
    run = b"\x55" * 1000
    tracing_already = tracemalloc.is_tracing()  # e.g. PYTHONTRACEMALLOC: measure, and leave it as it was
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for k in range(1, 51):
            assert decoder.feed(run) == []
            assert decoder.pending == 1000 * k  # every byte of the run is accounted for, held or dropped
            held, _ = tracemalloc.get_traced_memory()
            # 50 kB fed: what the decoder keeps is one frame's worth at most (plus allocator slack)
            assert held - before <= MAX_ENCODED_FRAME + 2048, f"{held - before} bytes held after {k} kB"
    finally:
        if not tracing_already:
            tracemalloc.stop()
    out = decoder.feed(b"\x00" + _frames(1)[0])
    assert isinstance(out[0], FrameError) and out[0].kind == FrameErrorKind.OVERSIZE
    assert out[0].length == 50 * 1000  # reported once, with the whole run
    assert _decoded_seqs(out) == [1]
    assert decoder.pending == 0


def test_idle_delimiters_are_not_errors() -> None:
    decoder = FrameDecoder()
    assert decoder.feed(b"\x00\x00\x00") == []
    assert decoder.errors == 0
