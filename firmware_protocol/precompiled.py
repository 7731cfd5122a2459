"""Dataclass methods compiled once, into a bytecode cache, instead of at every import (issue 28, start-up).

``dataclasses.dataclass`` writes each class's methods (``__init__``, ``__repr__``, ``__eq__``, ``__hash__``, a
frozen class's ``__setattr__`` and ``__delattr__``) as source text and compiles that text while the class is
made. For the codec's messages that compile was a quarter of what ``compass-bench info`` costs beyond numpy.
``firmware_protocol/dataclass_code.py`` holds those very texts as Python source (``tools/gen_dataclass_code.py``
writes it), so their code comes from its ``.pyc``: while :func:`cached` is in effect, a method whose text is
there is made from that code, with the globals and locals dataclasses gives it; any other text is compiled as
before. The classes are the ones ``dataclass`` makes, only without the compile (tests/firmware_protocol/
test_precompiled.py holds them against classes made without the cache). Pure: no I/O beyond the import.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import types
from collections.abc import Callable
from typing import Any

DISABLE_VARIABLE = "COMPASS_DATACLASS_CACHE"
"""Set to 0 to compile every dataclass method as dataclasses does (to compare, or to generate the cache)."""

seen_texts: list[str] | None = None
"""When a list (tools/gen_dataclass_code.py), every method text made while the cache is in effect is added."""


def method_text(name: str, args: Any, body: Any, locals: dict[str, Any], return_type: Any) -> str:
    """The source ``dataclasses._create_fn`` (Python 3.11 and 3.12) compiles for one method.

    ``locals`` is completed as ``_create_fn`` completes it (``_return_type``).
    """
    return_annotation = ""
    if return_type is not dataclasses.MISSING:
        locals["_return_type"] = return_type
        return_annotation = "->_return_type"
    body_text = "\n".join(f"  {b}" for b in body)
    text = f" def {name}({','.join(args)}){return_annotation}:\n{body_text}"
    return f"def __create_fn__({', '.join(locals.keys())}):\n{text}\n return {name}"


class Cached:
    """While open, ``dataclasses`` makes the methods whose text ``code`` holds from that code."""

    def __init__(self, code: dict[str, types.CodeType]) -> None:
        self._code = code
        self._compile: Callable[..., Any] | None = None

    def open(self) -> Cached:
        """Put the cache in front of dataclasses' compile; nothing where this Python's dataclasses differs."""
        compile_method = getattr(dataclasses, "_create_fn", None)
        if compile_method is None:
            return self  # a Python whose dataclasses builds its methods otherwise: compiled as it does
        self._compile = compile_method

        def create_fn(name: str, args: Any, body: Any, *, globals: dict[str, Any] | None = None,
                      locals: dict[str, Any] | None = None, return_type: Any = dataclasses.MISSING) -> Any:
            local_values = {} if locals is None else locals
            text = method_text(name, args, body, local_values, return_type)
            if seen_texts is not None:
                seen_texts.append(text)
            code = self._code.get(text)
            if code is None or globals is None:
                return compile_method(name, args, body, globals=globals, locals=local_values,
                                      return_type=return_type)
            return types.FunctionType(code, globals)(**local_values)  # what exec(text, globals) would define

        dataclasses._create_fn = create_fn  # type: ignore[attr-defined]
        return self

    def close(self) -> None:
        """Let dataclasses compile every method itself again."""
        if self._compile is not None:
            dataclasses._create_fn = self._compile  # type: ignore[attr-defined]
            self._compile = None


def _loads_compiled() -> bool:
    """Whether dataclass_code loads from its bytecode.

    Compiled from source at every start (bytecode off and none written), the whole cache costs more than the
    methods it saves compiling.
    """
    if not sys.dont_write_bytecode:
        return True  # written at its first import where it is not there yet
    from importlib.util import cache_from_source
    return os.path.exists(cache_from_source(os.path.join(os.path.dirname(__file__), "dataclass_code.py")))


def cached() -> Cached:
    """The cache of firmware_protocol/dataclass_code.py, opened: ``close()`` it after the module's dataclasses.

    With $COMPASS_DATACLASS_CACHE=0, or without its bytecode where none may be written, every method is
    compiled, as without the cache.
    """
    if os.environ.get(DISABLE_VARIABLE) == "0" or not _loads_compiled():
        return Cached({}).open()
    from .dataclass_code import CODE
    return Cached(CODE).open()
