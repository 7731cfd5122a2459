"""Robustness benchmark: the perturbation matrix (bench/algorithms/perturb.py), this tool and its peers side by side.

For each real capture in tests/data/third_party/ (3-D tumbles) and for a simulated 2-D level
turn, every case of the matrix is applied with several seeds and fitted by:

- ``ours``: bench.algorithms.fit (robust start, trimmed geometric fit, gates that refuse);
- ``sphere``: a plain least-squares sphere/circle, hard iron only (the ArduPilot-style fit);
- ``li_griffiths``: Li and Griffiths' ellipsoid-specific algebraic fit (as Magneto uses it),
  in 2-D the plain algebraic conic;
- ``plain_lm``: the same geometric Levenberg-Marquardt as ours from the algebraic start, with
  no outlier handling and no gates.

Each method is judged against its own fit of the clean capture: the hard-iron error is
|offset - clean offset| / clean field strength. For ours a refusal is counted (with its cause)
instead of an error; peers never refuse. The last part times ``compass-bench fit`` on the
12,000-row accelerometer + magnetometer capture end to end (CSV read, fit, gravity alignment,
JSON), in process and as a fresh process.

    python benchmarks/robustness.py [--seeds 10] [--write-doc]

The last line printed is one JSON object with every figure. ``--write-doc`` puts the table into
docs/accuracy.md between this benchmark's markers and touches nothing else of the file.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the command line runs (bench/cli/__init__.py)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _common import ROOT, write_doc_section  # noqa: E402

from bench.algorithms.fit import _algebraic_quadric, _sqrtm_spd, fit_ellipse, fit_ellipsoid, refine_geometric
from bench.algorithms.perturb import CASES_2D, CASES_3D, Reference, judge_case
from bench.algorithms.tilt import pitch_roll_deg

DATA = ROOT / "tests" / "data" / "third_party"
REAL = {"px4_mag_gauss.csv": None, "bazhin_mag_counts.csv": None, "ck_acc_mag_log.csv": (3, 4, 5)}
Peer = Callable[[np.ndarray], np.ndarray]  # readings -> hard-iron centre


def sphere_center(m: np.ndarray) -> np.ndarray:
    design = np.column_stack([2 * m, np.ones(len(m))])
    coef, *_ = np.linalg.lstsq(design, np.sum(m * m, axis=1), rcond=None)
    return coef[:-1]


def li_griffiths_center(m: np.ndarray) -> np.ndarray:
    """Li & Griffiths (2004) ellipsoid-specific least squares (k = 4); in 2-D the plain algebraic conic."""
    if m.shape[1] == 2:
        return _algebraic_quadric(m)[0]
    x, y, z = m.T
    d = np.array([x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    s = d @ d.T
    s11, s12, s21, s22 = s[:6, :6], s[:6, 6:], s[6:, :6], s[6:, 6:]
    c = np.zeros((6, 6))
    c[:3, :3] = np.array([[-1, 1, 1], [1, -1, 1], [1, 1, -1]]) / 2.0
    c[3:, 3:] = -np.eye(3) / 4.0  # inverse of the constraint matrix for k = 4
    e = c @ (s11 - s12 @ np.linalg.solve(s22, s21))
    w, v = np.linalg.eig(e)
    v1 = np.real(v[:, np.argmax(np.real(w))])
    if v1[0] < 0:
        v1 = -v1
    v2 = -np.linalg.solve(s22, s21 @ v1)
    q = np.array([[v1[0], v1[5], v1[4]], [v1[5], v1[1], v1[3]], [v1[4], v1[3], v1[2]]])
    return -np.linalg.solve(q, v2[:3])


def plain_lm_center(m: np.ndarray) -> np.ndarray:
    c, q = _algebraic_quadric(m)
    c, _, _ = refine_geometric(m, c, _sqrtm_spd(q))
    return c


PEERS: dict[str, Peer] = {"sphere": sphere_center, "li_griffiths": li_griffiths_center, "plain_lm": plain_lm_center}


def _peer_error(peer: Peer, clean: np.ndarray, strength: float, m: np.ndarray) -> float:
    try:
        with np.errstate(all="ignore"):
            c = peer(m)
        e = float(np.linalg.norm(c - clean) / strength)
        return e if math.isfinite(e) else math.inf
    except Exception:  # a peer that finds no ellipsoid at all: no answer, counted as infinitely wrong
        return math.inf


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None  # None: the peer found no ellipsoid


def _pct(x: float | None) -> str:
    return "no fit" if x is None else f"{x:.2f}"


def _row(capture: str, case, make, ref: Reference, fit, peer_refs: dict, seeds: int) -> dict:
    ours, causes, ok = [], [], 0
    peers: dict[str, list[float]] = {name: [] for name in PEERS}
    for seed in range(seeds):
        p = make(ref, np.random.default_rng(seed))
        v = judge_case(case, ref, lambda p=p: fit(p.m, p.headings))
        ok += v.ok
        if v.accepted:
            ours.append(v.hard_iron_error)
        else:
            causes.append(v.cause)
        for name, peer in PEERS.items():
            peers[name].append(_peer_error(peer, peer_refs[name], ref.strength, p.m))
    row = {"capture": capture, "case": case.name, "seeds": seeds, "ok": ok,
           "ours_accepted": len(ours), "ours_refused": dict(sorted({c: causes.count(c) for c in causes}.items())),
           "ours_max_hard_iron_pct": 100 * max(ours) if ours else None}
    for name, errors in peers.items():
        row[f"{name}_median_hard_iron_pct"] = _finite(100 * float(np.median(errors)))
        row[f"{name}_max_hard_iron_pct"] = _finite(100 * float(np.max(errors)))
    return row


def real_rows(seeds: int) -> list[dict]:
    rows = []
    for name, cols in REAL.items():
        m = np.loadtxt(DATA / name, delimiter=",", skiprows=1)
        m = m if cols is None else m[:, list(cols)]
        ref = Reference.from_fit(m, fit_ellipsoid(m))
        peer_refs = {k: peer(m) for k, peer in PEERS.items()}
        for case, make in CASES_3D:
            rows.append(_row(name, case, make, ref, lambda x, h: fit_ellipsoid(x), peer_refs, seeds))
    return rows


def simulated_rows(seeds: int) -> list[dict]:
    import serial

    import mocks
    from bench.procedures.measure import read_field
    from drivers import ManualClock, open_board

    mocks.register()
    url = "mock://?profile=worst&seed=3"
    clock = ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    board = open_board(url, clock=clock, serial_instance=port)
    sim = port.simulation
    psi = np.sort(np.random.default_rng(3).uniform(0, 360, 144))
    readings = []
    for p in psi:
        sim.set_runtime("heading_deg", float(p))
        readings.append(read_field(board).field_a_per_m)
    m = np.array(readings)[:, :2]
    ref = Reference.from_fit(m, fit_ellipse(m))
    peer_refs = {k: peer(m) for k, peer in PEERS.items()}
    return [_row("simulated level turn (worst board)", case, make, ref, lambda x, h: fit_ellipse(x), peer_refs,
                 seeds) for case, make in CASES_2D]


def timing() -> dict:
    """compass-bench fit on the 12,000-row capture (x, y, z and pitch/roll from its accelerometer)."""
    raw = np.loadtxt(DATA / "ck_acc_mag_log.csv", delimiter=",", skiprows=1)
    pitch, roll = pitch_roll_deg(raw[:, :3])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ck.csv"
        lines = ["# unit: G", "x,y,z,pitch_deg,roll_deg"]
        lines += [",".join(repr(float(x)) for x in (*b, p, r)) for b, p, r in zip(raw[:, 3:], pitch, roll, strict=True)]
        path.write_text("\n".join(lines) + "\n")
        from bench.cli import main
        best = cpu = math.inf
        for _ in range(5):
            start, start_cpu = time.perf_counter(), time.process_time()
            with contextlib.redirect_stdout(io.StringIO()) as out:
                code = main(["fit", str(path), "--json"])
            best = min(best, time.perf_counter() - start)
            cpu = min(cpu, time.process_time() - start_cpu)  # CPU seconds: what a machine to itself would take
        assert code == 0
        record = json.loads(out.getvalue())
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "bench.cli", "fit", str(path), "--json"], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        process = time.perf_counter() - start
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import bench.cli"], check=True, cwd=ROOT)
        startup = time.perf_counter() - t0
    m = raw[:, 3:]
    ours_s, plain_s = math.inf, math.inf
    for _ in range(5):  # the same machine at the same moment: the ratio holds however loaded it is
        t0 = time.perf_counter()
        fit_ellipsoid(m)
        ours_s = min(ours_s, time.perf_counter() - t0)
        t0 = time.perf_counter()
        plain_lm_center(m)
        plain_s = min(plain_s, time.perf_counter() - t0)
    return {"rows": len(raw), "model": record["model"], "in_process_s": best, "in_process_cpu_s": cpu,
            "process_s": process,
            "fit_ellipsoid_s": ours_s, "plain_lm_s": plain_s, "ratio_fit_to_plain_lm": ours_s / plain_s,
            "interpreter_and_imports_s": startup, "n_excluded": record["report"]["n_excluded"]}


def _table(rows: list[dict]) -> str:
    head = ("| capture | case | ours: ok / seeds | ours: refused (cause) | ours: max HI % | sphere HI % (median) "
            "| Li–Griffiths HI % | plain LM HI % |")
    out = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        refused = ", ".join(f"{c} {n}" for c, n in r["ours_refused"].items()) or "-"
        ours = "-" if r["ours_max_hard_iron_pct"] is None else f"{r['ours_max_hard_iron_pct']:.2f}"
        out.append(f"| {r['capture']} | {r['case']} | {r['ok']} / {r['seeds']} | {refused} | {ours} | "
                   f"{_pct(r['sphere_median_hard_iron_pct'])} | {_pct(r['li_griffiths_median_hard_iron_pct'])} | "
                   f"{_pct(r['plain_lm_median_hard_iron_pct'])} |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--write-doc", action="store_true",
                        help="replace this benchmark's table in docs/accuracy.md (its marked section only)")
    args = parser.parse_args()
    rows = real_rows(args.seeds) + simulated_rows(args.seeds)
    print(_table(rows))
    if args.write_doc:
        write_doc_section(ROOT / "docs" / "accuracy.md", "robustness.py", _table(rows))
    t = timing()
    outliers5 = [r for r in rows if r["case"] == "outliers 5 %"]
    summary = {
        "all_ok": all(r["ok"] == r["seeds"] for r in rows),
        "ours_max_hard_iron_pct_5pct_outliers": max(r["ours_max_hard_iron_pct"] or 0.0 for r in outliers5),
        **{f"{k}_median_hard_iron_pct_5pct_outliers": [r[f"{k}_median_hard_iron_pct"] for r in outliers5]
           for k in PEERS},
        "fit_12000_rows": t,
        "rows": rows,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
