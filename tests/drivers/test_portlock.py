"""A board's port is held by one process: a second compass-bench is refused naming the holder's PID, a stale
lock (its process gone) is taken over, and the lock goes on exit and on Ctrl-C. Real processes on a real pty."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drivers import LinkError, open_board, portlock
from drivers.portlock import PortInUseError, lock_name
from tests.bench.cli.test_cli import mock_process

CLI = [sys.executable, "-m", "bench"]


def _lock_path(device: str) -> Path:
    for folder in portlock.lock_dirs():
        if (folder / lock_name(device)).exists():
            return folder / lock_name(device)
    raise AssertionError(f"no lock file for {device} in {portlock.lock_dirs()}")


def _holder(port: str) -> subprocess.Popen:
    """A compass-bench process holding ``port``: a live heading, its first line read (the port is open by then)."""
    proc = subprocess.Popen(CLI + ["--port", port, "heading", "--raw", "--interval", "0.05"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert first, proc.stderr.read() if proc.stderr else ""
    return proc


def _info(port: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["--port", port, "info", "--json"], capture_output=True, text=True, timeout=120)


def test_lock_file_names_follow_uucp() -> None:
    assert lock_name("/dev/ttyUSB0") == "LCK..ttyUSB0"
    assert lock_name("/dev/pts/3") == "LCK..pts_3"


def test_second_process_is_refused_with_the_holders_pid_then_gets_it_after_ctrl_c() -> None:
    with mock_process("--pty", "mock://?profile=ideal") as (port, _control):
        holder = _holder(port)
        try:
            lock = _lock_path(port)
            assert lock.read_text(encoding="ascii") == f"{holder.pid:10d}\n"  # HDB UUCP: ten characters, newline
            refused = _info(port)
            assert refused.returncode == 3 and refused.stdout == ""
            lines = refused.stderr.strip().splitlines()
            assert len(lines) == 1, refused.stderr
            assert lines[0] == (f"compass-bench: error: {port}: in use by another compass-bench process "
                                f"(PID {holder.pid}, lock file {lock}); wait for it to finish or stop it")
        finally:
            holder.send_signal(signal.SIGINT)  # Ctrl-C
            holder.wait(timeout=60)
        assert holder.returncode == 130
        assert not lock.exists()  # released on Ctrl-C
        after = _info(port)
        assert after.returncode == 0, after.stderr
        assert not lock.exists()  # and on a normal exit


def test_a_stale_lock_whose_process_is_gone_is_taken_over() -> None:
    with mock_process("--pty", "mock://?profile=ideal") as (port, _control):
        holder = _holder(port)
        lock = _lock_path(port)
        holder.kill()  # SIGKILL: no chance to clean up, the lock file stays
        holder.wait(timeout=60)
        assert lock.read_text(encoding="ascii") == f"{holder.pid:10d}\n"
        taken = _info(port)
        assert taken.returncode == 0, taken.stderr
        assert not lock.exists()


def test_a_program_that_flocks_the_device_keeps_us_out_even_without_a_lock_file() -> None:
    import fcntl
    with mock_process("--pty", "mock://?profile=ideal") as (port, _control):
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as another serial tool does
            refused = _info(port)
            assert refused.returncode == 3
            assert refused.stderr.strip() == (f"compass-bench: error: {port}: in use by another program (PID "
                                              f"{os.getpid()}, {Path(f'/proc/{os.getpid()}/comm').read_text().strip()})"
                                              f": it holds an exclusive lock on the device")
        finally:
            os.close(fd)
        assert _info(port).returncode == 0


def test_fallback_directory_when_var_lock_is_not_writable(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(portlock, "SYSTEM_LOCK_DIR", tmp_path / "no-such-dir")
    monkeypatch.setenv(portlock.LOCK_DIR_ENV, str(tmp_path / "locks"))
    with mock_process("--pty", "mock://?profile=ideal") as (port, _control):
        board = open_board(port)
        try:
            lock = tmp_path / "locks" / lock_name(port)
            assert lock.read_text(encoding="ascii") == f"{os.getpid():10d}\n"
            again = open_board(port)  # the same process may open it again (the hold is counted)
            again.close()
            assert lock.exists()
        finally:
            board.close()
        assert not lock.exists()


def test_a_lock_held_by_a_live_foreign_pid_in_either_directory_refuses(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(portlock, "SYSTEM_LOCK_DIR", tmp_path / "var-lock")
    (tmp_path / "var-lock").mkdir()
    monkeypatch.setenv(portlock.LOCK_DIR_ENV, str(tmp_path / "fallback"))
    with mock_process("--pty", "mock://?profile=ideal") as (port, _control):
        other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            (tmp_path / "var-lock" / lock_name(port)).write_text(f"{other.pid:10d}\n")
            with pytest.raises(PortInUseError, match=f"PID {other.pid}") as info:
                open_board(port)
            assert info.value.holder_pid == other.pid and isinstance(info.value, LinkError)
            assert "in use by python" in str(info.value)  # not compass-bench: the program is named
        finally:
            other.kill()
            other.wait()
        open_board(port).close()  # its process gone: stale, taken over
