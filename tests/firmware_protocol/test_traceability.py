"""Traceability (issue 30): every normative sentence of PROTOCOL.md has a rule id, every rule is exercised by a
conformance check or a test, every check names a rule, and docs/traceability.md says so as generated."""

from __future__ import annotations

import re

from tools import gen_traceability as trace

NORMATIVE = re.compile(r"\b(MUST NOT|MUST|SHOULD)\b")
ERROR_ORDER = re.compile(r"\bErrors\b[^.]*?:")


def _blocks() -> list[str]:
    """PROTOCOL.md as paragraphs, list items and table rows (a rule id stands in front of what it names)."""
    blocks: list[str] = []
    current: list[str] = []
    for line in trace.PROTOCOL.read_text(encoding="utf-8").splitlines():
        starts_item = bool(re.match(r"\s*(- |\d+\. |\|)", line))
        if not line.strip() or starts_item:
            if current:
                blocks.append(" ".join(current))
            current = [line] if line.strip() else []
            continue
        current.append(line.strip())
    if current:
        blocks.append(" ".join(current))
    return [b for b in blocks if "RFC 2119" not in b and not b.startswith("**Rule ids.**")]


def _uncovered(pattern: re.Pattern[str]) -> list[str]:
    """The sentences matching ``pattern`` with no rule id before them in their block."""
    out = []
    for block in _blocks():
        for match in pattern.finditer(block):
            if not trace.RULE_ID.search(block[:match.start()]):
                out.append(block[max(0, match.start() - 60):match.end() + 40])
    return out


def test_every_must_and_should_sentence_has_a_rule_id() -> None:
    assert not _uncovered(NORMATIVE)


def test_every_error_order_has_a_rule_id() -> None:
    assert not _uncovered(ERROR_ORDER)


def test_the_rules_the_issue_names_have_ids() -> None:
    """The rule classes that are not MUST sentences: error orders, ranges, state changes, settled questions."""
    ids = {r.rule_id for r in trace.rules()}
    assert {"R4-check-order", "R5.1-ranges", "R4.3-polarity", "R4.9-flip-polarity", "R4.17-reset", "R3.5-reset-flag",
            "R4.15-write-ends", "R4.9-period-min", "R4.9-period-used", "R6-busy-commit", "R8-idle",
            "R2.5-unknown-type", "R2.4-long-request", "R4.12-during-write", "R9.2-starting-state"} <= ids
    assert len(ids) >= 80


def test_every_rule_is_exercised_by_a_check_or_a_test() -> None:
    missing = [rule_id for rule_id, (checks, tests) in trace.coverage().items() if not checks and not tests]
    assert not missing, f"rules no conformance check or test exercises: {missing}"


def test_every_check_names_rules_that_exist() -> None:
    ids = {r.rule_id for r in trace.rules()}
    for name, rules in trace.transcript_rules().items():
        assert rules, f"the conformance check {name} names no rule"
        assert set(rules) <= ids, f"{name} names rules PROTOCOL.md does not define: {set(rules) - ids}"
    for test, rules in trace.test_mentions().items():
        assert set(rules) <= ids, f"{test} names rules PROTOCOL.md does not define: {set(rules) - ids}"


def test_rule_ids_name_their_section() -> None:
    for rule in trace.rules():
        assert rule.rule_id[1:].startswith(rule.section.split(".")[0]), rule
        assert rule.text, rule


def test_the_table_in_the_docs_is_current() -> None:
    assert trace.DOC.read_text(encoding="utf-8") == trace.render(), \
        "docs/traceability.md is out of date: run python -m tools.gen_traceability"
