"""docs/cli.md is the one place for every command's flags and JSON keys: hold it to the program."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from bench.cli import main
from tools import gen_cli_doc

DOC = Path(__file__).resolve().parents[3] / "docs" / "cli.md"
PORT = "mock://?profile=typical&seed=1"


def _section(command: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    match = re.search(rf"^## `{re.escape(command)}`\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, f"docs/cli.md has no section for {command!r}"
    return match.group(1)


def _json_objects(capsys: pytest.CaptureFixture[str], argv: list[str]) -> list[dict[str, object]]:
    assert main(argv) == 0, argv
    return [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]


def test_flag_tables_are_what_the_parser_says() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert gen_cli_doc.render(text) == text, "docs/cli.md is out of date: run python -m tools.gen_cli_doc"


def test_every_command_has_its_section() -> None:
    for name in gen_cli_doc._subcommands(gen_cli_doc.build_parser()):
        assert "(to be written)" not in _section(name), f"describe {name}'s JSON keys in docs/cli.md"


def test_a_flag_missing_from_the_page_is_caught() -> None:
    # the check itself can fail: drop one row and the page no longer renders to itself
    text = DOC.read_text(encoding="utf-8")
    broken = text.replace("| `--raw` |", "| `--rawx` |", 1)
    assert broken != text and gen_cli_doc.render(broken) != broken


def _assert_documented(command: str, objects: list[dict[str, object]]) -> None:
    section = _section(command)
    assert objects, f"{command} printed no JSON"
    for obj in objects:
        for key in obj:
            assert f"`{key}`" in section, f"docs/cli.md, section {command}: JSON key `{key}` is not listed"


@pytest.mark.parametrize("argv", [
    ["info"], ["read"], ["read", "--no-flip"], ["heading", "--count", "2"], ["stream", "--seconds", "0.2"],
    ["cal", "show"],
])
def test_board_commands_print_only_documented_keys(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    _assert_documented(argv[0], _json_objects(capsys, [*argv, "--port", PORT, "--json"]))


def test_offline_commands_print_only_documented_keys(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    csv = str(tmp_path / "turn.csv")
    _assert_documented("capture", _json_objects(capsys, ["capture", "--stage", "mock", "--csv", csv, "--port", PORT,
                                                         "--json"]))
    _assert_documented("fit", _json_objects(capsys, ["fit", csv, "--json"]))
    cal = str(tmp_path / "cal.json")
    assert main(["fit", csv, "--out", cal]) == 0
    capsys.readouterr()
    _assert_documented("apply", _json_objects(capsys, ["apply", csv, "--cal", cal, "--json"]))
    _assert_documented("budget", _json_objects(capsys, ["budget", "--ds-pct", "1", "--json"]))
    _assert_documented("declination", _json_objects(capsys, ["declination", "--lat", "52", "--lon", "5",
                                                             "--date", "2026-01-01", "--json"]))
    _assert_documented("mock", _json_objects(capsys, ["mock", "--describe", PORT, "--json"]))
