"""PROTOCOL.md 5.1's field ranges, read from the document: a record at the edge of each range is valid, one
just past it is refused naming the field, and the host's unit set is the document's."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest

from firmware_protocol.calibration import RECORD_UNITS, CalibrationRecord, CalibrationRecordError

PROTOCOL = Path(__file__).resolve().parents[2] / "firmware_protocol" / "PROTOCOL.md"


def _range_row(field: str) -> str:
    section = PROTOCOL.read_text(encoding="utf-8").split("**Field ranges.**", 1)[1].split("## 6.", 1)[0]
    return next(line for line in section.splitlines() if line.startswith(f"| {field} |"))


GOOD = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.1, 0.02), (0.02, 0.9)),
                         field_strength=18.8, residual_rms=0.001, coverage=0.9, n_points=36, unit="A/m")


def test_the_unit_set_is_the_documents() -> None:
    stated = re.findall(r"`([^`]+)`", _range_row("unit").split("(", 1)[0])
    assert set(stated) == set(RECORD_UNITS)


@pytest.mark.parametrize("field, edge, past", [
    ("heading_offset_deg", 180.0, math.nextafter(180.0, math.inf)),
    ("heading_offset_deg", -180.0, math.nextafter(-180.0, -math.inf)),
    ("heading_offset_deg", 0.0, 1e308),
    ("field_strength", 5e-324, 0.0),
    ("field_strength", 1e-3, -1.0),
    ("residual_rms", 0.0, -1e-9),
    ("coverage", 1.0, math.nextafter(1.0, 2.0)),
    ("coverage", 0.0, -1e-9),
    ("unit", "uT", "furlongs"),
])
def test_each_range_edge_is_valid_and_past_it_is_refused_naming_the_field(field, edge, past) -> None:
    assert f"| {field} |" in PROTOCOL.read_text(encoding="utf-8")  # the range is stated, not only coded
    ok = dataclasses.replace(GOOD, **{field: edge})
    assert CalibrationRecord.from_json_dict(json.loads(json.dumps(ok.to_json_dict()))) == ok
    bad = dataclasses.replace(GOOD, **{field: past})
    with pytest.raises(CalibrationRecordError, match=field):
        CalibrationRecord.from_json_dict(bad.to_json_dict())


@pytest.mark.parametrize("matrix", [((1.0, 1.0), (1.0, 1.0)), ((1e-7, 0.0), (0.0, 1e-7)), ((1e200, 0.0), (0.0, 1e200))])
def test_a_matrix_that_is_not_invertible_is_refused(matrix) -> None:
    doc = dataclasses.replace(GOOD, matrix=matrix).to_json_dict()
    with pytest.raises(CalibrationRecordError, match="matrix"):
        CalibrationRecord.from_json_dict(doc)
