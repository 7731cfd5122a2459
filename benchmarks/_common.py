"""Helpers the benchmarks share: a simulator process on a pty, and synthetic stream frames."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_protocol import messages as m  # noqa: E402


@contextmanager
def simulator(*args: str) -> Iterator[str]:
    """A `compass-bench mock --pty` process; yields the port string it prints."""
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", "--pty", *args], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    proc.stdout.readline()
    try:
        yield port
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def stream_wire(frames: int, seed: int = 1, mask: int = 0x03, flags: int = int(m.StreamFlag.FLIP)) -> bytes:
    """Full stream frames of random levels near a board's range, as a board sends them."""
    rng = np.random.default_rng(seed)
    per = m.stream_samples_per_frame(mask, flags)
    k = len(m.mask_to_axes(mask)) * (2 if flags & m.StreamFlag.FLIP else 1)
    dtype = np.dtype([("levels", "<i4", (k,)), ("t", "<i2")])
    out = []
    counter = 0
    for i in range(frames):
        samples = np.zeros(per, dtype=dtype)
        samples["levels"] = rng.integers(-30000, 30000, size=(per, k))
        samples["t"] = 2500
        out.append(m.encode_message(m.StreamData(counter, per, mask, flags, 0, samples.tobytes()), i & 0xFFFF))
        counter += per
    return b"".join(out)
