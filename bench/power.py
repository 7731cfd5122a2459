"""Power switches: what a station uses to power-cycle a board in its fixture.

A board that stopped answering (firmware hung, a brown-out that latched, a write cut short) is
brought back by switching its supply off and on; after a calibration write, a power cycle proves
the record survives it. The station needs only :class:`PowerSwitch`; which switch a fixture has is
named by a spec string (``--power SPEC``, ``power = "SPEC"`` in a station file's ``[[fixture]]``):

- ``mock``: the in-process simulated board behind a ``mock://`` or ``mock-i2c://`` port, switched directly;
- ``mock-control:HOST:PORT``: a simulator process (``compass-bench mock --pty/--tcp``) through its control
  endpoint (the ``control:`` line it prints; PROTOCOL.md §8, ``power off|on|cycle|state``);
- further schemes registered with :func:`register_scheme` (the labgrid integration adds its power drivers).

Every wait is on the switch's clock (the board's, injectable), and every request to a switch has a
deadline: a switch that does not answer is a :class:`PowerError`, never a hang.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from drivers import Clock, CompassBoard, CompassError, PortSpecError, SystemClock

DEFAULT_OFF_S = 1.0  # long enough for a real board's supply capacitors to drain and its MCU to see a clean reset
CONTROL_TIMEOUT_S = 5.0


class PowerError(CompassError):
    """The power switch failed or refused: the board's supply is in an unknown state."""

    exit_code = 3


class PowerSpecError(PortSpecError):
    """The power switch spec is not one this tool knows (a user's mistake: exit code 2)."""


@runtime_checkable
class PowerSwitch(Protocol):
    """A board's supply, switched. ``name`` says which switch in messages and records."""

    name: str

    def on(self) -> None:
        """Switch the supply on (nothing when it is on)."""

    def off(self) -> None:
        """Switch the supply off."""

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        """Off, ``off_s`` seconds on the switch's clock, on. The board then boots: waiting for it is the caller's."""


def cycle_by_off_on(switch: PowerSwitch, clock: Clock, off_s: float) -> None:
    """The usual ``cycle``: off, wait ``off_s`` on ``clock``, on."""
    if not off_s >= 0:
        raise ValueError(f"off time {off_s!r} s: must be 0 or more")
    switch.off()
    clock.sleep(off_s)
    switch.on()


class SimulationPowerSwitch:
    """The supply of an in-process simulated board (a ``mocks.SimulatedBoard``), switched directly."""

    def __init__(self, simulation: Any, clock: Clock | None = None, name: str = "mock") -> None:
        self.simulation = simulation
        self.clock: Clock = clock or simulation.clock
        self.name = name
        self.cycles = 0

    def on(self) -> None:
        self.simulation.power_on()

    def off(self) -> None:
        self.simulation.power_off()

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


class ControlPowerSwitch:
    """The supply of a simulator process, through its control endpoint (``power off|on``, PROTOCOL.md §8).

    One TCP connection per request, each with a deadline: the endpoint may be restarted between them.
    """

    def __init__(self, host: str, port: int, *, clock: Clock | None = None,
                 timeout_s: float = CONTROL_TIMEOUT_S) -> None:
        self.host, self.port = host, port
        self.clock: Clock = clock or SystemClock()
        self.timeout_s = timeout_s
        self.name = f"mock-control:{host}:{port}"
        self.cycles = 0

    def request(self, line: str) -> dict[str, Any]:
        """Send one ``power ...`` line; the endpoint's JSON state. Raises PowerError on any failure."""
        address = f"{self.host}:{self.port}"
        try:
            with socket.create_connection((self.host.strip("[]"), self.port), timeout=self.timeout_s) as sock:
                sock.sendall(line.encode("ascii") + b"\n")
                answer = sock.makefile("rb").readline().decode("utf-8", "replace").strip()
        except TimeoutError:
            raise PowerError(f"power switch {address}: no answer within {self.timeout_s:g} s") from None
        except OSError as exc:
            raise PowerError(f"power switch {address}: {exc.strerror or exc}") from None
        if not answer.startswith("ok"):
            raise PowerError(f"power switch {address}: {line!r} refused: {answer or 'connection closed'}")
        try:
            state = json.loads(answer[2:].strip())
        except ValueError:
            raise PowerError(f"power switch {address}: unexpected answer {answer!r} (not a simulator's control "
                             f"endpoint?)") from None
        return state if isinstance(state, dict) else {}

    def on(self) -> None:
        self.request("power on")

    def off(self) -> None:
        self.request("power off")

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


