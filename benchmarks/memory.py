"""Resident memory of `compass-bench stream --csv FILE` after 10 s and after 60 s of recording.

    python benchmarks/memory.py [--seconds 65]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, simulator


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=65.0)
    args = parser.parse_args()
    with simulator("mock://?profile=typical&line_baud=921600") as port, tempfile.TemporaryDirectory() as tmp:
        csv_path = Path(tmp) / "stream.csv"
        proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "stream", "--port", port, "--seconds",
                                 str(args.seconds), "--csv", str(csv_path), "--period-us", "250", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
        start = time.monotonic()
        samples = {}
        for mark in (10.0, 60.0):
            time.sleep(max(0.0, start + mark - time.monotonic()))
            samples[mark] = rss_kib(proc.pid)
        out, _ = proc.communicate(timeout=args.seconds + 30)
        report = json.loads(out.strip().splitlines()[-1])
        csv_mib = csv_path.stat().st_size / 2 ** 20
    print(json.dumps({"rss_kib_10s": samples[10.0], "rss_kib_60s": samples[60.0],
                      "growth_mib": (samples[60.0] - samples[10.0]) / 1024, "samples": report["samples_received"],
                      "samples_lost": report["samples_lost"], "csv_mib": csv_mib}))


if __name__ == "__main__":
    main()
