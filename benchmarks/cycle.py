"""Cycle time of the station: the host's overhead over the physical minimum, and 4 fixtures against 1.

Each fixture is a separate simulator process (`compass-bench mock --pty --grbl`) whose board
and turntable keep realistic timing: ADC conversions, flip settling, a turntable with a
speed and an acceleration, and mechanical settling after each move. The physical minimum
of a run is the time those force: the board's working time and the turntable's motion,
as the simulators count them, plus the settling the station waits. The host's overhead
is the rest of the wall-clock time.

    python benchmarks/cycle.py [--boards 1] [--speed 90] [--accel 180]

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.cli import main as cli_main  # noqa: E402

SETTLE_S = 0.05
BOARD = "mock://?profile=typical&seed={seed}&conversion_time_us=500&flip_settle_us=100"


def _control(address: str, line: str) -> str:
    host, port = address.split(":")
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(line.encode() + b"\n")
        return s.makefile().readline().strip()


def _start(seed: int, speed: float, accel: float) -> tuple[subprocess.Popen, str, str, str]:
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", "--pty", "--grbl", "--grbl-speed", str(speed),
                             "--grbl-accel", str(accel), BOARD.format(seed=seed)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    control = proc.stdout.readline().strip().split(" ", 1)[1]
    grbl = proc.stdout.readline().strip().split(" ", 1)[1]
    return proc, port, control, grbl


def scenario(fixtures: int, speed: float, accel: float, workdir: Path) -> dict:
    procs = [_start(seed, speed, accel) for seed in range(1, fixtures + 1)]
    try:
        argv = ["calibrate", "--db", f"sqlite:///{workdir / f'cycle-{fixtures}.sqlite'}", "--out",
                str(workdir / f"reports-{fixtures}"), "--stage-settle", str(SETTLE_S), "--json"]
        for _, port, _, grbl in procs:
            argv += ["--fixture", f"{port}=grbl:{grbl}"]
        sink = io.StringIO()
        start = time.monotonic()
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(io.StringIO()):
            code = cli_main(argv)
        wall = time.monotonic() - start
        verdicts = [json.loads(line)["verdict"] for line in sink.getvalue().splitlines() if line.startswith("{")]
        minima = []
        for _, _, control, _ in procs:
            stats = json.loads(_control(control, "stats")[3:])
            moves = 2 + 36 + 8 + 1  # self-test at 0 and 90, the capture, the verification, home
            minima.append(stats["board_work_s"] + stats["turntable_motion_s"] + moves * SETTLE_S)
    finally:
        for proc, *_ in procs:
            proc.terminate()
            proc.wait(timeout=10)
    return {"fixtures": fixtures, "exit_code": code, "verdicts": verdicts, "wall_s": wall,
            "physical_minimum_s": max(minima), "overhead_s": wall - max(minima),
            "overhead_ratio": (wall - max(minima)) / max(minima)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=90.0, help="turntable speed, deg/s")
    parser.add_argument("--accel", type=float, default=180.0, help="turntable acceleration, deg/s^2")
    args = parser.parse_args()
    with contextlib.redirect_stdout(io.StringIO()):
        cli_main(["budget", "--offset-pct", "1"])  # warm the imports outside the timing
    import matplotlib.pyplot  # noqa: F401  (the reports' plots)
    with tempfile.TemporaryDirectory() as tmp:
        one = scenario(1, args.speed, args.accel, Path(tmp))
        print(f"1 fixture: {one['wall_s']:.2f} s wall, {one['physical_minimum_s']:.2f} s physical minimum, "
              f"overhead {one['overhead_ratio']:.1%}", file=sys.stderr)
        four = scenario(4, args.speed, args.accel, Path(tmp))
        print(f"4 fixtures: {four['wall_s']:.2f} s wall", file=sys.stderr)
    result = {"one_fixture": one, "four_fixtures": four,
              "host_overhead_ratio": one["overhead_ratio"],
              "throughput_4_vs_1": (4 / four["wall_s"]) / (1 / one["wall_s"])}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
