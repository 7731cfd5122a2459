"""Generate mocks/config_types.py, the typed form of the simulator's KEYS table, so mypy checks every key.

    python -m tools.gen_mock_config          # rewrite mocks/config_types.py from mocks/config.py KEYS
    python -m tools.gen_mock_config --check  # exit 1 when it is out of date (a test runs this)

The KEYS table stays the one declaration (parsing, defaults, `mock --keys`, "did you mean"); this
file only spells it as a TypedDict, so a misspelt key or a wrong type in the simulator's code is a
type error instead of a KeyError at run time.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mocks.config import KEYS
from tools import generated

TARGET = Path(__file__).resolve().parent.parent / "mocks" / "config_types.py"


def render() -> str:
    """The module text for the KEYS table as it is now."""
    lines = ['"""The simulator\'s configuration as a TypedDict: generated from mocks/config.py KEYS; do not edit.',
             "",
             "Regenerate with `python -m tools.gen_mock_config`; tests/mocks/test_mock_config_types.py fails when it",
             "drifts.",
             '"""',
             "",
             # plain types, not postponed annotations: a TypedDict compiles each postponed one as a ForwardRef,
             # which for these 78 keys was 5 % of what `compass-bench info` costs beyond numpy (issue 28, start-up)
             "from typing import TypedDict",
             "",
             "",
             "class MockConfig(TypedDict):",
             '    """Every key of a simulated board\'s configuration, with its type (mocks.config.KEYS)."""',
             ""]
    for spec in KEYS:
        doc = spec.doc.replace("\n", " ")
        lines.append(f"    {spec.name}: {spec.kind.__name__}  # {doc}"[:120].rstrip())
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    return generated.run(argv, __doc__.splitlines()[0], {TARGET: render}, "tools.gen_mock_config")


if __name__ == "__main__":
    sys.exit(main())
