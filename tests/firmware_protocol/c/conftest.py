"""The ATmega328P image and its runner, shared by the modules that test it (a runner a module)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.mcu_harness import Simavr, build, need


@pytest.fixture(scope="module")
def firmware(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ATmega328P build (COMPASS_MCU_BUILD's under CI): the .hex, the .elf, the runner."""
    need(("avr-gcc", "gcc-avr"), ("avr-objcopy", "binutils-avr"), ("simavr", "simavr"), ("make", "make"))
    for header, package in (("/usr/include/simavr/sim_avr.h", "libsimavr-dev"), ("/usr/lib/avr/include/avr/io.h",
                                                                                  "avr-libc")):
        if not Path(header).exists():
            need((header, package))  # reports the package as missing
    return build("atmega328p", tmp_path_factory.mktemp("atmega328p"))


@pytest.fixture(scope="module")
def avr(firmware: Path) -> Iterator[Simavr]:
    """The .hex under kmz_simavr for the module's tests; none of them may break a part's protocol."""
    machine = Simavr(firmware)
    try:
        yield machine
    finally:
        status, err = machine.close()
    assert status == 0 and "violation" not in err, err
