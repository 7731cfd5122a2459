"""Start-up cost of the command line, side by side with the interpreter's own (issue 28, item 8).

    python benchmarks/startup.py [--runs 15]

Four commands run in turn, round after round, so that a busy machine slows each of them alike:
``python -c pass``, ``python -c "import numpy"``, ``compass-bench --help`` and ``compass-bench --port
mock:// info`` (the simulator). The figures are the medians of the wall times; the line printed is

    {"help_over_python": ..., "info_over_numpy": ..., ...}

with the targets beside them: --help within 3x a bare interpreter, info within 1.5x of importing numpy
(the issue's figures are wall times on a quiet machine; the CPU ratios and the load average beside them
say how far a busy machine moved the wall times).
The same interpreter runs all four (the installed ``compass-bench`` script beside it, or ``-m bench.cli``
when it is not installed as a script).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HELP_TARGET = 3.0
INFO_TARGET = 1.5


def compass_bench() -> tuple[list[str], str]:
    """How to run the command line: the console script beside this interpreter, else ``-m bench.cli``."""
    script = Path(sys.executable).with_name("compass-bench")
    if script.is_file():
        return [str(script)], "compass-bench"
    return [sys.executable, "-m", "bench.cli"], "python -m bench.cli"


def timed_s(argv: list[str], env: dict[str, str]) -> tuple[float, float]:
    """One run's wall time and CPU time (user + system); a command that fails is an error, not a figure."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, check=False)
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"startup: {' '.join(argv)} exited {done.returncode}: "
                         f"{done.stderr.decode(errors='replace').strip()[-300:]}")
    return elapsed, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=15, help="rounds of the four commands (default 15)")
    args = parser.parse_args()
    if args.runs < 1:
        parser.error(f"--runs {args.runs}: must be 1 or more")
    cli, how = compass_bench()
    # no $COMPASS_PORT in the way; bytecode cached as an installed package has it (pip compiles at install),
    # not compiled from source on every run where the shell says PYTHONDONTWRITEBYTECODE
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPASS_") and k != "PYTHONDONTWRITEBYTECODE"}
    commands = {
        "python": [sys.executable, "-c", "pass"],
        "numpy": [sys.executable, "-c", "import numpy"],
        "help": [*cli, "--help"],
        "info": [*cli, "--port", "mock://", "info"],
    }
    for argv in commands.values():  # warm the file cache and write the bytecode once, uncounted
        timed_s(argv, env)
    wall: dict[str, list[float]] = {name: [] for name in commands}
    cpu: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.runs):
        for name, argv in commands.items():
            w, c = timed_s(argv, env)
            wall[name].append(w)
            cpu[name].append(c)
    median_ms = {name: statistics.median(values) * 1e3 for name, values in wall.items()}
    cpu_ms = {name: statistics.median(values) * 1e3 for name, values in cpu.items()}
    help_ratio = median_ms["help"] / median_ms["python"]
    info_ratio = median_ms["info"] / median_ms["numpy"]
    print(json.dumps({
        "help_over_python": round(help_ratio, 2), "help_target": HELP_TARGET, "help_meets": help_ratio <= HELP_TARGET,
        "info_over_numpy": round(info_ratio, 2), "info_target": INFO_TARGET, "info_meets": info_ratio <= INFO_TARGET,
        "median_ms": {name: round(value, 1) for name, value in median_ms.items()},
        # CPU time too: on a busy machine the wall times wait for a core, and the CPU ratios say what the code costs
        "cpu_help_over_python": round(cpu_ms["help"] / cpu_ms["python"], 2),
        "cpu_info_over_numpy": round(cpu_ms["info"] / cpu_ms["numpy"], 2),
        "cpu_median_ms": {name: round(value, 1) for name, value in cpu_ms.items()},
        "load_1min": round(os.getloadavg()[0], 1), "cores": os.cpu_count(),
        "runs": args.runs, "command": how,
    }))


if __name__ == "__main__":
    main()
