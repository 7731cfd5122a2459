"""mocks/config_types.py is the KEYS table spelt as a TypedDict: it must say what the table says."""

from __future__ import annotations

import typing

from mocks.config import KEYS, build_config
from mocks.config_types import MockConfig
from tools import gen_mock_config


def test_generated_module_is_up_to_date() -> None:
    assert gen_mock_config.TARGET.read_text(encoding="utf-8") == gen_mock_config.render(), \
        "mocks/config_types.py is out of date: run python -m tools.gen_mock_config"


def test_every_key_has_its_kind() -> None:
    hints = typing.get_type_hints(MockConfig)
    assert set(hints) == {spec.name for spec in KEYS}
    for spec in KEYS:
        assert hints[spec.name] is spec.kind, spec.name


def test_a_built_configuration_holds_every_typed_key_with_a_value_of_its_kind() -> None:
    config = build_config({"profile": "worst", "seed": "7"})
    for name, kind in typing.get_type_hints(MockConfig).items():
        assert isinstance(config[name], kind), (name, config[name])  # type: ignore[literal-required]
