"""A write cut short in the middle leaves the old file whole (issue 28: the atomic-write mutation).

The kill harness (test_kill_outputs) stops a command at its progress events, which the writer counts
itself; a writer that wrote straight into the file between two events was never caught. Here the
kernel cuts the write: the child runs under RLIMIT_FSIZE at half the size of the file it writes
(as a full disk would), wherever and however the code writes it. The command must fail in one line
and the file it replaces must still be the old one, not a torn half; no temporary file is left.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli import main
from tests.bad_input_cases import capture_file

OLD = b"the old file, not to be lost\n"


def _run_capped(argv: list[str], cwd: Path, limit_bytes: int) -> subprocess.CompletedProcess[str]:
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    env = {k: v for k, v in os.environ.items() if k != "COMPASS_PORT"}
    return subprocess.run([sys.executable, "-m", "bench", *argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120, preexec_fn=cap)


def _station_db(folder: Path) -> str:
    """A station's database with one run, in rollback-journal mode: read-only, it then needs no file
    written (in WAL mode a reader writes the -shm index, which the size limit would refuse first)."""
    import sqlite3
    db = f"sqlite:///{folder / 'r.sqlite'}"
    assert main(["calibrate", "--port", "mock://?profile=typical&seed=3", "--stage", "mock", "--db", db, "--out",
                 str(folder / "reports"), "--json"]) == 0
    with sqlite3.connect(folder / "r.sqlite") as conn:
        assert conn.execute("PRAGMA journal_mode=DELETE").fetchone()[0] == "delete"
    return db


@pytest.mark.parametrize("command", ["fit --out", "results --csv"])
def test_a_write_cut_short_leaves_the_old_file(command: str, tmp_path, capsys) -> None:
    if command == "fit --out":
        argv = ["fit", str(capture_file(tmp_path)), "--out", "out.json"]
    else:
        argv = ["results", "--db", _station_db(tmp_path), "--csv", "out.csv"]
    name = argv[-1]
    whole = tmp_path / "whole"
    whole.mkdir()
    assert main([*argv[:-1], str(whole / name)]) == 0  # the same command, uncut: the size it writes
    capsys.readouterr()
    size = (whole / name).stat().st_size
    assert size > 4 * len(OLD), size
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / name).write_bytes(OLD)
    done = _run_capped(argv, cut, size // 2)
    assert done.returncode != 0, "a write past the limit cannot have succeeded"
    lines = done.stderr.strip().splitlines()
    flag = argv[-2]
    assert len(lines) == 1 and lines[0].startswith(f"compass-bench: error: {flag} "), done.stderr[-600:]
    assert (cut / name).read_bytes() == OLD, "the old file was overwritten by a torn one"
    assert sorted(p.name for p in cut.iterdir()) == [name], "a temporary file was left"
