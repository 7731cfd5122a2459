"""Help that teaches (issue 32): a line per command in `compass-bench --help`, a paragraph and examples
that parse in each command's own page, help text for every argument, and 'did you mean' for a mistyped
command, option, choice, URL scheme, stage or simulator key; a command's option before the command name."""

from __future__ import annotations

import argparse
import shlex

import pytest

from bench.cli import EXIT_USAGE, build_parser
from bench.cli.helptext import HELP
from tests.conftest import run_cli


def _commands(parser: argparse.ArgumentParser, prefix: str = "") -> dict[str, tuple[argparse.ArgumentParser, str]]:
    """Every command and nested action (station serve): its parser and its one-line summary."""
    found: dict[str, tuple[argparse.ArgumentParser, str]] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            summaries = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                found[prefix + name] = (sub, summaries.get(name) or "")
                found.update(_commands(sub, f"{prefix}{name} "))
    return found


COMMANDS = _commands(build_parser())


def test_every_command_is_listed_with_a_line_of_its_own(capsys) -> None:
    code, out, _ = run_cli(capsys, "--help")
    assert code == 0
    top = [name for name in COMMANDS if " " not in name]
    assert len(top) >= 20
    for name in top:
        summary = COMMANDS[name][1]
        assert len(summary.split()) >= 3, (name, summary)
        assert summary.split()[0] in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_command_page_has_a_paragraph_and_examples_that_parse(name: str, capsys) -> None:
    code, out, _ = run_cli(capsys, *name.split(), "--help")
    assert code == 0
    sub, _ = COMMANDS[name]
    assert sub.description and len(sub.description.split()) >= 20, f"{name}: no paragraph saying what it does"
    assert sub.description.split()[0] in out and "example" in out
    examples = HELP[name].examples
    assert examples
    for example in examples:
        argv = shlex.split(example)
        assert " ".join(argv[:len(name.split())]) == name, example
        assert f"compass-bench {example}" in out
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"the example 'compass-bench {example}' does not parse (exit {exc.code})")


def test_every_argument_has_help_text() -> None:
    missing = []
    for name, (sub, _) in COMMANDS.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            if not (action.help or "").strip() or action.help == argparse.SUPPRESS:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, f"arguments without help text: {missing}"


@pytest.mark.parametrize(("argv", "hint"), [
    (["headng"], "did you mean heading?"),
    (["--port", "mokc://", "info"], "did you mean mock://?"),
    (["--port", "mock://", "heading", "--cont", "3"], "did you mean --count?"),
    (["--port", "mock://", "capture", "--stage", "mok", "--csv", "{tmp}/x.csv"], "did you mean mock?"),
    (["--port", "mock://?profle=ideal", "info"], "did you mean profile?"),
    (["results", "--verdict", "PAS"], "did you mean PASS?"),
    (["station", "serve", "--stge", "mock"], "did you mean --stage?"),
], ids=["command", "scheme", "option", "stage", "mock key", "choice", "nested option"])
def test_a_typo_gets_a_suggestion(argv, hint, capsys, tmp_path) -> None:
    code, out, err = run_cli(capsys, *(a.replace("{tmp}", str(tmp_path)) for a in argv))
    assert code == EXIT_USAGE, (out, err)
    assert hint in err and err.count("\n") == 1 and "Traceback" not in err, err


def test_a_command_option_before_the_command_is_taken_as_the_command_s(capsys, tmp_path) -> None:
    csv = tmp_path / "turn.csv"
    code, out, err = run_cli(capsys, "--port", "mock://?profile=ideal", "--stage", "mock", "capture",
                             "--csv", str(csv), "--steps", "12")
    assert code == 0, err
    rows = [line for line in csv.read_text().splitlines() if line and not line.startswith("#")]
    assert len(rows) == 1 + 12  # the header and one row per turntable step


def test_a_command_option_before_a_command_that_lacks_it_names_the_commands_it_belongs_to(capsys) -> None:
    code, _, err = run_cli(capsys, "--port", "mock://", "--stage", "mock", "heading")
    assert code == EXIT_USAGE
    assert "--stage is an option of" in err and "capture" in err and "calibrate" in err and "not of heading" in err
    code, _, err = run_cli(capsys, "--port", "mock://", "heading", "--csv", "x.csv")
    assert code == EXIT_USAGE and "an option of" in err and "capture" in err and "not of heading" in err


@pytest.mark.parametrize(("stage", "hint"), [
    ("grb", "(did you mean grbl:PORT?)"),
    ("grbl", "(did you mean grbl:PORT?)"),
    ("grbl:", None),
    ("turbo", None),
], ids=["typo", "without its port", "empty port", "nothing close"])
def test_a_stage_hint_names_a_stage_that_would_be_right(stage, hint, capsys) -> None:
    code, _, err = run_cli(capsys, "calibrate", "--port", "mock://", "--stage", stage)
    assert code == EXIT_USAGE and err.count("\n") == 1, err
    if hint is None:
        assert "did you mean" not in err, err  # never 'grbl:' -> 'did you mean grbl?'
    else:
        assert hint in err, err


def test_stage_mock_on_a_port_that_is_not_the_simulator_suggests_nothing_it_already_says() -> None:
    from types import SimpleNamespace

    from bench.cli.context import UsageError, open_stage
    board = SimpleNamespace(endpoint=object(), port="/dev/pts/9")  # a pty to a simulator process
    with pytest.raises(UsageError) as caught:
        open_stage("mock", board)  # type: ignore[arg-type]
    assert "use it with --port mock://" in str(caught.value)
    assert "did you mean mock?" not in str(caught.value)
