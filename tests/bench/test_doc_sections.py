"""docs/accuracy.md keeps every benchmark's section: a regenerated table replaces only its own part.

Commit 62e2c9e rewrote the whole file to refresh the robustness table and lost the "Over
temperature" section with it. The benchmarks now write their tables between their own markers
(``--write-doc``), and this test holds the file to having each section, each pair of markers
once, and every link into it that the other documents make.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from benchmarks._common import DocSectionError, replace_doc_section, section_markers

ROOT = Path(__file__).resolve().parents[2]
ACCURACY = ROOT / "docs" / "accuracy.md"

# benchmark -> the heading its section sits under (the prose there is by hand, the table generated)
SECTIONS = {
    "accuracy.py": "# Calibration accuracy",
    "robustness.py": "## Robustness: the captures users make",
    "temperature.py": "## Over temperature",
}


def _slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading."""
    text = heading.lstrip("#").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _section_of(text: str, heading: str) -> str:
    """The text from ``heading`` up to the next heading of the same or a higher level."""
    level = len(heading) - len(heading.lstrip("#"))
    start = text.index(heading + "\n")
    rest = text[start + len(heading):]
    nxt = re.search(rf"^#{{1,{level}}} ", rest, flags=re.M)
    return rest if nxt is None else rest[: nxt.start()]


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_each_benchmark_has_its_section_and_markers_once(name: str) -> None:
    text = ACCURACY.read_text(encoding="utf-8")
    heading = SECTIONS[name]
    assert text.count(heading + "\n") == 1, f"{heading!r} missing from docs/accuracy.md"
    begin, end = section_markers(name)
    assert text.count(begin) == 1 and text.count(end) == 1
    inside = _section_of(text, heading)
    assert begin in inside and end in inside, f"{name}'s table is not under {heading!r}"
    table = inside[inside.index(begin) + len(begin): inside.index(end)].strip().splitlines()
    assert len(table) >= 3 and all(line.startswith("|") for line in table), f"{name}'s table is empty or broken"


def test_the_temperature_section_holds_both_modes_at_every_temperature() -> None:
    inside = _section_of(ACCURACY.read_text(encoding="utf-8"), SECTIONS["temperature.py"])
    header = next(line for line in inside.splitlines() if line.startswith("| case | mode |"))
    for t in ("-40", "-20", "0", "25", "50", "70", "85"):
        assert f"| {t} °C " in header
    for case in ("typical, level", "typical, tilted ±30°", "worst, level", "worst, tilted ±30°"):
        # the open loop beside feedback, with a record with and without chamber-run coil tempcos
        for mode in ("open loop", "feedback, record without coil tempcos (0.01 %/K)",
                     "feedback, record with chamber-run coil tempcos"):
            assert f"| {case} | {mode} |" in inside, (case, mode)


def test_links_into_accuracy_md_resolve() -> None:
    anchors = {_slug(line) for line in ACCURACY.read_text(encoding="utf-8").splitlines() if line.startswith("#")}
    links = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        links += [(doc.name, a) for a in re.findall(r"accuracy\.md#([\w\-]+)", doc.read_text(encoding="utf-8"))]
    assert links, "nothing links into docs/accuracy.md: the test would hold nothing"
    assert [(d, a) for d, a in links if a not in anchors] == []


def test_replacing_a_section_leaves_the_rest_byte_for_byte() -> None:
    text = ACCURACY.read_text(encoding="utf-8")
    new = replace_doc_section(text, "robustness.py", "| a | b |\n|---|---|\n| 1 | 2 |\n")
    begin, end = section_markers("robustness.py")
    assert new[: new.index(begin)] == text[: text.index(begin)]
    assert new[new.index(end):] == text[text.index(end):]
    assert "\n| a | b |\n|---|---|\n| 1 | 2 |\n" in new
    assert SECTIONS["temperature.py"] in new and section_markers("temperature.py")[0] in new
    assert replace_doc_section(new, "robustness.py", _between(text, "robustness.py")) == text


def _between(text: str, name: str) -> str:
    begin, end = section_markers(name)
    return text[text.index(begin) + len(begin): text.index(end)]


@pytest.mark.parametrize("doc", [
    "no markers at all\n",
    "<!-- begin generated: benchmarks/x.py -->\n| t |\n",  # no end
    "<!-- end generated: benchmarks/x.py -->\n<!-- begin generated: benchmarks/x.py -->\n",  # reversed
    "<!-- begin generated: benchmarks/x.py -->\n<!-- end generated: benchmarks/x.py -->\n"
    "<!-- begin generated: benchmarks/x.py -->\n<!-- end generated: benchmarks/x.py -->\n",  # twice
])
def test_a_document_without_one_pair_of_markers_is_refused(doc: str) -> None:
    with pytest.raises(DocSectionError, match="benchmarks/x.py"):
        replace_doc_section(doc, "x.py", "| new |")
