"""Helpers the benchmarks share: a simulator process on a pty, synthetic stream frames, and the one
way a benchmark writes its table into a document (its own marked section, nothing else)."""

from __future__ import annotations

import re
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


def instructions(argv: list[str], env: dict[str, str] | None = None) -> int | None:
    """Instructions one process executes, counted by valgrind's callgrind (the same on a loaded machine as on a
    quiet one, where wall and CPU time are not); None where valgrind is not installed."""
    import shutil
    if shutil.which("valgrind") is None:
        return None
    done = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", *argv], cwd=ROOT,
                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, check=True)
    found = re.search(r"Collected\s*:\s*(\d+)", done.stderr)
    return int(found.group(1)) if found else None


class DocSectionError(ValueError):
    """A document without (or with more than one of) the markers of the section a benchmark writes."""


def section_markers(name: str) -> tuple[str, str]:
    """The HTML comments that enclose the part of a document benchmark ``name`` writes."""
    return f"<!-- begin generated: benchmarks/{name} -->", f"<!-- end generated: benchmarks/{name} -->"


def replace_doc_section(text: str, name: str, body: str) -> str:
    """``text`` with only the part between benchmark ``name``'s markers replaced by ``body``.

    Everything outside the markers (other sections, the prose around the table) comes back byte
    for byte. A document without exactly one pair of markers, in order, is refused: a benchmark
    never appends or rewrites a file it cannot place its table in.
    """
    begin, end = section_markers(name)
    found = [(m.start(), m.group(0)) for m in re.finditer(re.escape(begin) + "|" + re.escape(end), text)]
    if [marker for _, marker in found] != [begin, end]:
        raise DocSectionError(f"expected one {begin!r} followed by one {end!r}; found "
                              f"{[marker for _, marker in found] or 'neither'}")
    start = found[0][0] + len(begin)
    stop = found[1][0]
    return text[:start] + "\n" + body.strip("\n") + "\n" + text[stop:]


def write_doc_section(path: Path, name: str, body: str) -> None:
    """Replace benchmark ``name``'s section of the document at ``path`` (atomically)."""
    new = replace_doc_section(path.read_text(encoding="utf-8"), name, body)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new, encoding="utf-8")
    tmp.replace(path)
