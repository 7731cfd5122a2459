"""Shared fixtures: the simulated board opened through the real serial driver, on simulated time."""

from __future__ import annotations

import numpy as np
import pytest
import serial

import mocks
from drivers import CompassBoard, ManualClock, open_board
from mocks.firmware import SimulatedBoard

mocks.register()


def pytest_configure(config) -> None:
    """Under PYTHONDONTWRITEBYTECODE, the project compiled once for every process the tests start.

    Many tests run compass-bench, a simulator or a kill harness in a child process; with bytecode
    caching off each child compiled every module it imported from source (about a third of a short
    command's time). The controller compiles the project into a folder of its own and names it in
    PYTHONPYCACHEPREFIX, which the xdist workers and every child inherit: nothing is written beside the
    sources, as the setting asks, and nothing is compiled twice.
    """
    import os
    import sys
    if not sys.flags.dont_write_bytecode or hasattr(config, "workerinput") or os.environ.get("PYTHONPYCACHEPREFIX"):
        return
    import compileall
    import re
    import shutil
    import tempfile
    from pathlib import Path
    prefix = tempfile.mkdtemp(prefix="compass-test-pycache.")
    sys.pycache_prefix = prefix
    root = Path(__file__).resolve().parents[1]
    not_modules = re.compile(r"[/\\](build|c)[/\\]")  # the C sources and build output
    for package in ("bench", "drivers", "firmware_protocol", "mocks", "tools", "tests", "benchmarks"):
        compileall.compile_dir(root / package, quiet=2, rx=not_modules)
    os.environ["PYTHONPYCACHEPREFIX"] = prefix
    config.add_cleanup(lambda: shutil.rmtree(prefix, ignore_errors=True))


LINKS = ("serial", "i2c")


def open_sim(url: str = "mock://", clock: ManualClock | None = None, link: str = "serial",
             **kwargs) -> tuple[CompassBoard, SimulatedBoard]:
    """A CompassBoard on the simulated board ``url`` describes, driver and board on one simulated clock.

    ``link="serial"``: through pyserial's mock:// handler; ``link="i2c"``: the same board as an
    I2C target on the fake smbus2 bus (``mock-i2c://``), through the real I2C driver.
    """
    clock = clock or ManualClock()
    if link == "i2c":
        from mocks.i2c import bus_for_url
        i2c_url = "mock-i2c://" + url.split("://", 1)[1]
        bus, address = bus_for_url(i2c_url, clock=clock)
        board = open_board(i2c_url, clock=clock, i2c_bus=bus, i2c_address=address, **kwargs)
        return board, bus.target.board
    port = serial.serial_for_url(url, clock=clock)
    board = open_board(url, clock=clock, serial_instance=port, **kwargs)
    return board, port.simulation


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    """compass-bench ``argv`` in process: (exit code, stdout, stderr)."""
    from bench.cli import main
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def wrap_deg(x) -> np.ndarray:
    """Angle differences into -180..180 degrees."""
    return (np.asarray(x, dtype=float) + 180.0) % 360.0 - 180.0


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture(params=LINKS)
def link(request) -> str:
    """Board-level tests take this to run over both links."""
    return request.param


def _local_postgres_bin() -> str | None:
    import glob
    import shutil
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if found:
        return found[-1].rsplit("/", 1)[0]
    initdb = shutil.which("initdb")
    return initdb.rsplit("/", 1)[0] if initdb else None


@pytest.fixture(scope="session")
def postgres_admin_url() -> str | None:
    """$COMPASS_TEST_POSTGRES, or a throwaway server of our own when PostgreSQL is installed here."""
    import os
    import shutil
    import socket
    import subprocess
    url = os.environ.get("COMPASS_TEST_POSTGRES")
    if url:
        yield url
        return
    import tempfile
    bin_dir = _local_postgres_bin()
    if bin_dir is None:
        yield None
        return
    work = tempfile.mkdtemp(prefix="compass-test-pg.")  # not under pytest's 0700 folder: postgres must enter it
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    as_root = os.geteuid() == 0

    def run(*args: str) -> None:
        command = " ".join(args)
        if as_root:  # the server refuses to run as root: as the postgres user, as .ci/run does
            shutil.chown(work, "postgres")
            subprocess.run(["su", "postgres", "-s", "/bin/sh", "-c", command], check=True, capture_output=True)
        else:
            subprocess.run(["sh", "-c", command], check=True, capture_output=True)

    try:
        run(f"{bin_dir}/initdb", "-D", f"{work}/data", "-A", "trust", "-U", "postgres")
        run(f"{bin_dir}/pg_ctl", "-D", f"{work}/data", "-o",
            f"'-p {port} -k {work} -c listen_addresses=127.0.0.1'", "-l", f"{work}/log", "-w", "start")
    except (subprocess.CalledProcessError, KeyError, LookupError, OSError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        yield f"unstartable:{bin_dir}: {detail.decode(errors='replace').strip()[:200] or exc}"
        shutil.rmtree(work, ignore_errors=True)
        return
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        try:
            run(f"{bin_dir}/pg_ctl", "-D", f"{work}/data", "-m", "fast", "stop")
        except (subprocess.CalledProcessError, OSError):
            pass
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path) -> str:
    """A fresh, empty results database of each kind. PostgreSQL comes from $COMPASS_TEST_POSTGRES
    (.ci/run starts a server and sets it) or a server started here when PostgreSQL is installed;
    under CI a missing server is a failure, not a skip."""
    import os
    import uuid
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'results.sqlite'}"
        return
    admin = request.getfixturevalue("postgres_admin_url")
    if admin and admin.startswith("unstartable:"):
        if os.environ.get("CI"):
            pytest.fail(f"CI needs a PostgreSQL server, and one could not be started: {admin[12:]}")
        pytest.skip(f"PostgreSQL is installed but a test server could not be started: {admin[12:]}")
    if not admin:
        if os.environ.get("CI"):
            pytest.fail("CI needs a PostgreSQL server: .ci/run starts one and sets COMPASS_TEST_POSTGRES")
        pytest.skip("PostgreSQL is not installed here (no initdb): install it, or set "
                    "COMPASS_TEST_POSTGRES=postgresql://user@host:port/db, to test the PostgreSQL results store")
    import psycopg
    name = f"compass_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    base, _, _ = admin.rpartition("/")
    yield f"{base}/{name}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
