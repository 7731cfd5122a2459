"""The dataclasses made from the precompiled method code are the classes dataclasses makes itself.

Truth is the standard library: a fresh interpreter with the cache off ($COMPASS_DATACLASS_CACHE=0) makes every
class with dataclasses' own compile, and each method's bytecode, constants, names, defaults and annotations,
each class's fields and parameters, must be the same as with the cache.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tools import gen_dataclass_code

ROOT = Path(__file__).resolve().parents[2]

_DESCRIBE = """
import dataclasses, importlib, json, sys
METHODS = ("__init__", "__repr__", "__eq__", "__hash__", "__setattr__", "__delattr__")


def fingerprint(fn, module):
    fn = getattr(fn, "__wrapped__", fn)  # __repr__ is wrapped against recursion
    code = fn.__code__
    return {
        "code": code.co_code.hex(), "consts": repr(code.co_consts), "names": code.co_names,
        "varnames": code.co_varnames, "freevars": code.co_freevars, "name": code.co_name,
        "qualname": fn.__qualname__, "defaults": repr(fn.__defaults__), "annotations": repr(fn.__annotations__),
        "closure": repr([c.cell_contents for c in fn.__closure__ or ()]),
        "globals": fn.__globals__ is vars(module), "file": code.co_filename,
    }


def shown(value):
    return "MISSING" if value is dataclasses.MISSING else repr(value)


def field(f):
    return (f.name, repr(f.type), shown(f.default), shown(f.default_factory), f.repr, f.compare, f.hash, f.init)


out = {}
for module in map(importlib.import_module, sys.argv[1:]):
    for name, cls in sorted(vars(module).items()):
        if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == module.__name__:
            out[f"{module.__name__}.{name}"] = {
                "methods": {m: fingerprint(cls.__dict__[m], module) for m in METHODS if cls.__dict__.get(m)},
                "params": repr(cls.__dataclass_params__), "match_args": cls.__match_args__,
                "fields": [field(f) for f in dataclasses.fields(cls)], "hash_is_none": cls.__hash__ is None,
            }
print(json.dumps(out))
"""


def _described(cache: str) -> dict[str, dict]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # the cache loads from bytecode
    env["COMPASS_DATACLASS_CACHE"] = cache
    done = subprocess.run([sys.executable, "-c", _DESCRIBE, *gen_dataclass_code.MODULES], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=60, check=True)
    described: dict[str, dict] = json.loads(done.stdout)
    return described


def test_the_classes_are_the_ones_dataclasses_makes_without_the_cache() -> None:
    cached, compiled = _described("1"), _described("0")
    sources = [(ROOT / f"{name.replace('.', '/')}.py").read_text(encoding="utf-8")
               for name in gen_dataclass_code.MODULES]
    assert len(compiled) == sum(s.count("\n@dataclass") for s in sources) and compiled.keys() == cached.keys()
    for name, own in compiled.items():
        ours = cached[name]
        for method, fingerprint in own["methods"].items():
            assert fingerprint["file"] == "<string>"  # compiled by dataclasses itself
            assert ours["methods"][method]["file"].endswith("dataclass_code.py"), (name, method)  # from the cache
            assert {k: v for k, v in ours["methods"][method].items() if k != "file"} == \
                   {k: v for k, v in fingerprint.items() if k != "file"}, (name, method)
        assert ours["methods"].keys() == own["methods"].keys()
        assert {k: v for k, v in ours.items() if k != "methods"} == {k: v for k, v in own.items() if k != "methods"}


def test_the_cache_is_current() -> None:
    assert gen_dataclass_code.TARGET.read_text(encoding="utf-8") == gen_dataclass_code.render(), \
        "firmware_protocol/dataclass_code.py is out of date: run python -m tools.gen_dataclass_code"
