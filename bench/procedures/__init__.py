"""Procedures over a board: a CompassBoard (drivers/) and the algorithms, orchestrated.

One module per procedure: measure (flip, offset, feedback, coil tempcos), capture (rotation captures
and their files), turn (capture while a table turns), streaming, characterise, chamber. They run the
same on a real board and on the simulator, and know nothing of either. What they keep about a board
between calls (the trusted flip offset, the feedback loop) is its BoardSession (measure), kept on the
board object the caller holds; no procedure keeps module-level state.
May import: drivers, firmware_protocol, bench.algorithms, bench.records, bench.common.
Never imports bench.station, bench.reports, bench.integrations, bench.cli or bench.web.
"""
