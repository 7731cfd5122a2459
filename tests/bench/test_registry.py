"""One registry of names and URL schemes: plugins come in through the entry-point group, every built-in is
documented on docs/plugins.md, and the contracts hold for every built-in stage."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from bench.station import registry
from bench.station.power import PowerSpecError, open_power_switch
from bench.station.registry import Kind
from bench.station.stages import UnknownStage, open_stage
from drivers import ManualClock, PortSpecError
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]


def _install_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, entries: dict[str, str], module: str) -> None:
    """A package ``fakeplugin`` as pip would leave it: its module and a dist-info naming its entry points."""
    (tmp_path / "fakeplugin_mod.py").write_text(textwrap.dedent(module), encoding="utf-8")
    info = tmp_path / "fakeplugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fakeplugin\nVersion: 1.0\n", encoding="utf-8")
    lines = "".join(f"{name} = {value}\n" for name, value in entries.items())
    (info / "entry_points.txt").write_text(f"[{registry.GROUP}]\n{lines}", encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "fakeplugin_mod", raising=False)


PLUGIN = """
    class Switch:
        def __init__(self, outlet, clock):
            self.name, self.clock, self.log = f"fake:{outlet}", clock, []

        def on(self):
            self.log.append("on")

        def off(self):
            self.log.append("off")

        def cycle(self, off_s=1.0):
            self.off()
            self.clock.sleep(off_s)
            self.on()

    def open_switch(rest, board, clock):
        return Switch(rest, clock)

    def open_port(port, **kwargs):
        from bench.station.ports import open_port as real
        return real("mock://?profile=typical&seed=3", **kwargs)
"""


def test_a_plugin_scheme_opens_through_the_entry_point_group(tmp_path, monkeypatch) -> None:
    clock = ManualClock()
    with pytest.raises(PowerSpecError) as before:
        open_power_switch("fakepdu:3", clock=clock)
    assert "fakepdu:..." not in str(before.value)  # not among the known ones until the plugin is installed
    _install_plugin(tmp_path, monkeypatch, {"power.fakepdu": "fakeplugin_mod:open_switch"}, PLUGIN)
    switch = open_power_switch("fakepdu:3", clock=clock)
    t0 = clock.monotonic()
    switch.cycle(2.0)
    assert (switch.name, switch.log) == ("fake:3", ["off", "on"])
    assert clock.monotonic() - t0 == pytest.approx(2.0)
    # an unknown spec now names the plugin's scheme among those there are
    with pytest.raises(PowerSpecError) as after:
        open_power_switch("nosuch", clock=clock)
    assert "fakepdu:..." in str(after.value) and "mock-control:..." in str(after.value)
    assert registry.schemes(Kind.POWER)["fakepdu"].origin == "fakeplugin"


def test_a_plugin_port_scheme_serves_the_command_line(tmp_path, monkeypatch, capsys) -> None:
    _install_plugin(tmp_path, monkeypatch, {"port.fakeboard": "fakeplugin_mod:open_port"}, PLUGIN)
    code, out, err = run_cli(capsys, "info", "--json", "--port", "fakeboard:bench-3")
    assert code == 0, err
    assert '"serial_number"' in out


def test_a_built_in_wins_over_a_plugin_of_the_same_name(tmp_path, monkeypatch) -> None:
    _install_plugin(tmp_path, monkeypatch, {"power.mock": "fakeplugin_mod:open_switch"}, PLUGIN)
    found = registry.find(Kind.POWER, "mock")
    assert found is not None and found.origin == "built in"


def test_register_from_code_and_unregister() -> None:
    opened: list[str] = []

    def open_switch(rest, board, clock):
        opened.append(rest)
        return object()

    registry.register(Kind.POWER, "codepdu", open_switch)
    try:
        open_power_switch("codepdu:7", clock=ManualClock())
    finally:
        registry.unregister(Kind.POWER, "codepdu")
    assert opened == ["7"]
    with pytest.raises(PowerSpecError):
        open_power_switch("codepdu:7", clock=ManualClock())


def test_unknown_stage_and_missing_port_say_what_there_is() -> None:
    from bench.station.ports import open_port
    board = open_port("mock://?profile=typical&seed=1", clock=ManualClock())
    try:
        with pytest.raises(UnknownStage, match=r"expected mock, manual or grbl:PORT$"):
            open_stage("turntable", board)
        with pytest.raises(UnknownStage, match="needs the controller's port"):
            open_stage("grbl:", board)
    finally:
        board.close()
    with pytest.raises(PortSpecError):
        open_port("mock://?profile=no-such-profile")


def test_every_built_in_scheme_is_on_the_docs_page() -> None:
    text = (ROOT / "docs" / "plugins.md").read_text(encoding="utf-8")
    rows = {(line.split("|")[1].strip(), line.split("|")[2].strip().strip("`")) for line in text.splitlines()
            if line.startswith("| ") and line.count("|") >= 5}
    built_in = {(s.kind.value, s.name) for s in registry.BUILT_IN}
    assert built_in <= rows, sorted(built_in - rows)
    assert registry.GROUP in text


def test_every_built_in_target_exists() -> None:
    # labgrid's need the labgrid extra: imported only where it is installed
    for scheme in registry.BUILT_IN:
        if scheme.extra:
            continue
        assert callable(registry.load(scheme)), scheme
