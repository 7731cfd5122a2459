"""The accuracy benchmark's claims on a small sample of worst-profile boards (the full run is
benchmarks/accuracy.py with 200): statistics against the noise floor, never timings."""

from __future__ import annotations

from benchmarks.accuracy import run


def test_calibrated_headings_reach_the_noise_floor() -> None:
    result = run(12, progress=False)
    level, tilted = result["level"], result["tilted_30deg"]
    for model in ("ellipse", "reference_angle"):
        assert level[model]["ratio_to_floor_median"] <= 1.2
        assert level[model]["ratio_to_floor_p95"] <= 1.5
    assert level["bidirectional"]["ratio_to_floor_median"] > 10  # hard iron alone leaves soft iron, dS, beta
    assert tilted["ellipsoid_aligned"]["ratio_to_floor_median"] <= 1.5
    assert tilted["ellipsoid_symmetric"]["ratio_to_floor_median"] > 3 * tilted["ellipsoid_aligned"][
        "ratio_to_floor_median"]
