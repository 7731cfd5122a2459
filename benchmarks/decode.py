"""Stream decoding speed: the batch decoder against a plain per-frame decoder, same bytes, same run.

    python benchmarks/decode.py [--frames 4000]

Last line: {"samples_per_s": ..., "per_frame_samples_per_s": ..., "ratio": ...}
"""

from __future__ import annotations

import argparse
import json
import struct
import time

from _common import stream_wire

from firmware_protocol.batch import decode_stream_buffer
from firmware_protocol.cobs import cobs_decode
from firmware_protocol.crc import crc16_ccitt_false


def per_frame_decoder(wire: bytes) -> int:
    """The obvious way: split on zeros, unstuff, check the CRC, unpack every sample with struct."""
    samples = 0
    for block in wire.split(b"\x00"):
        if not block:
            continue
        raw = cobs_decode(block)
        body, (crc,) = raw[:-2], struct.unpack("<H", raw[-2:])
        if crc16_ccitt_false(body) != crc:
            continue
        count = struct.unpack_from("<H", body, 7 + 4)[0]
        for i in range(count):
            struct.unpack_from("<iiiih", body, 7 + 12 + 18 * i)
        samples += count
    return samples


def best_of(fn, repeat: int) -> tuple[float, int]:
    best, result = float("inf"), 0
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=4000)
    args = parser.parse_args()
    wire = stream_wire(args.frames)
    batch_s, batch_samples = best_of(lambda: decode_stream_buffer(wire).samples, 5)
    plain_s, plain_samples = best_of(lambda: per_frame_decoder(wire), 2)
    assert batch_samples == plain_samples
    result = {"frames": args.frames, "samples": batch_samples, "bytes": len(wire),
              "samples_per_s": batch_samples / batch_s, "per_frame_samples_per_s": plain_samples / plain_s,
              "ratio": (batch_samples / batch_s) / (plain_samples / plain_s)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
