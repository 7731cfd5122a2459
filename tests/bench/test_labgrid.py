"""labgrid, for real: a coordinator and an exporter on loopback, the simulator's ptys exported through ser2net,
two clients. The first acquires the place and runs info, heading, the board suite and a station run through
it; the second is refused while the place is locked.

labgrid (the `labgrid` extra) lives in a venv of its own, with its pyserial fork: .ci/run makes it and names it in
COMPASS_LABGRID_VENV (default: .venv-labgrid in the repository). This suite's venv keeps stock pyserial and no
labgrid plugin; the two pyserials meet here, on the same ser2net ports.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ENV_FILE = ROOT / "examples" / "labgrid" / "environment.yaml"  # the documented example; its power switch made real
SERIAL = "LAB-0022"  # the truth the simulated board is given, and must be identified as through the place
# the firmware hangs at its 100th command, in the station's capture (commands 18 to 178 here), until power-cycled
MOCKPORT = f"mock://?profile=typical&seed=22&serial_number={SERIAL}&hang_after=100"
DEADLINE_S = 30.0  # for any one wait; the whole test takes 40 to 90 s (a loaded machine)
PLACE = "compass"


def _need(what: str) -> None:
    if os.environ.get("CI") or os.environ.get("COMPASS_LABGRID_VENV"):
        pytest.fail(f"{what} (.ci/run makes the labgrid venv and installs ser2net)")
    pytest.skip(f"{what}: make it as docs/integrations.md, 'labgrid', says: python3 -m venv .venv-labgrid && "
                f".venv-labgrid/bin/pip install -e '.[labgrid]' && .venv-labgrid/bin/pip install --force-reinstall "
                f"--no-deps pyserial-labgrid (the repository's .venv-labgrid is found by itself)")


def _labgrid_bin() -> Path:
    venv = Path(os.environ.get("COMPASS_LABGRID_VENV") or ROOT / ".venv-labgrid")
    for program in ("labgrid-coordinator", "labgrid-exporter", "labgrid-client", "compass-bench", "python"):
        if not (venv / "bin" / program).exists():
            _need(f"no labgrid venv with {program} at {venv}")
    if not (shutil.which("ser2net") or Path("/usr/sbin/ser2net").exists()):
        _need("ser2net is not installed (Debian package ser2net)")
    return venv / "bin"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(check, what: str, deadline_s: float = DEADLINE_S):
    """Poll ``check`` until it returns something true; fail naming ``what`` at the deadline."""
    end = time.monotonic() + deadline_s
    while True:
        result = check()
        if result:
            return result
        if time.monotonic() > end:
            pytest.fail(f"{what}: not within {deadline_s:g} s")
        time.sleep(0.1)


class Lab:
    """The processes of one lab: each in its own process group (ser2net is the exporter's child), all stopped."""

    def __init__(self, work: Path, lg_bin: Path) -> None:
        self.work = work
        self.bin = lg_bin
        self.procs: list[subprocess.Popen] = []
        self.coordinator = f"127.0.0.1:{_free_port()}"

    def start(self, *args: str, log: str, cwd: Path | None = None) -> subprocess.Popen:
        out = open(self.work / log, "w")
        proc = subprocess.Popen(list(args), stdout=out, stderr=subprocess.STDOUT, cwd=cwd or self.work,
                                start_new_session=True)
        out.close()
        self.procs.append(proc)
        return proc

    def log(self, name: str) -> str:
        return (self.work / name).read_text(errors="replace")

    def env(self, user: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LG_")}
        env.update(LG_COORDINATOR=self.coordinator, LG_PLACE=PLACE, LG_USERNAME=user, LG_HOSTNAME="ci-host")
        return env

    def run(self, user: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """One client command as ``user`` (labgrid-client, compass-bench, ... from the labgrid venv)."""
        program = str(self.bin / args[0])
        done = subprocess.run([program, *args[1:]], env=self.env(user), cwd=self.work, capture_output=True,
                              text=True, timeout=DEADLINE_S * 3)
        if check and done.returncode != 0:
            pytest.fail(f"{' '.join(args)} as {user}: exit {done.returncode}: {done.stderr.strip()[-800:]}")
        return done

    def stop(self) -> None:
        for proc in reversed(self.procs):  # the exporter (and its ser2net) before the coordinator
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Iterator[Lab]:
    lg_bin = _labgrid_bin()
    work = tmp_path_factory.mktemp("labgrid")
    lab = Lab(work, lg_bin)
    try:
        # the board and its GRBL turntable: the simulator, in this suite's venv (stock pyserial), on two ptys
        sim = lab.start(sys.executable, "-m", "bench", "mock", "--pty", "--grbl", "--grbl-speed", "720",
                        "--grbl-accel", "7200", f"{MOCKPORT}&nvm_file={work / 'board.nvm'}", log="sim.log")
        lines = _wait_for(lambda: (lab.log("sim.log").splitlines() if "grbl:" in lab.log("sim.log") else None),
                          "the simulator's ptys")
        assert sim.poll() is None, lab.log("sim.log")
        lab.board_pty = lines[0].strip()
        lab.control = next(line.split()[1] for line in lines if line.startswith("control:"))
        grbl_pty = next(line.split()[1] for line in lines if line.startswith("grbl:"))

        (work / "coordinator").mkdir()
        lab.start(str(lg_bin / "labgrid-coordinator"), "--listen", lab.coordinator, log="coordinator.log",
                  cwd=work / "coordinator")
        host, port = lab.coordinator.split(":")
        _wait_for(lambda: _listening(host, int(port)), "labgrid-coordinator listening")

        (work / "exporter.yaml").write_text(
            "compass-1:\n"
            f"  board:\n    cls: RawSerialPort\n    port: {lab.board_pty}\n    speed: 115200\n"
            f"  turntable:\n    cls: RawSerialPort\n    port: {grbl_pty}\n    speed: 115200\n")
        lab.start(str(lg_bin / "labgrid-exporter"), "--coordinator", lab.coordinator, "--name", "lab-exporter",
                  "--hostname", "127.0.0.1", str(work / "exporter.yaml"), log="exporter.log")
        _wait_for(lambda: lab.run("alice", "labgrid-client", "resources", check=False).stdout.count(
            "lab-exporter/compass-1/NetworkSerialPort") == 2, "the exporter's two serial ports at the coordinator")
        # the documented environment file, with its power switch made real: labgrid's ExternalPowerDriver
        # running the simulator's power off/on through its control endpoint
        switch = " ".join(shlex.quote(a) for a in (sys.executable, "-m", "bench", "mock-control", lab.control))
        example = ENV_FILE.read_text()
        start, end = example.index("      # ExternalPowerDriver:"), example.index("      # (power end)\n")
        lab.env_file = work / "environment.yaml"
        lab.env_file.write_text(example[:start] + f"      ExternalPowerDriver:\n        cmd_on: \"{switch} power on\"\n"
                                f"        cmd_off: \"{switch} power off\"\n" + example[end:])
        yield lab
    finally:
        lab.stop()


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1):
            return True
    except OSError:
        return False


def _json(done: subprocess.CompletedProcess) -> dict:
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # a whole lab of processes and a station run through it, ~75 s of real time: the slow tier's
def test_a_place_locked_by_one_client_runs_its_board_and_refuses_the_other(lab: Lab) -> None:
    lab.run("alice", "labgrid-client", "-p", PLACE, "create")
    lab.run("alice", "labgrid-client", "-p", PLACE, "add-match", "lab-exporter/compass-1/*")
    env = str(lab.env_file)
    idle = lab.run("alice", "compass-bench", "--lg-env", env, "info", check=False)  # nobody holds the place yet
    assert idle.returncode == 3 and idle.stderr.strip().endswith("labgrid: place compass is not acquired"), \
        idle.stderr
    lab.run("alice", "labgrid-client", "-p", PLACE, "acquire")

    # the board through the place: identified as the simulator says it is
    info = _json(lab.run("alice", "compass-bench", "--lg-env", env, "info", "--json"))
    assert info["serial_number"] == SERIAL
    assert info["port"].startswith("rfc2217://127.0.0.1:")  # ser2net, not the pty: the exporter's port

    # the second client, while alice holds the place: labgrid refuses both the lock and the board, in one line
    refused = lab.run("bob", "labgrid-client", "-p", PLACE, "acquire", check=False)
    assert refused.returncode != 0
    assert "already acquired by ci-host/alice" in refused.stderr
    refused = lab.run("bob", "compass-bench", "--lg-env", env, "info", check=False)
    assert refused.returncode == 3, refused.stderr
    assert "not acquired by your user, acquired by alice" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert refused.stdout == ""

    # the station through the place: the board and its turntable (CompassTurntableDriver, --stage labgrid)
    db = f"sqlite:///{lab.work / 'results.sqlite'}"
    # the board hangs mid-capture and is power-cycled by labgrid's power driver (--power labgrid), then again
    # after the calibration write to see the record survive it
    station = lab.run("alice", "compass-bench", "--lg-env", env, "calibrate", "--stage", "labgrid", "--power",
                      "labgrid", "--power-off", "0.2", "--db", db, "--out", str(lab.work / "reports"), "--json",
                      check=False)
    assert station.returncode == 0, station.stderr[-800:]
    run = _json(station)
    assert run["verdict"] in ("PASS", "MARGINAL") and run["board_serial"] == SERIAL
    assert run["calibration_state"] == "new"
    figures = {m["name"]: m["value"] for m in run["measurements"]}
    assert figures["power_recoveries"] == 1 and figures["calibration_kept_over_power_cycle"] == 1
    state = subprocess.run([sys.executable, "-m", "bench", "mock-control", lab.control, "power", "state"],
                           check=True, capture_output=True, text=True, timeout=DEADLINE_S).stdout
    assert json.loads(state[3:]) == {"powered": True, "hung": False, "boot_counter": 3}  # booted, hang, check

    # the turntable and the board as the environment's drivers give them: the table turned to 200 deg through
    # its exported port (CompassTurntableDriver), the true heading from the simulator, the heading through the
    # place, calibrated by the record the station wrote
    ports = json.loads(lab.run("alice", "python", "-c", _TURN_SCRIPT, env, "200").stdout.strip().splitlines()[-1])
    assert ports["board"].startswith("rfc2217://127.0.0.1:") and ports["board"].endswith("?ign_set_control")
    assert ports["stage"].startswith("grbl:rfc2217://127.0.0.1:") and ports["stage"] != "grbl:" + ports["board"]
    control = [sys.executable, "-m", "bench", "mock-control", lab.control, "get", "heading_deg"]
    true_heading_deg = float(subprocess.run(control, check=True, capture_output=True, text=True,
                                            timeout=DEADLINE_S).stdout.split()[-1])
    assert abs(true_heading_deg - 200.0) < 0.5
    headings = lab.run("alice", "compass-bench", "--lg-env", env, "heading", "--count", "3", "--json").stdout
    readings = [json.loads(line) for line in headings.strip().splitlines()]
    assert [r["calibration"] for r in readings] == ["board"] * 3
    for r in readings:
        assert abs((r["heading_deg"] - true_heading_deg + 180) % 360 - 180) < 2.0, r

    # stock pyserial (this suite's venv) on the same exported port, beside the fork in the labgrid venv
    stock = subprocess.run([sys.executable, "-m", "bench", "--port", ports["board"], "info", "--json"],
                           capture_output=True, text=True, timeout=DEADLINE_S)
    assert stock.returncode == 0, stock.stderr
    assert json.loads(stock.stdout)["serial_number"] == SERIAL
    assert "3.5.0.2" in lab.run("alice", "python", "-c", "import serial; print(serial.VERSION)").stdout
    # and the in-process simulator's mock:// handler (serial.protocol_handler_packages) under the fork
    mock = _json(lab.run("alice", "compass-bench", "--port", "mock://?profile=ideal&heading_deg=42", "heading",
                         "--count", "1", "--json", "--raw"))
    assert abs(mock["heading_deg"] - 42.0) < 0.5

    # the board suite through the place, with labgrid's own pytest plugin and its `target` (a few of its tests)
    suite = lab.run("alice", "python", "-m", "pytest", "-p", "labgrid", "--lg-env", env, "-q", "-p",
                    "no:cacheprovider", "--rootdir", str(ROOT), str(ROOT / "tests" / "board"), "-k",
                    "test_identify or test_ping_echoes or test_levels_are_inside", check=False)
    assert suite.returncode == 0, suite.stdout[-1500:]
    assert "3 passed" in suite.stdout

    # released, the place is bob's
    lab.run("alice", "labgrid-client", "-p", PLACE, "release")
    lab.run("bob", "labgrid-client", "-p", PLACE, "acquire")

    # the same driver on a local port (RawSerialPort, no coordinator): the pty itself, while no client of the
    # exporter's ser2net has it open
    local = lab.work / "local.yaml"
    local.write_text("targets:\n  main:\n    resources:\n      RawSerialPort:\n"
                     f"        port: {lab.board_pty}\n    drivers:\n      CompassBoardDriver: {{}}\n"
                     "imports:\n  - bench.integrations.labgrid_driver\n")
    info = _json(lab.run("bob", "compass-bench", "--lg-env", str(local), "info", "--json"))
    assert info["serial_number"] == SERIAL and info["port"] == lab.board_pty


_TURN_SCRIPT = """
import json, sys
from labgrid import Environment
from bench.integrations.labgrid_driver import CompassBoardDriver, CompassTurntableDriver
from drivers.grbl import GrblStage
target = Environment(config_file=sys.argv[1]).get_target("main")
board, stage = target.get_driver(CompassBoardDriver).url, target.get_driver(CompassTurntableDriver).stage_spec
table = GrblStage(stage[len("grbl:"):])
try:
    table.move_to(float(sys.argv[2]))
finally:
    table.close()
print(json.dumps({"board": board, "stage": stage}))
"""


def test_lg_env_and_power_labgrid_without_labgrid_or_file_are_one_line(tmp_path, capsys) -> None:
    from bench.cli import main
    missing = tmp_path / "missing.yaml"
    assert main(["--lg-env", str(missing), "info"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    if importlib.util.find_spec("labgrid") is None:  # the default suite's venv: labgrid is an extra
        assert "labgrid is not installed here: pip install 'kmz-compass-bench[labgrid]'" in err
    else:
        assert f"no such labgrid environment file {str(missing)!r}" in err
    assert main(["--lg-env", str(missing), "--port", "mock://", "info"]) == 2
    assert "--lg-env FILE and --port PORT both name the board: give one" in capsys.readouterr().err
    assert main(["calibrate", "--port", "mock://", "--stage", "mock", "--power", "labgrid", "--db",
                 f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path / "reports")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    if importlib.util.find_spec("labgrid") is None:
        assert "--power labgrid: labgrid is not installed here" in err
    else:
        assert "--power labgrid switches the board opened through labgrid (--lg-env FILE)" in err
