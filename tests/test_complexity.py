"""The command line stays thin: at most 8 % of bench/cli's blocks ranked C or worse by radon (issue 28;
pymodbus has 2.4 %, python-can 5.1 %). The CI gate (radon -n D) refuses D or worse anywhere."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_C_OR_WORSE = 0.08


def _blocks(folder: str) -> list[dict]:
    done = subprocess.run([sys.executable, "-m", "radon", "cc", "-j", folder], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=True)
    return [block for blocks in json.loads(done.stdout).values() for block in blocks]


def test_bench_cli_has_at_most_8_percent_of_blocks_ranked_c_or_worse() -> None:
    blocks = _blocks("bench/cli")
    worse = sorted(f"{b['name']} ({b['rank']} {b['complexity']})" for b in blocks if b["rank"] in "CDEF")
    assert len(blocks) > 100  # the whole command line was read
    assert len(worse) <= MAX_C_OR_WORSE * len(blocks), (f"{len(worse)} of {len(blocks)} blocks", worse)
