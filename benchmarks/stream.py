"""Streaming over a pseudo-terminal from a separate simulator process: at the full line rate of
115200 and 921600 baud, and unpaced: samples lost, payload fraction of the wire, host CPU per sample.

    python benchmarks/stream.py [--seconds 30]
"""

from __future__ import annotations

import argparse
import json

from _common import simulator

from bench.procedures.streaming import record_stream
from drivers import open_board
from firmware_protocol import messages as m


def wire_bytes_per_sample(mask: int = 0x03, flags: int = int(m.StreamFlag.FLIP)) -> float:
    per = m.stream_samples_per_frame(mask, flags)
    frame = m.encode_message(m.StreamData(0, per, mask, flags, 0, bytes(per * m.stream_sample_size(mask, flags))), 0)
    return len(frame) / per


def run(baud: int | None, seconds: float) -> dict:
    args = ["mock://?profile=typical&conversion_time_us=20&flip_settle_us=10" + (f"&line_baud={baud}" if baud else "")]
    with simulator(*args) as port:
        board = open_board(port)
        if baud:
            # the highest sample rate the line carries: bytes per second over wire bytes per sample, 2 % spare
            period_us = int(1e6 * wire_bytes_per_sample() / (baud / 10) * 1.02) + 1
        else:
            period_us = 0
        report = record_stream(board, seconds, period_us=period_us)
        board.close()
    data = report.as_dict()
    data["baud"] = baud or "unpaced"
    data["loss_matches_board_drops"] = report.samples_lost == report.board_dropped
    return data


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    results = [run(115200, args.seconds), run(921600, args.seconds), run(None, min(args.seconds, 10.0))]
    for r in results:
        print(f"{r['baud']}: {r['samples_received']} samples ({r['achieved_rate_per_s']:.0f}/s), lost "
              f"{r['samples_lost']}, board dropped {r['board_dropped']}, payload {r['payload_fraction']:.1%}, "
              f"{r['host_cpu_s_per_sample'] * 1e6:.1f} us CPU/sample")
    print(json.dumps({"runs": results}))


if __name__ == "__main__":
    main()
