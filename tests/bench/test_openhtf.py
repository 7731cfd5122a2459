"""The OpenHTF station example (examples/openhtf_station.py) against the simulator.

Its OpenHTF record is held against what ``compass-bench calibrate`` stores for the same simulated
board and seed, run beside it: every figure within the simulated board's noise, the verdict the
same (MARGINAL as OpenHTF's marginal pass), the calibration in the board the same, and the
calibrated board's heading against the simulator's true heading.
"""

from __future__ import annotations

import base64
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from bench.cli import main
from bench.station.limits import load_limits
from bench.station.results import ResultsStore

if os.environ.get("CI") == "true":  # CI installs the dev extra, which has OpenHTF: missing is a failure there
    import openhtf  # noqa: F401
else:
    pytest.importorskip("openhtf", reason="OpenHTF is not installed: pip install -e '.[openhtf]' (or '.[dev]')")

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "openhtf_station.py"
# the in-process simulated boards (the station's, the example's in its own process) on simulated time: conversions,
# settling, the mock stage's turns and an unplugged board's reply timeouts pass at once; the same boards and outcomes
SIM = "simulated_time=true"

# How far a figure of two runs of one simulated board may differ: several times what the board's
# noise (mocks/config.py noise_a_per_m, 0.02 A/m per conversion, 16 conversions averaged) moves it,
# in each figure's own unit. (The simulator is seeded, so the same commands give the same figures.)
NOISE = {
    "temperature_c": 0.5, "flip_effect_x_a_per_m": 0.05, "flip_effect_y_a_per_m": 0.05, "adc_use_x_pct": 0.1,
    "adc_use_y_pct": 0.1, "coil_response_x_ratio": 0.02, "coil_response_y_ratio": 0.02, "offset_x_mv_per_v": 0.005,
    "offset_y_mv_per_v": 0.005, "field_strength_a_per_m": 0.05, "hard_iron_pct": 0.3, "soft_iron_axis_ratio": 0.005,
    "fit_residual_pct": 0.01, "verify_max_error_deg": 0.05, "verify_rms_error_deg": 0.05,
}
OFFSET_NOISE_A_PER_M = 0.05
MATRIX_NOISE = 0.005
# the station's verdict as OpenHTF records it: (outcome, marginal flag)
AS_OPENHTF = {"PASS": ("PASS", False), "MARGINAL": ("PASS", True), "FAIL": ("FAIL", None), "ERROR": ("ERROR", None)}
MEASUREMENT_AS_OPENHTF = {"PASS": "PASS", "MARGINAL": "PASS", "FAIL": "FAIL", "NOT_MEASURED": "SKIPPED"}


