"""Regenerate vectors/heading.json: stored calibrations, level readings and their float headings.

    python -m tools.gen_heading_vectors

A developer's tool beside the data (it uses bench/ and mocks/; the codec never imports it):
the C fixed-point heading is held to these float references within 0.05 degrees.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent / "firmware_protocol" / "vectors"  # where the committed vectors live


def main() -> None:
    import serial

    import mocks
    from bench.algorithms.fit import align_heading, fit_ellipse, fit_reference_angle
    from bench.procedures.measure import read_field
    from bench.records.calibration import calibrated_heading_deg, record_from_fit
    from drivers import ManualClock, open_board

    mocks.register()
    cases = []
    for seed, model in ((1, "reference"), (2, "ellipse"), (3, "reference"), (4, "ellipse")):
        url = f"mock://?profile=worst&seed={seed}&noise_a_per_m=0"
        clock = ManualClock()
        port = serial.serial_for_url(url, clock=clock)
        board = open_board(url, clock=clock, serial_instance=port)
        sim = port.simulation
        headings = np.arange(0.0, 360.0, 5.0) + seed
        readings = []
        for h in headings:
            sim.set_runtime("heading_deg", float(h % 360))
            readings.append(read_field(board, averaging=4).field_a_per_m)
        m = np.array(readings)
        if model == "reference":
            fit = fit_reference_angle(m, headings % 360)
        else:
            fit = align_heading(fit_ellipse(m), m[:12], headings[:12] % 360)
        record = record_from_fit(fit, created_by="vectors", board_serial=f"SIM-{seed}", now=1797350400.0)
        expected = calibrated_heading_deg(record, m)
        cases.append({"name": f"worst_seed{seed}_{model}", "record": record.pack().hex(),
                      "readings_milli": [[int(round(x * 1000)), int(round(y * 1000))] for x, y in m],
                      "heading_deg": [float(h) for h in expected]})
    (HERE / "heading.json").write_text(json.dumps(cases, indent=1) + "\n")


if __name__ == "__main__":
    main()
