"""Calibration fit time against the number of points (ellipsoid, algebraic then geometric).

    python benchmarks/fit.py
"""

from __future__ import annotations

import json
import time

import numpy as np
from _common import ROOT  # noqa: F401  (puts the project on the path)

from bench.algorithms.fit import fit_ellipse, fit_ellipsoid


def points(n: int, dims: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, dims))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.eye(dims) + 0.05 * np.triu(rng.normal(size=(dims, dims)))
    return 48.0 * u @ w.T + rng.normal(0, 0.05, (n, dims)) + np.arange(1, dims + 1) * 3.0


def main() -> None:
    rows = []
    for n in (1_000, 3_000, 10_000, 30_000, 100_000):
        for dims, fit in ((3, fit_ellipsoid), (2, fit_ellipse)):
            v = points(n, dims)
            best = float("inf")
            for _ in range(3):
                start = time.perf_counter()
                fit(v)
                best = min(best, time.perf_counter() - start)
            rows.append({"points": n, "dims": dims, "seconds": best, "us_per_point": best / n * 1e6})
    per = {(r["points"], r["dims"]): r["us_per_point"] for r in rows}
    print(json.dumps({"rows": rows,
                      "ratio_per_point_100k_to_10k_3d": per[(100_000, 3)] / per[(10_000, 3)],
                      "seconds_100k_3d": next(r["seconds"] for r in rows
                                              if r["points"] == 100_000 and r["dims"] == 3)}))


if __name__ == "__main__":
    main()
