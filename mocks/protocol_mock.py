"""pyserial URL handler for ``mock://``: a simulated board behind a real pyserial object.

pyserial finds this module as ``<package>.protocol_mock`` once ``mocks`` is in
``serial.protocol_handler_packages``; the host's serial driver then runs unchanged.
"""

from __future__ import annotations

import errno
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from firmware_protocol.clock import Clock

from .config import parse_mock_url
from .firmware import SimulatedBoard

# boards with unplug_after: the same simulated board comes back when its port is replugged
_UNPLUGGABLE: dict[str, tuple[SimulatedBoard, float | None]] = {}  # url -> (board, replugged at; None: plugged)


def _gone() -> SerialException:
    return SerialException("device reports readiness to read but returned no data (device disconnected or "
                           "multiple access on port?)")


class Serial(SerialBase):
    """A pyserial port whose far end is a :class:`SimulatedBoard`."""

    is_open: bool  # set by SerialBase

    def __init__(self, *args: Any, clock: Clock | None = None, simulation: SimulatedBoard | None = None,
                 **kwargs: Any) -> None:
        self.simulation: SimulatedBoard | None = simulation
        self._clock = clock
        self._rx = bytearray()
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.simulation is None:
            _, config = parse_mock_url(self._port)  # MockConfigError is a ValueError: a bad port string
            known = _UNPLUGGABLE.get(self._port)
            if known is not None:
                board, back_at = known
                if back_at is not None:
                    if back_at == float("inf") or board.clock.monotonic() < back_at:
                        raise SerialException(errno.ENOENT, f"could not open port {self._port}: [Errno 2] No such "
                                                            f"file or directory")
                    board.power_cycle()  # replugged: a USB-powered board boots again
                    _UNPLUGGABLE[self._port] = (board, None)
                self.simulation = board
            else:
                self.simulation = SimulatedBoard(config, clock=self._clock)
                if config["unplug_after"]:
                    _UNPLUGGABLE[self._port] = (self.simulation, None)
                    self.simulation.unplug_plan = (config["unplug_after"], config["replug_after"])
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        super().close()

    def _reconfigure_port(self) -> None:
        pass

    def _require_open(self) -> SimulatedBoard:
        if not self.is_open or self.simulation is None:
            raise PortNotOpenError()
        sim = self.simulation
        plan = sim.unplug_plan
        if plan is not None:
            after, replug = plan
            state = _UNPLUGGABLE.get(self._port)
            if state is not None and state[1] is not None:
                raise _gone()
            if sim.commands >= after:
                sim.unplug_plan = None  # it happens once
                _UNPLUGGABLE[self._port] = (sim, sim.clock.monotonic() + replug if replug else float("inf"))
                raise _gone()
        return sim

    def _pump(self) -> None:
        sim = self._require_open()
        self._rx += sim.read_output()

    @property
    def in_waiting(self) -> int:
        self._pump()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        sim = self._require_open()
        clock = sim.clock
        deadline = None if self._timeout is None else clock.monotonic() + self._timeout
        self._pump()
        while len(self._rx) < size:
            now = clock.monotonic()
            if deadline is not None and now >= deadline:
                break
            due = sim.next_output_time()
            wake = deadline if due is None else (due if deadline is None else min(due, deadline))
            if wake is None:
                break  # nothing will ever arrive and no timeout: return what there is
            clock.sleep(max(wake - now, 0.0))
            self._pump()
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def write(self, data: bytes) -> int:
        sim = self._require_open()
        sim.receive(bytes(data))
        return len(data)

    def reset_input_buffer(self) -> None:
        self._pump()
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        self._require_open()

    @property
    def out_waiting(self) -> int:
        return 0