def _example() -> Any:
    spec = importlib.util.spec_from_file_location("openhtf_station", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _record(records: Path) -> dict[str, Any]:
    (path,) = records.glob("*.json")
    return json.loads(path.read_text(encoding="utf-8"))


def _attachment(record: dict[str, Any], name: str) -> Any:
    for phase in record["phases"]:
        if name in phase["attachments"]:
            return json.loads(base64.b64decode(phase["attachments"][name]["data"]))
    return None


def _measurements(record: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: m for phase in record["phases"] for name, m in phase["measurements"].items()}


def _station(tmp_path: Path, capsys, port: str, *extra: str) -> tuple[int, dict[str, Any]]:
    db = f"sqlite:///{tmp_path / 'station.sqlite'}"
    code = main(["calibrate", "--port", port, "--stage", "mock", "--db", db, "--out", str(tmp_path / "reports"),
                 "--replug-wait", "0", "--json", *extra])
    capsys.readouterr()
    (stored,) = ResultsStore(db).runs()
    return code, stored


def _board_calibration(port: str) -> Any:
    from bench.cli.context import open_port
    from firmware_protocol.calibration import CalibrationRecord
    with open_port(port) as board:
        held = board.cal_read()
    return None if held is None else CalibrationRecord.unpack(held[1])


def _same_calibration(a: dict[str, Any], b: Any) -> None:
    assert max(abs(x - y) for x, y in zip(a["offset"], b.offset)) < OFFSET_NOISE_A_PER_M
    assert max(abs(x - y) for ra, rb in zip(a["matrix"], b.matrix) for x, y in zip(ra, rb)) < MATRIX_NOISE


def _compare(stored: dict[str, Any], record: dict[str, Any]) -> dict[str, float]:
    """The OpenHTF record against the station's stored run; the figures' differences."""
    assert (record["outcome"], record["marginal"] if stored["verdict"] in ("PASS", "MARGINAL") else None) == \
        AS_OPENHTF[stored["verdict"]]
    assert record["dut_id"] == stored["board_serial"]
    ours = _measurements(record)
    every = set(load_limits().limits) | set(NOISE)
    # every figure of the station is declared (an ERROR ends the OpenHTF run: the phases after it are not in it)
    assert set(ours) == every if record["outcome"] != "ERROR" else set(ours) <= every
    differences = {}
    for name, row in stored["measurements"].items():
        if name not in ours:  # a refused fit's gate: in the outcome details, not a measurement
            continue
        m = ours[name]
        assert m["outcome"] == MEASUREMENT_AS_OPENHTF[row["verdict"]], name
        if row["value"] is not None and math.isfinite(row["value"]):
            differences[name] = abs(m["measured_value"] - row["value"])
            assert differences[name] <= NOISE[name], (name, m["measured_value"], row["value"])
    for name, m in ours.items():  # what the station did not measure, OpenHTF did not either
        if name not in stored["measurements"]:
            assert m["outcome"] == "SKIPPED" and "measured_value" not in m, name
    station = _attachment(record, "compass_run.json")  # the plug's own run record, in the OpenHTF record
    assert station["verdict"] == stored["verdict"] and station["failed_step"] == stored["failed_step"]
    assert station["calibration_state"] == stored["calibration_state"]
    return differences


def test_the_example_station_records_what_compass_bench_calibrate_stores(tmp_path, capsys) -> None:
    station_port = f"mock://?profile=typical&seed=3&{SIM}&nvm_file={tmp_path / 'station.nvm'}"
    openhtf_port = f"mock://?profile=typical&seed=3&{SIM}&nvm_file={tmp_path / 'openhtf.nvm'}"
    code, stored = _station(tmp_path, capsys, station_port)
    assert code == 0 and stored["verdict"] in ("PASS", "MARGINAL")
    # run as a station operator runs it: the script, in a process of its own
    done = subprocess.run([sys.executable, str(EXAMPLE), "--port", openhtf_port, "--stage", "mock", "--records",
                           str(tmp_path / "records")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    record = _record(tmp_path / "records")
    assert done.stdout.strip().endswith(".json") and record["dut_id"] in done.stdout
    _compare(stored, record)
    assert [p["name"] for p in record["phases"]] == ["identify", "stage", "self_test", "offset", "capture", "fit",
                                                     "write", "verify", "judge", "settle"]
    # the calibration OpenHTF's run wrote into its board is the one the station wrote into its own
    held = _board_calibration(openhtf_port)
    assert held is not None and held.board_serial == record["dut_id"]
    _same_calibration(stored["calibration"], held)
    _same_calibration(_attachment(record, "calibration.json"), held)
    # and it is right: the calibrated board reads the simulator's true heading
    limit = load_limits().get("verify_max_error_deg")
    assert limit is not None and limit.high is not None
    for heading in (33.0, 187.0, 301.0):
        capsys.readouterr()
        assert main(["heading", "--port", openhtf_port + f"&heading_deg={heading}", "--count", "1", "--json"]) == 0
        reading = json.loads(capsys.readouterr().out)
        assert reading["calibration"] == "board"
        assert abs((reading["heading_deg"] - heading + 180) % 360 - 180) < limit.high


MARGINAL_LIMITS = """version = "test-marginal-1"
[limits.field_strength_a_per_m]   # the simulated horizontal field is about 19 A/m: in the band below 22
low = 10.0
high = 40.0
marginal = 12.0
unit = "A/m"
"""
VERIFY_FAILS_LIMITS = """version = "test-verify-fails-1"
[limits.verify_max_error_deg]     # tighter than the board's noise allows: fails after the write
high = 0.001
unit = "deg"
"""


@pytest.mark.parametrize("case, port, limits, verdict", [
    ("marginal, no temperature sensor", f"mock://?profile=typical&seed=3&{SIM}&temperature_sensor=false",
     MARGINAL_LIMITS, "MARGINAL"),
    ("dead flip coil", f"mock://?profile=typical&seed=1&{SIM}&flip_coil=dead", None, "FAIL"),
    ("verify fails after the write", f"mock://?profile=typical&seed=3&{SIM}", VERIFY_FAILS_LIMITS, "FAIL"),
    ("unplugged mid-capture", f"mock://?profile=typical&seed=3&{SIM}&unplug_after=150", None, "ERROR"),
    ("unplugged after the write", f"mock://?profile=typical&seed=3&{SIM}&unplug_after=200", None, "ERROR"),
])
def test_each_outcome_maps_onto_openhtf_as_at_the_station(tmp_path, capsys, case: str, port: str,
                                                          limits: str | None, verdict: str) -> None:
    extra: list[str] = []
    if limits:
        (tmp_path / "limits.toml").write_text(limits, encoding="utf-8")
        extra = ["--limits", str(tmp_path / "limits.toml")]
    station_port = f"{port}&nvm_file={tmp_path / 'station.nvm'}"
    openhtf_port = f"{port}&nvm_file={tmp_path / 'openhtf.nvm'}"
    station_code, stored = _station(tmp_path, capsys, station_port, *extra)
    assert stored["verdict"] == verdict, (case, stored["error"])
    code = _example().main(["--port", openhtf_port, "--records", str(tmp_path / "records"), *extra])
    capsys.readouterr()
    assert code == station_code, case
    record = _record(tmp_path / "records")
    _compare(stored, record)
    phases = {p["name"]: p for p in record["phases"]}
    if case.startswith("marginal"):
        assert phases["fit"]["marginal"] and not phases["offset"]["marginal"]
        assert [d["code"] for d in record["outcome_details"]] == ["MARGINAL"]
        assert "field_strength_a_per_m" in record["outcome_details"][0]["description"]
    elif case == "dead flip coil":  # stopped after the self-test: nothing after it ran, nothing written
        assert phases["self_test"]["outcome"] == "FAIL"
        assert all(phases[p]["outcome"] == "SKIP" for p in ("offset", "capture", "fit", "write", "verify", "judge"))
        assert _attachment(record, "calibration.json") is None
    elif case.startswith("verify fails"):  # written, then put back as the station does: the board holds none
        assert phases["verify"]["outcome"] == "FAIL" and _attachment(record, "calibration.json") is not None
        assert _attachment(record, "compass_run.json")["calibration_state"] == "none"
    else:  # the phase the link failed in is OpenHTF's ERROR, its exception named; the run's end still ran
        assert phases["capture" if "capture" in case else "verify"]["outcome"] == "ERROR"
        assert record["outcome_details"][0]["code"] == "LinkError" and phases["settle"]["outcome"] == "PASS"
        assert ("calibration.json" in phases.get("write", {}).get("attachments", {})) == ("after the write" in case)
    # what each board holds afterwards (the simulator opened afresh on its memory file): the same
    # calibration where the run passed, none in both where it did not (never written, or put back)
    unplugged = re.compile(r"&unplug_after=\d+")  # that simulated port stays gone in this process
    ours = _board_calibration(unplugged.sub("", openhtf_port))
    theirs = _board_calibration(unplugged.sub("", station_port))
    assert (ours is None) == (theirs is None) == (verdict in ("FAIL", "ERROR")), case
    if ours is not None:
        _same_calibration(theirs.to_json_dict(), ours)


@pytest.mark.parametrize("transport", ["serial pty, GRBL turntable", "I2C"])
def test_the_plug_opens_any_port_string_the_tool_does(tmp_path, capsys, transport: str) -> None:
    """A board on a serial port (a simulator process's pty) turned by a GRBL controller, and one on I2C."""
    from tests.bench.cli.test_cli import mock_process
    board = "mock://?profile=typical&seed=5"
    if transport == "I2C":
        code, stored = _station(tmp_path, capsys, f"mock-i2c://?profile=typical&seed=5&{SIM}")
        assert _example().main(["--port", f"mock-i2c://?profile=typical&seed=5&{SIM}", "--records",
                                str(tmp_path / "records")]) == code == 0
    else:
        # the same board, in-process, on the simulated table and simulated time (the process's pty keeps real time)
        code, stored = _station(tmp_path, capsys, f"{board}&{SIM}")
        with mock_process("--pty", "--grbl", "--grbl-speed", "3600", "--grbl-accel", "36000", board,
                          count=3) as lines:
            port, grbl = lines[0], lines[2].split(" ", 1)[1]
            assert port.startswith("/dev/") and grbl.startswith("/dev/")
            assert _example().main(["--port", port, "--stage", f"grbl:{grbl}", "--records",
                                    str(tmp_path / "records")]) == code == 0
    capsys.readouterr()
    record = _record(tmp_path / "records")
    _compare(stored, record)
    assert record["phases"][0]["name"] == "identify" and record["dut_id"] == "SIM-00000005"


def test_ctrl_c_after_the_write_is_openhtfs_abort_and_the_board_keeps_what_it_held(tmp_path) -> None:
    """Ctrl-C (a SIGINT at the first verify reading, through the kill harness's progress events) at the
    OpenHTF station: the record says ABORTED, and the calibration just written is taken back out.

    On real time, not simulated: OpenHTF runs its phases in a thread of their own and takes the SIGINT in the main
    thread, so the abort reaches the verify phase only while it still has readings to wait for; on simulated time
    its eight readings were done first and the phase PASSed (seen in a quiet CI run)."""
    port = f"mock://?profile=typical&seed=3&nvm_file={tmp_path / 'board.nvm'}"
    argv = [sys.executable, str(EXAMPLE), "--port", port, "--stage", "mock"]
    traced = subprocess.run(argv + ["--records", str(tmp_path / "traced")], capture_output=True, text=True,
                            timeout=300, env={**os.environ, "COMPASS_PROGRESS_TRACE": "1"})
    assert traced.returncode == 0, traced.stderr[-2000:]
    events = [line.split()[1].rstrip(":") for line in traced.stderr.splitlines()
              if line.startswith("progress-event ") and line.split()[2:3] == ["verify"] and "deg:" in line]
    (tmp_path / "board.nvm").unlink()  # the same board again, as it was before: no calibration
    done = subprocess.run(argv + ["--records", str(tmp_path / "records")], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "COMPASS_KILL_AT_EVENT": events[0]})
    assert done.returncode == 130, done.stderr[-2000:]
    record = _record(tmp_path / "records")
    phases = {p["name"]: p["outcome"] for p in record["phases"]}
    assert record["outcome"] == "ABORTED" and phases["write"] == "PASS" and phases["verify"] == "ERROR"
    station = _attachment(record, "compass_run.json")
    assert (station["verdict"], station["failed_step"], station["calibration_state"]) == ("ABORTED", "verify", "none")
    assert _board_calibration(port) is None


def test_a_bad_limits_file_is_one_line_and_exit_2(tmp_path, capsys) -> None:
    (tmp_path / "limits.toml").write_text('version = "x"\n[limits.no_such_figure]\nhigh = 1\n', encoding="utf-8")
    code = _example().main(["--port", "mock://", "--limits", str(tmp_path / "limits.toml"), "--records",
                            str(tmp_path / "records")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "no_such_figure" in err
    assert not (tmp_path / "records").exists()  # refused before anything was opened or made


def test_validators_are_openhtfs_range_with_the_limits_marginal_bands(tmp_path) -> None:
    from bench.integrations.openhtf_plug import measurement
    shipped = load_limits()  # the shipped default.toml: offset -1.5..1.5 mV/V, band 0.15; hard iron <= 60 %, band 5
    assert [str(v) for v in measurement("offset_x_mv_per_v", shipped).validators] == \
        ["-1.5 <= Marginal:-1.35 <= x <= Marginal:1.35 <= 1.5"]
    assert [str(v) for v in measurement("hard_iron_pct", shipped).validators] == ["x <= Marginal:55.0 <= 60.0"]
    assert [str(v) for v in measurement("fit_residual_pct", shipped).validators] == ["x <= 0.5"]
    (tmp_path / "wide.toml").write_text('version = "w"\n[limits.soft_iron_axis_ratio]\nlow = 1.0\nhigh = 1.2\n'
                                        'marginal = 0.15\n', encoding="utf-8")
    wide = measurement("soft_iron_axis_ratio", load_limits(tmp_path / "wide.toml")).validators[0]
    assert wide(1.1) and wide.is_marginal(1.1) and wide.is_marginal(1.0) and not wide(1.21)  # bands that overlap
    assert not wide(float("nan")) and not wide(float("inf")) and not wide(None)


def test_the_base_install_works_without_openhtf() -> None:
    """OpenHTF is an extra: only bench/integrations/openhtf_plug.py imports it, and it says what to install."""
    code = ("import sys; sys.modules['openhtf'] = None\n"  # as if it were not installed
            "import bench.cli, bench.station.station, bench.station.limits\n"
            "try:\n    import bench.integrations.openhtf_plug\nexcept ImportError as exc:\n    print(exc)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert "pip install 'kmz-compass-bench[openhtf]'" in done.stdout
