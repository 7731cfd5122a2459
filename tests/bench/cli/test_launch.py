"""A Ctrl-C while the command line is still loading ends as an interrupt: one line, exit 130."""

from __future__ import annotations

import builtins
import sys

from bench.cli import launch


def test_an_interrupt_while_loading_is_one_line_and_exit_130(monkeypatch, capsys) -> None:
    real_import = builtins.__import__

    def interrupted_import(name, *args, **kwargs):
        if name == "bench.cli.app":
            raise KeyboardInterrupt  # what SIGINT does in the middle of an import
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", interrupted_import)
    assert launch.main() == 130  # 128 + SIGINT, as a shell reports an interrupted program
    err = capsys.readouterr().err.strip()
    assert err == "compass-bench: interrupted while starting; no board was opened"
    assert "Traceback" not in err


def test_the_entry_point_runs_the_command_line(capsys, monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", ["compass-bench", "--port", "mock://", "info", "--json"])
    assert launch.main() == 0
    assert '"serial_number": "SIM-00000001"' in capsys.readouterr().out  # the simulator's first serial


def test_the_installed_script_is_the_launcher() -> None:
    from importlib.metadata import entry_points

    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "compass-bench"]
    assert script.value == "bench.cli.launch:main", "reinstall the project: pip install -e ."
