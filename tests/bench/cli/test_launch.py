"""A Ctrl-C while the command line is still loading ends as an interrupt: one line, exit 130."""

from __future__ import annotations

import builtins
import importlib
import sys

from bench.cli import launch
from bench.cli.app import COMMAND_MODULES, CommandParser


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


# What start-up loads (issue 28: --help within 3x a bare interpreter, info within 1.5x of importing numpy;
# benchmarks/startup.py measures the time). Checked as the modules a fresh interpreter holds afterwards.
_LOADED = ("import sys\nfrom bench.cli.launch import main\nsys.argv = ['compass-bench', *sys.argv[1:]]\n"
           "code = main()\nprint('\\n'.join(sorted(sys.modules)), file=sys.stderr)\nsys.exit(code)\n")
_WEB_AND_REPORTS = ("matplotlib", "starlette", "uvicorn", "psycopg", "sqlite3", "openhtf")
# the results store and the live run: the station's commands name the store's default URL in their help, no more
_STATION_STORE = ("bench.station.results", "bench.station.liverun")


def _modules_after(*argv: str) -> set[str]:
    import os
    import subprocess
    env = {k: v for k, v in os.environ.items() if k != "COMPASS_PORT"}
    done = subprocess.run([sys.executable, "-c", _LOADED, *argv], capture_output=True, text=True, env=env,
                          timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    return {line.split(".")[0] for line in done.stderr.splitlines()} | set(done.stderr.splitlines())


def test_help_loads_neither_numpy_nor_a_link_nor_the_web_stack() -> None:
    loaded = _modules_after("--help")
    assert not loaded & {"numpy", "serial", "mocks", "drivers.board", "firmware_protocol.messages",
                         "bench.station.limits", *_STATION_STORE, *_WEB_AND_REPORTS}, sorted(loaded)


def test_info_on_the_simulator_loads_no_plots_web_or_database() -> None:
    loaded = _modules_after("--port", "mock://", "info")
    assert "numpy" in loaded and "mocks.firmware" in loaded  # it did open the simulated board
    assert not loaded & {*_WEB_AND_REPORTS, *_STATION_STORE, "serial.rfc2217", "tomllib", "bench.procedures",
                         "bench.algorithms.fit"}, sorted(loaded)
    # nor the other commands' modules: info's own module alone builds its parser
    assert not loaded & (set(COMMAND_MODULES) - {"bench.cli.board_cmds"}), sorted(loaded)
    assert not loaded & {"shutil", "bz2", "lzma"}, sorted(loaded)  # argparse sized a formatter per argument


def test_each_command_module_adds_the_commands_the_table_names() -> None:
    import argparse

    for module, commands in COMMAND_MODULES.items():
        sub = argparse.ArgumentParser().add_subparsers(parser_class=CommandParser)
        importlib.import_module(module).register(sub, argparse.ArgumentParser(add_help=False))
        assert tuple(sub.choices) == commands, module
