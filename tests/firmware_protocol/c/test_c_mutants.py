"""Mutation testing of the checker on the C firmware (issue 30): each bug planted in board.c behind
EXTRA_CFLAGS=-DKMZ_MUTANT_<NAME> (compiled out of every real build) is caught by the conformance checks
naming the rule it breaks (mocks/mutants.py holds the same bugs for the simulator, with their rules)."""

from __future__ import annotations

import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from bench.integrations.conformance import load_transcripts, run_conformance
from drivers.board import open_board
from mocks.mutants import MUTANTS
from tests.firmware_protocol.c.test_c_firmware import ROOT

C = ROOT / "firmware_protocol" / "c"
C_MUTANTS = ("retry_executed_again", "dac_code_unchecked", "read_raw_averaging_first", "flip_stream_ends_set",
             "cal_read_open_write", "unknown_type_dropped")
FLAGS = ("-std=c99", "-O1", "-Wall", "-Wextra", "-Wpedantic", "-Wshadow", "-Wconversion", "-Werror")


SOURCES = sorted((C / "src").glob("*.c")) + [C / "host" / "sim_hal.c", C / "ports" / "common" / "flash_model.c",
                                             C / "host" / "sim_board.c"]  # the CMake build's sources
INCLUDES = ("-I", str(C / "include"), "-I", str(C / "host"), "-I", str(C / "ports" / "common"))


def _cc(*args: str) -> None:
    subprocess.run([shutil.which("cc") or "gcc", *FLAGS, *INCLUDES, *args], check=True, capture_output=True, text=True)


def _shared_objects(out: Path, pool: ThreadPoolExecutor) -> tuple[list[Path], list[Path]]:
    """(the sources a KMZ_MUTANT_ macro appears in, compiled per program; the others' objects, compiled once here:
    no -DKMZ_MUTANT_ can change them)."""
    planted = [src for src in SOURCES if "KMZ_MUTANT_" in src.read_text()]
    (out / "shared").mkdir()
    objects = {src: out / "shared" / f"{src.parent.name}_{src.stem}.o" for src in SOURCES if src not in planted}
    list(pool.map(lambda item: _cc("-c", str(item[0]), "-o", str(item[1])), objects.items()))
    return planted, list(objects.values())


def _build(out: Path, mutant: str | None, planted: list[Path], objects: list[Path]) -> Path:
    """kmz_sim_board, with EXTRA_CFLAGS=-DKMZ_MUTANT_<NAME> when a mutant is given."""
    extra = [f"-DKMZ_MUTANT_{mutant.upper()}"] if mutant else []
    program = out / f"kmz_sim_board_{mutant or 'clean'}"
    _cc(*extra, *map(str, planted), *map(str, objects), "-lm", "-o", str(program))
    return program


@pytest.fixture(scope="module")
def programs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if not (shutil.which("cc") or shutil.which("gcc")):
        why = "the C mutants need a C compiler (gcc); none is on PATH (apt-get install gcc)"
        if os.environ.get("CI"):
            pytest.fail(why)  # CI has one (.ci/run builds the C firmware): a missing compiler there is a failure
        pytest.skip(why)
    out = tmp_path_factory.mktemp("c-mutants")
    names: list[str | None] = [None, *C_MUTANTS]
    with ThreadPoolExecutor(2) as pool:
        planted, objects = _shared_objects(out, pool)
        built = list(pool.map(lambda n: _build(out, n, planted, objects), names))
    return {n or "clean": p for n, p in zip(names, built)}


def _results(program: Path, rule: str) -> dict[str, str]:
    checks = [t for t in load_transcripts() if rule in t.get("rules", ())]
    proc = subprocess.Popen([str(program)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    try:
        with open_board(port) as board:
            return {r.check: r.result for r in run_conformance(board, destructive=True, transcripts=checks)}
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize("name", C_MUTANTS)
def test_the_checker_catches_the_bug_planted_in_the_c_firmware(programs: dict[str, Path], name: str) -> None:
    rule = MUTANTS[name].rule
    clean = _results(programs["clean"], rule)
    assert "PASS" in clean.values() and "FAIL" not in clean.values(), clean
    caught = _results(programs[name], rule)
    assert "FAIL" in caught.values(), f"KMZ_MUTANT_{name.upper()} breaks {rule} and no check failed: {caught}"


def test_a_real_build_holds_no_mutant() -> None:
    """Every planted bug sits behind its own KMZ_MUTANT_ macro; the CMake build and the ports define none."""
    source = (C / "src" / "board.c").read_text()
    for name in C_MUTANTS:
        assert f"KMZ_MUTANT_{name.upper()}" in source
    for build_file in [C / "CMakeLists.txt", *(C / "ports").glob("*/Makefile")]:
        assert "KMZ_MUTANT_" not in build_file.read_text().replace("-DKMZ_MUTANT_<NAME>", "")
