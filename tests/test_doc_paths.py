"""Every repository path that README.md and docs/ name in backticks is there: a reader who opens
`bench/limits/default.toml` as the README told them finds the file, not a path from before a move."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("bench/", "drivers/", "mocks/", "firmware_protocol/", "tests/", "tools/", "benchmarks/",
               "examples/", "docs/", "fuzz/", ".ci/")
DOCS = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")),
        "firmware_protocol/c/README.md"]


def named_paths(text: str) -> list[str]:
    """The repository paths in backticks: from a top folder, with no pattern or placeholder in them."""
    found = []
    for match in re.finditer(r"`([^`\s]+)`", text):
        path = match.group(1).rstrip(",.:;)").split("::")[0].split("#")[0]
        if path.startswith(TOP_FOLDERS) and not any(c in path for c in "*{}<>$[]"):
            found.append(path)
    return found


def test_the_scan_finds_paths_and_leaves_patterns() -> None:
    text = "`bench/cli/app.py`, `tests/x.py::test_y`, `docs/a.md#b`, `tests/*.csv`, `{tmp}/x`, `pytest -q`"
    assert named_paths(text) == ["bench/cli/app.py", "tests/x.py", "docs/a.md"]


@pytest.mark.parametrize("doc", DOCS)
def test_every_path_a_document_names_exists(doc: str) -> None:
    missing = [p for p in named_paths((ROOT / doc).read_text(encoding="utf-8")) if not (ROOT / p).exists()]
    assert not missing, f"{doc} names paths that are not in the repository: {missing}"
