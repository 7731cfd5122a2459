"""Fit speed as ratios measured in the same run (issue 31, item 6), printed as one JSON line.

    python benchmarks/fit_speed.py [--repeats 7] [--instructions]

- ``ratio_fit_process_to_numpy_import``: ``compass-bench fit`` of the 12,000-row accelerometer +
  magnetometer capture (tests/data/third_party/ck_acc_mag_log.csv, as published: read, robust fit,
  gravity alignment, JSON) in a fresh process, against a fresh ``python -c "import numpy"``; target 2.
- ``ratio_robust_to_algebraic_100k``: the robust ellipsoid fit (``fit_ellipsoid``: robust start, trimming,
  geometric refinement, every gate) of 100,000 rows against Li and Griffiths' algebraic least-squares
  ellipsoid (the general quadric with the ellipsoid constraint, benchmarks/robustness.py) of the same
  rows; target 5.

Each figure is the best of ``--repeats`` runs (the robust ratio's, of five times as many), the two
sides of a ratio interleaved so that both see the same load on the machine; each ratio is given in
wall time and in CPU time (``_cpu``: what the machine to itself would take, for a machine shared with
other work). ``--instructions`` adds each ratio in
instructions executed (``_instructions``, valgrind's callgrind: the same however loaded the machine;
the robust fit's per call, from runs of 0 and 3 calls after a first of each side).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# one BLAS thread, as the command line runs numpy (bench/cli/__init__.py): set before numpy loads
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

from _common import ROOT, instructions  # noqa: E402
from fit import points  # noqa: E402
from robustness import li_griffiths_center  # noqa: E402

from bench.algorithms.fit import fit_ellipsoid  # noqa: E402

CK = ROOT / "tests" / "data" / "third_party" / "ck_acc_mag_log.csv"
ROBUST_REPEATS = 5  # the robust ratio's calls take milliseconds: five times --repeats of them, for the best to
# be a run no other process cut into on a shared machine


def _process_s(argv: list[str], cache: str) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one fresh process, its modules' bytecode cached in ``cache`` as an
    installed program's is (PYTHONDONTWRITEBYTECODE, where set, would compile this project's modules from
    source in every run while numpy's come compiled with it)."""
    env = _env(cache)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def process_ratio(repeats: int) -> dict:
    numpy_s = fit_s = numpy_cpu = fit_cpu = float("inf")
    fit = [sys.executable, "-m", "bench.cli", "fit", str(CK), "--json"]
    numpy = [sys.executable, "-c", "import numpy"]
    with tempfile.TemporaryDirectory() as cache:
        _process_s(numpy, cache)  # the first runs write the bytecode cache
        _process_s(fit, cache)
        for _ in range(repeats):
            wall, cpu = _process_s(numpy, cache)
            numpy_s, numpy_cpu = min(numpy_s, wall), min(numpy_cpu, cpu)
            wall, cpu = _process_s(fit, cache)
            fit_s, fit_cpu = min(fit_s, wall), min(fit_cpu, cpu)
    return {"numpy_import_process_s": numpy_s, "fit_12000_rows_process_s": fit_s,
            "ratio_fit_process_to_numpy_import": fit_s / numpy_s,
            "numpy_import_process_cpu_s": numpy_cpu, "fit_12000_rows_process_cpu_s": fit_cpu,
            "ratio_cpu": fit_cpu / numpy_cpu, "target": 2.0}


def _env(cache: str) -> dict[str, str]:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "PYTHONPYCACHEPREFIX": cache}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def instruction_ratios() -> dict:
    """Both ratios in instructions executed (None where valgrind is missing)."""
    fit = [sys.executable, "-m", "bench.cli", "fit", str(CK), "--json"]
    numpy = [sys.executable, "-c", "import numpy"]
    one = [sys.executable, str(Path(__file__).resolve()), "--calls"]
    with tempfile.TemporaryDirectory() as cache:
        env = _env(cache)
        for argv in (fit, numpy, [*one, "algebraic", "0"]):  # the bytecode cache first, as an installed program's
            subprocess.run(argv, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, env=env)
        counts = {"numpy": instructions(numpy, env), "fit": instructions(fit, env)}
        for side in ("algebraic", "robust"):
            for calls in ("0", "3"):
                counts[f"{side}_{calls}"] = instructions([*one, side, calls], env)
    if any(v is None for v in counts.values()):
        return {"instructions": None}
    per = {side: (counts[f"{side}_3"] - counts[f"{side}_0"]) / 3 for side in ("algebraic", "robust")}
    return {"numpy_import_process": counts["numpy"], "fit_12000_rows_process": counts["fit"],
            "ratio_fit_process_to_numpy_import": counts["fit"] / counts["numpy"],
            "li_griffiths_per_call": per["algebraic"], "robust_fit_per_call": per["robust"],
            "ratio_robust_to_algebraic_100k": per["robust"] / per["algebraic"]}


def _calls(side: str, calls: int, n: int = 100_000) -> None:
    """One side of the robust ratio, a first call then ``calls`` more (for counting instructions)."""
    v = points(n, 3)
    fn = (lambda: li_griffiths_center(v)) if side == "algebraic" else (lambda: fit_ellipsoid(v))
    for _ in range(1 + calls):
        fn()


def _best(fn: Callable[[], object], clock: Callable[[], float], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best


def robust_ratio(repeats: int, n: int = 100_000) -> dict:
    v = points(n, 3)
    out: dict = {"rows": n, "target": 5.0}
    for label, clock in (("", time.perf_counter), ("_cpu", time.process_time)):
        algebraic_s = robust_s = float("inf")
        for _ in range(repeats):  # interleaved: both sides see the same load
            algebraic_s = min(algebraic_s, _best(lambda: li_griffiths_center(v), clock, 1))
            robust_s = min(robust_s, _best(lambda: fit_ellipsoid(v), clock, 1))
        out.update({f"robust_fit{label}_s": robust_s, f"li_griffiths{label}_s": algebraic_s,
                    f"ratio{label}": robust_s / algebraic_s})
    out["ratio_robust_to_algebraic_100k"] = out["ratio"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="runs per figure; the best is kept")
    parser.add_argument("--instructions", action="store_true",
                        help="also each ratio in instructions executed (valgrind's callgrind; some minutes)")
    parser.add_argument("--calls", nargs=2, metavar=("SIDE", "N"), help=argparse.SUPPRESS)  # one counted run
    args = parser.parse_args()
    if args.calls:
        _calls(args.calls[0], int(args.calls[1]))
        return
    load_before = os.getloadavg()[0]
    process = process_ratio(args.repeats)
    robust = robust_ratio(args.repeats * ROBUST_REPEATS)
    out = {"ratio_fit_process_to_numpy_import": process["ratio_fit_process_to_numpy_import"],
           "ratio_fit_process_to_numpy_import_cpu": process["ratio_cpu"],
           "ratio_robust_to_algebraic_100k": robust["ratio_robust_to_algebraic_100k"],
           "ratio_robust_to_algebraic_100k_cpu": robust["ratio_cpu"],
           "process": process, "robust": robust,
           "load_average_1min": os.getloadavg()[0], "load_average_1min_at_start": load_before}
    if args.instructions:
        counted = instruction_ratios()
        out["instructions"] = counted
        out["ratio_fit_process_to_numpy_import_instructions"] = counted.get("ratio_fit_process_to_numpy_import")
        out["ratio_robust_to_algebraic_100k_instructions"] = counted.get("ratio_robust_to_algebraic_100k")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
