"""A wheel of the project holds every module and data file the installed tool needs.

The suite runs on an editable install, which reads the source tree and so never shows a package
or data file the build leaves out; a user who installs the wheel would get an ImportError (or a
missing limits file) at the first command. Built once here through the build backend's PEP 517 hook, without
network or build isolation.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _source_files() -> set[str]:
    """What the tool loads at run time: every module and the data its code opens, from the tree itself."""
    wanted: set[str] = set()
    for top in ("bench", "drivers", "firmware_protocol", "mocks"):
        for path in (ROOT / top).rglob("*"):
            rel = path.relative_to(ROOT).as_posix()
            if "__pycache__" in rel or "/c/" in rel or not path.is_file():
                continue  # the C firmware is built from the repository, not installed
            if path.suffix in {".py", ".toml", ".json"} or "/web/static/" in rel or rel.endswith("PROTOCOL.md"):
                wanted.add(rel)
    return wanted


def _clean_copy(into: Path) -> Path:
    """The tracked sources in a fresh folder: an in-tree build/ left by an earlier build would hide a gap."""
    source = into / "src"
    ignore = shutil.ignore_patterns("__pycache__", "build", "*.egg-info", ".*")
    for top in ("bench", "drivers", "firmware_protocol", "mocks"):
        shutil.copytree(ROOT / top, source / top, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    return source


# PEP 517's build_wheel hook of the backend pyproject.toml names, called in a fresh process in the source tree, as a
# frontend (pip wheel, python -m build) calls it; the same backend and configuration, without pip's start-up and its
# three hook processes (the test's children's CPU 6.8 -> 2.1 s, its wall time 15.6 -> 6.2 s at load 9-11)
BUILD_WHEEL = """import importlib, sys, tomllib
backend = tomllib.load(open("pyproject.toml", "rb"))["build-system"]["build-backend"]
module, _, attr = backend.partition(":")
hooks = importlib.import_module(module)
for name in filter(None, attr.split(".")):
    hooks = getattr(hooks, name)
print(hooks.build_wheel(sys.argv[1]))
"""


def test_the_wheel_holds_every_module_and_data_file(tmp_path: Path) -> None:
    source, out = _clean_copy(tmp_path), tmp_path / "dist"
    out.mkdir()
    build = subprocess.run([sys.executable, "-c", BUILD_WHEEL, str(out)], cwd=source, capture_output=True, text=True,
                           timeout=300)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = out.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    wanted = _source_files()
    # the check sees them
    assert {"bench/cli/app.py", "bench/web/__init__.py", "bench/station/limits_data/default.toml"} <= wanted
    missing = sorted(wanted - names)
    assert not missing, f"the wheel leaves out {len(missing)} files, e.g. {missing[:5]}"
