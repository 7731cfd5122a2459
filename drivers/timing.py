"""The link timing defaults, stated once: a reply's deadline and a booting board's silence.

Kept in a module of their own, free of imports, so that the command line's help and defaults read them
without loading pyserial and the codec (drivers.transport and drivers.board re-export them).
"""

DEFAULT_TIMEOUT_S = 0.25  # PROTOCOL.md §6: board answers within 20 ms plus the command's work
DEFAULT_RESET_WAIT_S = 3.0  # boot time (PROTOCOL.md §3.5: at most 2 s) and a USB-CDC board's re-enumeration
