"""SIGTERM (a service manager's stop, `kill PID`) ends a command as Ctrl-C does (issue 29): the serial port's
lock file goes with it, so the next command opens the port instead of finding it "in use"."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from drivers.portlock import lock_dirs, lock_name


def test_sigterm_releases_the_port_lock(tmp_path) -> None:
    sim = subprocess.Popen([sys.executable, "-m", "bench", "mock", "--pty", "mock://?profile=ideal"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert sim.stdout is not None
        pty = sim.stdout.readline().strip()
        device = os.path.realpath(pty)
        holder = subprocess.Popen([sys.executable, "-m", "bench", "--port", pty, "heading", "--raw"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert holder.stdout is not None and holder.stdout.readline(), "no reading: the port was never held"
        locks = [d / lock_name(device) for d in lock_dirs()]
        assert any(p.exists() for p in locks), locks  # held while it runs
        holder.send_signal(signal.SIGTERM)
        _, err = holder.communicate(timeout=30)
        assert holder.returncode == 130, err
        assert "Traceback" not in err, err
        assert not any(p.exists() for p in locks), "SIGTERM left the lock file behind"
    finally:
        sim.terminate()
        sim.wait(timeout=10)
