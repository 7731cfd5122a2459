"""The memory table in firmware_protocol/c/README.md is memory.json's (tools.gen_memory_budget), and the
stack arithmetic of the static bound follows the Thumb-2 instruction set (no emulator needed)."""

from __future__ import annotations

import pytest

from tests.mcu_harness import _pushed_bytes, over_bounds
from tools import gen_memory_budget


def test_readme_memory_table_is_generated_from_memory_json() -> None:
    assert gen_memory_budget.main(["--check"]) == 0, "run python -m tools.gen_memory_budget"


@pytest.mark.parametrize("port", gen_memory_budget.PORTS)
def test_the_recorded_figures_are_within_the_bounds_the_tests_hold_them_to(port: str) -> None:
    memory = gen_memory_budget.load()[port]
    assert memory["measured"], "nothing recorded: run python -m tools.gen_memory_budget"
    assert not over_bounds(memory["measured"], memory["bounds"])


def test_a_figure_above_its_bound_is_reported() -> None:
    assert over_bounds({"stack_high_water_bytes": 1025}, {"stack_high_water_bytes": 1024}) == {
        "stack_high_water_bytes": (1025, 1024)}
    assert over_bounds({"stack_high_water_bytes": 1024}, {"stack_high_water_bytes": 1024}) == {}


@pytest.mark.parametrize(("op", "args", "taken"), [
    ("push", "{r4, r5, r6, lr}", 16),  # four words
    ("push.w", "{r4, r5, r6, r7, r8, r9, sl, lr}", 32),
    ("stmdb", "sp!, {r4, r5, r6, r7, r8, r9, sl, lr}", 32),  # push's other spelling (libgcc's __udivmoddi4)
    ("stmdb", "r0!, {r4, r5}", 0),  # a store through another register: not the stack
    ("strd", "ip, lr, [sp, #-16]!", 16),  # pre-indexed with write-back (libgcc's __aeabi_ldivmod)
    ("str.w", "lr, [sp, #-4]!", 4),
    ("sub", "sp, #12", 12),
    ("sub.w", "sp, sp, #1024", 1024),
    ("subw", "sp, sp, #1060", 1060),
    ("vpush", "{d8-d9}", 16),  # two doublewords
    ("sub", "sp, r3", None),  # a run-time size: no static bound
    ("add", "sp, #16", 0),  # given back: not counted (an upper bound)
    ("subs", "r2, #64", 0),
])
def test_stack_taken_by_one_instruction(op: str, args: str, taken: int | None) -> None:
    assert _pushed_bytes(op, args) == taken
