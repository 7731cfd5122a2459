"""The simulated firmware's refusal: raised inside a handler, answered as an ERROR reply (PROTOCOL.md §4.20)."""

from __future__ import annotations

from firmware_protocol import messages as m


class BoardError(Exception):
    """Raised inside a handler; the dispatcher turns it into an ERROR reply with this code and detail."""

    def __init__(self, code: m.ErrorCode, detail: int = 0) -> None:
        super().__init__(code.name)
        self.code = code
        self.detail = detail
