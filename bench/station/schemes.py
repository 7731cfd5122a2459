"""Device specs ``SCHEME[:REST]`` for the station's other instruments (``--power``, ``--chamber``).

Each kind of instrument opens its specs through a :class:`SchemeRegistry`, its view of the one
registry (bench.station.registry, docs/plugins.md); the two simulator schemes every kind
has (``mock``: the in-process simulated board; ``mock-control:HOST:PORT``: a simulator process's
control endpoint, PROTOCOL.md §8) share their parsing and the endpoint's one-line request here.
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from bench.station import registry
from bench.station.registry import Kind
from drivers import Clock, CompassBoard

T = TypeVar("T")
# a scheme's factory gets the text after "SCHEME:" (or "" for a bare name), the board and a clock
Factory = Callable[[str, CompassBoard | None, Clock | None], T]


class SchemeRegistry(Generic[T]):
    """One kind of instrument's view of the one registry (bench.station.registry): ``--power mock``, ``--power
    labgrid``; ``flag``, ``noun`` and ``error`` are its words and its exception for a spec it does not know."""

    def __init__(self, kind: Kind, flag: str, noun: str, error: type[Exception]) -> None:
        self.kind, self.flag, self.noun, self.error = kind, flag, noun, error

    def register(self, scheme: str, factory: Factory[T]) -> None:
        registry.register(self.kind, scheme, factory)

    def scheme(self, spec: str) -> tuple[registry.Scheme, str]:
        """``spec``'s scheme (not loaded yet) and the text after ``SCHEME:``; raises ``error`` for an unknown one."""
        name, rest = registry.split(spec)
        found = registry.find(self.kind, name)
        if found is None:
            known = ", ".join(s if s == "mock" else f"{s}:..."
                              for s, entry in sorted(registry.schemes(self.kind).items()) if entry.listed)
            raise self.error(f"{self.flag} {spec!r}: unknown {self.noun}; expected one of {known}")
        return found, rest

    def factory(self, spec: str) -> tuple[Factory[T], str]:
        """The factory of ``spec``'s scheme, imported now, and the text after ``SCHEME:``."""
        found, rest = self.scheme(spec)
        try:
            factory: Factory[T] = registry.load(found)
        except registry.MissingExtra as exc:
            raise self.error(f"{self.flag} {found.name}: {exc}") from None
        return factory, rest

    def open(self, spec: str, board: CompassBoard | None, clock: Clock | None) -> T:
        """The instrument ``spec`` names (the clock defaults to the board's)."""
        factory, rest = self.factory(spec)
        return factory(rest, board, clock if clock is not None else (board.clock if board is not None else None))


def simulation_for_mock(flag: str, rest: str, board: CompassBoard | None, does: str, error: type[Exception]) -> Any:
    """The in-process simulation behind ``board`` for a ``mock`` scheme; ``error`` (naming the fix) without one.
    ``does`` says what the instrument does to it ("switches the in-process simulated board")."""
    if rest:
        raise error(f"{flag} mock takes nothing after it")
    sim = None
    if board is not None:
        from bench.station.stages import (
            simulation_behind,  # bench starts and turns simulators; mocks never imports bench
        )
        sim = simulation_behind(board)
    if sim is None:
        raise error(f"{flag} mock {does}: use it with --port mock://... or mock-i2c://...; for a simulator "
                    f"process use {flag} mock-control:HOST:PORT")
    return sim


def control_address(flag: str, rest: str, error: type[Exception]) -> tuple[str, int]:
    """(host, port) of ``mock-control:HOST:PORT``; ``error`` naming the right form otherwise."""
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) <= 65535:
        raise error(f"{flag} mock-control:{rest}: expected mock-control:HOST:PORT, the 'control:' line of "
                    f"compass-bench mock")
    return host, int(port_text)


def control_request(host: str, port: int, line: str, timeout_s: float, what: str, error: type[Exception]) -> str:
    """Send one line to a simulator's control endpoint (one connection, a deadline); the text after ``ok``.
    Raises ``error`` ("<what> HOST:PORT: ...") for no answer, a refused connection or a refusal."""
    address = f"{host}:{port}"
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=timeout_s) as sock:
            sock.sendall(line.encode("ascii") + b"\n")
            answer = sock.makefile("rb").readline().decode("utf-8", "replace").strip()
    except TimeoutError:
        raise error(f"{what} {address}: no answer within {timeout_s:g} s") from None
    except OSError as exc:
        raise error(f"{what} {address}: {exc.strerror or exc}") from None
    if not answer.startswith("ok"):
        raise error(f"{what} {address}: {line!r} refused: {answer or 'connection closed'}")
    return answer[2:].strip()
