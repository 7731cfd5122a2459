"""Mutation testing of the conformance checker (issue 30): every planted bug of mocks/mutants.py is caught.

Each mutant breaks one PROTOCOL.md rule; the checks that name that rule (vectors/transcripts.json
``rules``) must FAIL on the mutated simulator and PASS on the same board without the bug, so a check
that claims a rule is also shown to detect its violation. The C firmware's counterparts are in
tests/firmware_protocol/c/test_c_mutants.py.
"""

from __future__ import annotations

import pytest

from bench.integrations.conformance import load_transcripts, run_conformance
from mocks.mutants import MUTANTS, Mutant
from tests.conftest import open_sim


def _checks_of(rule: str) -> list[dict]:
    return [t for t in load_transcripts() if rule in t.get("rules", ())]


def _run(mutant: Mutant, with_bug: bool) -> dict[str, str]:
    query = mutant.query + (f"&mutant={mutant.name}" if with_bug else "")
    board, _ = open_sim(f"mock://?{query}", link=mutant.link)
    with board:
        return {r.check: r.result for r in run_conformance(board, destructive=True,
                                                            transcripts=_checks_of(mutant.rule))}


def test_the_mutants_cover_every_rule_class_and_the_misses_of_the_issue() -> None:
    rules = {m.rule for m in MUTANTS.values()}
    # the five misses of issue 30: a frame over max_payload, a long request cut short, a retry executed again,
    # stream samples without a sensor, CAL_READ during an open write
    assert {"R2.4-max-payload", "R2.4-long-request", "R3.3-cache", "R4.9-no-sensor-temperature",
            "R4.12-during-write"} <= rules
    # a MUST, an error order, a field range, a state change, an I2C rule, an optional feature, a destructive one
    # ... and a timing rule
    assert {"R2.4-oversize-block", "R4.5-errors", "R4.4-errors", "R4.9-flip-polarity", "R7.4-fifo-stop",
            "R4.15-commit", "R6-answer-time"} <= rules
    assert all(_checks_of(m.rule) for m in MUTANTS.values())


@pytest.mark.parametrize("name", sorted(MUTANTS))
def test_the_checker_catches_the_planted_bug(name: str) -> None:
    mutant = MUTANTS[name]
    clean = _run(mutant, with_bug=False)
    assert clean and set(clean.values()) <= {"PASS", "SKIPPED"} and "PASS" in clean.values(), clean
    caught = _run(mutant, with_bug=True)
    assert "FAIL" in caught.values(), f"{name} ({mutant.bug}) breaks {mutant.rule} and no check failed: {caught}"
