"""Write the flag tables of docs/cli.md from the parser, so the page and the program cannot drift apart.

    python -m tools.gen_cli_doc          # rewrite the generated blocks in docs/cli.md
    python -m tools.gen_cli_doc --check  # exit 1 if docs/cli.md is not what the parser says

Only the blocks between ``<!-- flags:COMMAND -->`` and ``<!-- /flags -->`` are generated; everything
else in the page (what each command does, its JSON keys) is written by hand. A command that has no
block yet gets one appended at the end of the page, under its own heading.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from bench.cli import build_parser
from tools import generated

DOC = Path(__file__).resolve().parent.parent / "docs" / "cli.md"
COMMON = ("--port", "--json", "--timeout", "-h", "--help")


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # argparse has no public accessor for its subparsers
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def flag_table(sub: argparse.ArgumentParser) -> str:
    """The markdown table of one command's own arguments (the common --port/--json/--timeout apart)."""
    rows = ["| argument | default | meaning |", "|---|---|---|"]
    for action in sub._actions:
        if any(opt in COMMON for opt in action.option_strings):
            continue
        if action.option_strings:
            name = ", ".join(f"`{o}`" for o in action.option_strings)
            if action.nargs != 0 and action.metavar is not None:
                name += f" `{action.metavar}`"
        else:
            name = f"`{action.metavar or action.dest.upper()}`"
        if action.choices:
            name += " (" + ", ".join(str(c) for c in action.choices) + ")"
        default = action.default
        shown = "" if default in (None, False, argparse.SUPPRESS) or action.nargs == 0 else f"`{default}`"
        if action.required:
            shown = "required"
        rows.append(f"| {name} | {_cell(shown)} | {_cell((action.help or '').replace('%%', '%'))} |")
    return "\n".join(rows) if len(rows) > 2 else "No arguments of its own."


def render(text: str) -> str:
    """docs/cli.md with every generated block rewritten from the parser."""
    commands = _subcommands(build_parser())
    for name, sub in list(commands.items()):  # a command with actions of its own (station serve): each its table
        commands.update({f"{name} {verb}": action for verb, action in _subcommands(sub).items()})
    for name, sub in commands.items():
        block = f"<!-- flags:{name} -->\n{flag_table(sub)}\n<!-- /flags -->"
        pattern = re.compile(rf"<!-- flags:{re.escape(name)} -->\n.*?<!-- /flags -->", re.S)
        if pattern.search(text):
            text = pattern.sub(block.replace("\\", "\\\\"), text)
        else:
            text = text.rstrip("\n") + f"\n\n## `{name}`\n\n{sub.description or sub.format_usage().strip()}\n\n" \
                                       f"{block}\n\nJSON keys: (to be written)\n"
    return text


def main(argv: list[str] | None = None) -> int:
    return generated.run(argv, __doc__.splitlines()[0], {DOC: lambda: render(DOC.read_text(encoding="utf-8"))},
                         "tools.gen_cli_doc")


if __name__ == "__main__":
    sys.exit(main())
