"""What a stage, a transport or a board can do is declared by its Protocol (drivers/stage.py,
drivers/transport.py) and checked by mypy, never probed: no getattr/hasattr on one outside the registry."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = re.compile(r"\b(?:getattr|hasattr)\(\s*(?:\w+\.)*(?:\w*stage|transport|link|board)\b", re.IGNORECASE)
REGISTRY = "bench/station/registry.py"  # loads an implementation by its module:function name


def test_no_module_probes_a_stage_a_transport_or_a_board() -> None:
    probes = []
    for top in ("bench", "drivers"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == REGISTRY:
                continue
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
                if PROBE.search(line):
                    probes.append(f"{rel}:{n}: {line.strip()}")
    assert not probes, probes


def test_the_check_sees_a_probe() -> None:
    for line in ('getattr(self.stage, "moving", False)', 'getattr(board.transport, "send_only", None)',
                 'hasattr(stage, "settings")', 'getattr(self.transport.stats, "stream_frames", 0)'):
        assert PROBE.search(line), line
    assert not PROBE.search('getattr(args, "stage_settle", 0.0)')
