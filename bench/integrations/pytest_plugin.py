"""pytest plugin: one board-level test suite for the simulator (in CI) and a real board (on the bench).

    pytest --compass-port /dev/ttyUSB0 tests/board      # a real board
    pytest tests/board                                   # the simulated board (the default)
    pytest -p labgrid --lg-env env.yaml tests/board      # the board of a labgrid target (a RemotePlace)

Fixtures: ``compass_port``, ``compass_answer_timing`` (PROTOCOL.md §6's answer-time tolerance,
``--compass-time-scale``), ``compass_board`` (an opened CompassBoard in PROTOCOL.md §9.2's starting state:
no stream, polarity SET, compensation 0 on every fitted axis; put back there after the test, then closed) and
``compass_simulation`` (the simulated board behind an in-process mock:// port; skips on a
real board). Markers: ``needs_simulator_truth``, ``needs_stage``, ``needs_hardware`` skip with
the reason when what they need is absent; ``destructive`` (a test calibration write, RESET)
runs on a real board only with --compass-destructive (always on the simulator).
"""

from __future__ import annotations

import pytest

DEFAULT_PORT = "mock://?profile=typical&seed=1"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("compass-bench")
    group.addoption("--compass-port", default=None,
                    help=f"the board under test: a device path, pyserial URL, i2c:BUS:ADDR, mock:// (default "
                         f"{DEFAULT_PORT})")
    group.addoption("--compass-destructive", action="store_true", default=False,
                    help="also run the tests that write a test calibration (then put the board's back) and RESET "
                         "the board")
    group.addoption("--compass-stage", default=None, help="a stage for the tests that turn the board (mock, "
                                                          "manual, grbl:PORT, labgrid: the target's turntable)")
    group.addoption("--compass-time-scale", type=float, default=1.0,
                    help="the board's clock runs this many times slower than wall time (an emulator on a loaded "
                         "host): PROTOCOL.md 6's answer time is judged with it, as conformance --time-scale does "
                         "(default 1, a real board)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "needs_simulator_truth: compares with the simulated board's true parameters")
    config.addinivalue_line("markers", "needs_stage: turns the board on a stage")
    config.addinivalue_line("markers", "needs_hardware: only meaningful on a real board")
    config.addinivalue_line("markers", "destructive: writes the calibration storage or resets the board")


def _labgrid_env(config: pytest.Config) -> str | None:
    """The environment file labgrid's own pytest plugin was given (--lg-env or LG_ENV), if it is loaded."""
    if config.getoption("--compass-port") or not config.pluginmanager.hasplugin("labgrid"):
        return None
    from labgrid.pytestplugin.hooks import LABGRID_ENV_KEY
    env = config.stash.get(LABGRID_ENV_KEY, None)
    return str(env.config_file) if env is not None else None


def _port(config: pytest.Config) -> str:
    lg_env = _labgrid_env(config)
    if lg_env:
        return f"labgrid:{lg_env}"
    return config.getoption("--compass-port") or DEFAULT_PORT


def _simulated(port: str) -> bool:
    return port.lower().startswith(("mock://", "mock-i2c://"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    port = _port(item.config)
    if item.get_closest_marker("needs_simulator_truth") and not _simulated(port):
        pytest.skip(f"needs the simulator's truth; the board under test is {port}")
    if item.get_closest_marker("destructive") and not (_simulated(port) or
                                                       item.config.getoption("--compass-destructive")):
        pytest.skip("changes the board (a test calibration write or RESET): give --compass-destructive")
    if item.get_closest_marker("needs_hardware") and _simulated(port):
        pytest.skip("needs a real board: give --compass-port")
    if item.get_closest_marker("needs_stage") and not (item.config.getoption("--compass-stage") or _simulated(port)):
        pytest.skip("needs a stage: give --compass-stage")


def pytest_collection_finish(session: pytest.Session) -> None:
    """A board given with --compass-port that cannot be opened ends the run at once in one line (not one
    traceback per test): the port is tried before the first test that needs the board."""
    port = session.config.getoption("--compass-port")
    if not port or _simulated(port) or port.startswith("labgrid:") or session.config.option.collectonly:
        return
    if not any("compass_board" in getattr(item, "fixturenames", ()) for item in session.items):
        return
    from bench.station.ports import open_port
    from drivers import CompassError
    try:
        open_port(port).close()
    except (CompassError, ValueError) as exc:
        pytest.exit(f"compass-bench: the board under test cannot be opened: {exc}; without --compass-port the "
                    f"suite runs on the simulated board", returncode=pytest.ExitCode.USAGE_ERROR)


@pytest.fixture
def compass_port(request: pytest.FixtureRequest) -> str:
    return _port(request.config)


@pytest.fixture
def compass_board(request: pytest.FixtureRequest, compass_port: str):
    if compass_port.startswith("labgrid:"):  # labgrid's `target` fixture: its CompassBoardDriver opens the board
        from bench.integrations.labgrid_driver import CompassBoardDriver
        board = request.getfixturevalue("target").get_driver(CompassBoardDriver).open_board()
    else:
        from bench.station.ports import open_port
        board = open_port(compass_port)
    from bench.integrations.conformance import starting_state
    try:
        starting_state(board)  # whatever ran before (heading's loop currents, a killed stream): PROTOCOL.md 9.2
        yield board
        starting_state(board)  # a test that changed the state leaves the next one the same start
    finally:
        board.close()


@pytest.fixture
def compass_answer_timing(request: pytest.FixtureRequest):
    """How the conformance checks judge PROTOCOL.md 6's answer time (--compass-time-scale)."""
    from bench.integrations.conformance import AnswerTiming
    scale = request.config.getoption("--compass-time-scale")
    if not 1.0 <= scale <= 1000.0:
        raise pytest.UsageError(f"--compass-time-scale {scale}: must be 1 to 1000 (1 for a real board)")
    return AnswerTiming(time_scale=scale)


@pytest.fixture
def compass_simulation(compass_board):
    from bench.station.stages import simulation_behind
    sim = simulation_behind(compass_board)
    if sim is None:
        pytest.skip("the board under test is not an in-process simulation")
    return sim


@pytest.fixture
def compass_stage(request: pytest.FixtureRequest, compass_board):
    from bench.station.stages import open_stage
    spec = request.config.getoption("--compass-stage") or "mock"  # labgrid: the target's CompassTurntableDriver
    stage = open_stage(spec, compass_board)
    yield stage
    stage.close()
