"""Issue 17's minimal board: no temperature sensor, max_payload 256, max_averaging 8, replies that overtake
stream frames, a 1.5 s boot; and a board without calibration storage. Every command works or says why not."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.cli import main
from firmware_protocol.calibration import CalibrationRecord

ROOT = Path(__file__).resolve().parents[3]
MINIMAL = "temperature_sensor=false&max_payload=256&max_averaging=8&reply_overtakes_stream=true&boot_ms=1500"
# in process, host and board on one simulated clock: the 1.5 s boot each command's open waits out (the driver
# still has to wait for it: a board that boots longer than the reset wait fails), the conversions and the
# stream's second cost no real time
SIMULATED_TIME = "simulated_time=true"


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_minimal_board_works_with_every_command(tmp_path, capsys) -> None:
    port = f"mock://?{MINIMAL}&{SIMULATED_TIME}&profile=typical&seed=5&nvm_file={tmp_path / 'board.nvm'}"
    code, out, err = _run(capsys, "info", "--port", port, "--json")
    assert code == 0, err
    info = json.loads(out)
    assert (info["max_payload"], info["max_averaging"], info["temperature"]) == (256, 8, False)
    assert info["protocol_version"] == 2  # max_payload below 1024 is version 2 (PROTOCOL.md §2.4)
    code, out, err = _run(capsys, "read", "--port", port, "--json")
    assert code == 0, err
    read = json.loads(out)
    assert read["averaging"] == 8 and read["temperature_c"] is None  # the default is cut to the board's limit
    code, _, err = _run(capsys, "read", "--port", port, "--averaging", "16")
    assert code == 2 and "at most 8" in err  # an explicit value beyond it is refused
    code, out, err = _run(capsys, "heading", "--port", port, "--count", "2", "--json", "--raw")
    assert code == 0, err
    assert len(out.splitlines()) == 2
    # half a simulated second: some 1,000 samples at the board's fastest period, frames the stop's reply overtakes
    code, out, err = _run(capsys, "stream", "--port", port, "--seconds", "0.5", "--json")
    assert code == 0, err
    stream = json.loads(out)
    assert stream["samples_lost"] == 0 and stream["samples_received"] == stream["board_sent"] > 100
    record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, -2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                               field_strength=18.75, residual_rms=0.001, coverage=1.0, n_points=36,
                               board_serial=info["serial_number"], unit="A/m")
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(record.to_json_dict()))
    code, out, err = _run(capsys, "cal", "write", str(cal), "--port", port, "--json")
    assert code == 0, err
    code, out, err = _run(capsys, "cal", "show", "--port", port, "--json")
    assert code == 0, err
    assert json.loads(out)["offset"] == [1.0, -2.0, 0.0]  # 364 bytes in chunks of at most 254 (max_payload - 2)


def test_minimal_board_passes_the_board_suite() -> None:
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "tests/board", "--compass-port",
                             f"mock://?{MINIMAL}&{SIMULATED_TIME}", "-p", "no:cacheprovider"], cwd=ROOT,
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "failed" not in result.stdout


def test_board_without_calibration_storage_says_why(capsys) -> None:
    port = "mock://?calibration_storage=false"
    code, out, err = _run(capsys, "heading", "--port", port, "--count", "1", "--json", "--raw")
    assert code == 0, err
    assert json.loads(out)["calibration"] == "none"
    for action in (["show"], ["erase"]):
        code, _, err = _run(capsys, "cal", *action, "--port", port)
        assert code != 0 and "no calibration storage" in err and len(err.strip().splitlines()) == 1


def _mock_pty(*keys: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", "--pty", f"mock://?{'&'.join(keys)}"],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = proc.stdout.readline().split()[-1]
    return proc, port


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow), pytest.param(3, marks=pytest.mark.slow)])
def test_interrupted_stream_leaves_a_board_the_next_command_uses(seed: int) -> None:
    # PROTOCOL.md R4.9-host-stops
    """Ctrl-C at a random moment of `stream`; then read, heading and a new stream work, with no old frame counted."""
    proc, port = _mock_pty("profile=typical", f"seed={seed}")
    try:
        rng = random.Random(seed)
        stream = subprocess.Popen([sys.executable, "-m", "bench.cli", "stream", "--port", port, "--seconds", "30"],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(rng.uniform(0.5, 2.5))  # a random moment, not a timing assertion
        stream.send_signal(signal.SIGINT)
        stream.communicate(timeout=60)
        for argv in (["read", "--json"], ["heading", "--count", "1", "--json", "--raw"]):
            done = subprocess.run([sys.executable, "-m", "bench.cli", *argv, "--port", port], cwd=ROOT,
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stderr
        done = subprocess.run([sys.executable, "-m", "bench.cli", "stream", "--port", port, "--seconds", "0.5",
                               "--json"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        report = json.loads(done.stdout)
        # every sample the board sent arrived and none of the old stream's was counted; a drop is only one the
        # board itself counted (a loaded machine can leave the simulator behind real time)
        assert report["samples_received"] == report["board_sent"] > 0
        assert report["samples_lost"] == report["board_dropped"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def test_a_stream_left_running_by_a_killed_process_is_stopped_by_the_next() -> None:
    """SIGKILL leaves no finally: the next command finds the board streaming and stops it first."""
    proc, port = _mock_pty("profile=typical", "seed=4")
    try:
        stream = subprocess.Popen([sys.executable, "-m", "bench.cli", "stream", "--port", port, "--seconds", "30"],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(1.5)
        os.kill(stream.pid, signal.SIGKILL)
        stream.wait(timeout=10)
        done = subprocess.run([sys.executable, "-m", "bench.cli", "stream", "--port", port, "--seconds", "0.5",
                               "--json"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        report = json.loads(done.stdout)
        # every sample the board sent arrived and none of the old stream's was counted; a drop is only one the
        # board itself counted (a loaded machine can leave the simulator behind real time)
        assert report["samples_received"] == report["board_sent"] > 0
        assert report["samples_lost"] == report["board_dropped"]
        assert report["payload_fraction"] <= 1.0
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
