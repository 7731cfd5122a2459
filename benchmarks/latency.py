"""Ping round trip to a simulated board on a pseudo-terminal: median and 99th percentile.

    python benchmarks/latency.py [--pings 2000]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _common import simulator

from drivers import open_board


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--pings", type=int, default=2000)
    args = parser.parse_args()
    with simulator("mock://?profile=typical") as port:
        board = open_board(port)
        for _ in range(50):
            board.ping(b"warm")
        rtt = np.array([board.ping(b"12345678") for _ in range(args.pings)])
        board.close()
    print(json.dumps({"pings": args.pings, "median_ms": float(np.median(rtt) * 1e3),
                      "p99_ms": float(np.percentile(rtt, 99) * 1e3), "max_ms": float(rtt.max() * 1e3)}))


if __name__ == "__main__":
    main()
