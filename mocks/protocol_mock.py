"""pyserial URL handler for ``mock://``: a simulated board behind a real pyserial object.

pyserial finds this module as ``<package>.protocol_mock`` once ``mocks`` is in
``serial.protocol_handler_packages``; the host's serial driver then runs unchanged.
"""

from __future__ import annotations

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from .config import parse_mock_url
from .firmware import Clock, SimulatedBoard


class Serial(SerialBase):
    """A pyserial port whose far end is a :class:`SimulatedBoard`."""

    def __init__(self, *args, clock: Clock | None = None, simulation: SimulatedBoard | None = None,
                 **kwargs) -> None:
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
            self.simulation = SimulatedBoard(config, clock=self._clock)
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        super().close()

    def _reconfigure_port(self) -> None:
        pass

    def _require_open(self) -> SimulatedBoard:
        if not self.is_open or self.simulation is None:
            raise PortNotOpenError()
        return self.simulation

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