# a scheme's factory gets the text after "SCHEME:" (or "" for a bare name), the board in the fixture and a clock
SchemeFactory = Callable[[str, CompassBoard | None, Clock | None], PowerSwitch]
SCHEMES: dict[str, SchemeFactory] = {}


def register_scheme(scheme: str, factory: SchemeFactory) -> None:
    """Let :func:`open_power_switch` open ``SCHEME:REST`` (or the bare ``SCHEME``) with ``factory``."""
    SCHEMES[scheme] = factory


def _mock_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    if rest:
        raise PowerSpecError("--power mock takes nothing after it")
    sim = None
    if board is not None:
        from .stages import simulation_behind  # bench starts and turns simulators; mocks never imports bench
        sim = simulation_behind(board)
    if sim is None:
        raise PowerSpecError("--power mock switches the in-process simulated board: use it with --port mock://... "
                             "or mock-i2c://...; for a simulator process use --power mock-control:HOST:PORT")
    return SimulationPowerSwitch(sim, clock)


def _control_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) <= 65535:
        raise PowerSpecError(f"--power mock-control:{rest}: expected mock-control:HOST:PORT, the 'control:' "
                             f"line of compass-bench mock")
    return ControlPowerSwitch(host, int(port_text), clock=clock)


class DriverPowerSwitch:
    """A supply switched by a driver with ``on()`` and ``off()``: a labgrid power driver (``PowerProtocol``:
    ExternalPowerDriver, a PDU, a USB hub port). ``cycle`` is off, a wait on the station's clock, on."""

    def __init__(self, driver: Any, clock: Clock, name: str) -> None:
        self.driver = driver
        self.clock = clock
        self.name = name
        self.cycles = 0

    def _switch(self, what: str) -> None:
        try:
            getattr(self.driver, what)()
        except Exception as exc:  # a labgrid driver raises what its backend raises (ExecutionError, OSError, ...)
            text = " ".join(str(getattr(exc, "msg", None) or exc).split())
            raise PowerError(f"power switch {self.name}: {what} failed: {type(exc).__name__}: {text}") from None

    def on(self) -> None:
        self._switch("on")

    def off(self) -> None:
        self._switch("off")

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


def _labgrid_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    try:  # the labgrid extra, imported only when a labgrid switch is asked for
        from .labgrid_driver import power_driver
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in ("labgrid", "attr"):
            raise
        raise PowerSpecError("--power labgrid: labgrid is not installed here: pip install "
                             "'kmz-compass-bench[labgrid]'") from None
    try:
        driver, name = power_driver(rest, board)
    except PortSpecError as exc:
        raise PowerSpecError(f"--power labgrid:{rest}: {exc}" if rest else str(exc)) from None
    return DriverPowerSwitch(driver, clock or (board.clock if board is not None else SystemClock()), name)


register_scheme("mock", _mock_switch)
register_scheme("mock-control", _control_switch)
register_scheme("labgrid", _labgrid_switch)  # labgrid's power drivers (bench.labgrid_driver)


def _factory(spec: str) -> tuple[SchemeFactory, str]:
    scheme, _, rest = spec.partition(":")
    factory = SCHEMES.get(scheme)
    if factory is None:
        known = ", ".join(f"{s}" if s == "mock" else f"{s}:..." for s in sorted(SCHEMES))
        raise PowerSpecError(f"--power {spec!r}: unknown power switch; expected one of {known}")
    return factory, rest


def check_spec(spec: str) -> None:
    """Raise PowerSpecError unless ``spec`` names a known kind of switch (nothing is opened or switched)."""
    _factory(spec)


def open_power_switch(spec: str, board: CompassBoard | None = None, clock: Clock | None = None) -> PowerSwitch:
    """The power switch ``spec`` names, for the board in that fixture.

    Raises:
        PowerSpecError: an unknown scheme or a malformed spec (names what would be right).
    """
    factory, rest = _factory(spec)
    return factory(rest, board, clock if clock is not None else (board.clock if board is not None else None))
