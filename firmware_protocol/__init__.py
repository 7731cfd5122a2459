"""The wire contract between host and compass board: pure codec, no I/O.

PROTOCOL.md beside this file is normative; this package implements it and the
JSON files in vectors/ pin its bytes for every implementation (Python and C).
"""

PROTOCOL_VERSION = 1
"""The codec's default header version (the vectors are written in it)."""
PROTOCOL_VERSIONS = (1, 2)
"""Every version PROTOCOL.md defines; version 2 adds a board's own max_payload (§2.4)."""
HIGHEST_VERSION = max(PROTOCOL_VERSIONS)
