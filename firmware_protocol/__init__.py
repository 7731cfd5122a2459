"""The wire contract between host and compass board: pure codec, no I/O.

PROTOCOL.md beside this file is normative; this package implements it and the
JSON files in vectors/ pin its bytes for every implementation (Python and C).
"""

PROTOCOL_VERSION = 1
