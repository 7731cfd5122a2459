"""The station's measurement names and units are declared once (bench/station/measurements.py): no other
module spells a name out or builds one from pieces, and each name states its unit as the brief's naming
rule says."""

from __future__ import annotations

import re
from pathlib import Path

from bench.station import measurements
from bench.station.limits import MEASUREMENTS
from bench.station.station import STEPS

ROOT = Path(__file__).resolve().parents[2]
HOME = ROOT / "bench" / "station" / "measurements.py"
# "temperature_c" is also a reading's field, a capture column and a simulator key: spelled out only where the
# station's measurement is meant (the station and what reads its results) is it a second declaration
STATION_SIDE = ("bench/station/", "bench/integrations/", "bench/web/", "bench/reports/report.py")
SIMULATOR_KEY = "bench/station/chamber.py"  # sets the simulated board's "temperature_c" (mocks' runtime key)
# the characterisation's own figures (bench/procedures/characterise.py) are per axis of every axis the board has
CHARACTERISE = "bench/procedures/characterise.py"
UNIT_SUFFIX = {"A/m": "_a_per_m", "%": "_pct", "mV/V": "_mv_per_v", "deg": "_deg", "degC": "_c", "": "_ratio"}


def _spellings(name: str) -> list[re.Pattern[str]]:
    """A quoted literal of the name, and an f-string that builds it around its axis letter."""
    out = [re.compile(rf"[\"']{re.escape(name)}[\"']")]
    stem = re.match(r"^(.*?_)[xy]_", name)
    if stem:
        out.append(re.compile(rf"f[\"'][^\"'\n]*{re.escape(stem.group(1))}\{{"))
    return out


def test_no_module_but_the_declaration_spells_a_measurement_name() -> None:
    found = []
    for path in sorted((ROOT / "bench").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if path == HOME or rel == CHARACTERISE:
            continue
        text = path.read_text(encoding="utf-8")
        for name in measurements.NAMES:
            if name == "temperature_c" and (not rel.startswith(STATION_SIDE) or rel == SIMULATOR_KEY):
                continue
            found += [f"{rel}: {name}" for pattern in _spellings(name) if pattern.search(text)]
    assert not found, found


def test_the_check_sees_a_second_spelling() -> None:
    # the test above can fail: the station's old f-string and a quoted name are both caught
    assert any(p.search('collect.add(f"flip_effect_{names[a]}_a_per_m", v)') for p in
               _spellings("flip_effect_x_a_per_m"))
    assert any(p.search('limits.get("verify_rms_error_deg")') for p in _spellings("verify_rms_error_deg"))
    assert HOME.read_text(encoding="utf-8").count('"verify_rms_error_deg"') == 1


def test_every_measurement_has_its_unit_in_its_name_and_a_station_step() -> None:
    assert len(set(measurements.NAMES)) == len(measurements.NAMES)
    for m in measurements.ALL:
        assert m.name.endswith(UNIT_SUFFIX[m.unit]), m
        assert m.step in STEPS and m.label, m
    assert MEASUREMENTS == measurements.NAMES  # the limits file may name exactly these
