"""Procedures over a board: a CompassBoard (drivers/) and the algorithms, orchestrated.

One module per procedure: measure (flip, offset, feedback, coil tempcos), capture (rotation captures
and their files), turn (capture while a table turns), streaming, characterise, chamber. They run the
same on a real board and on the simulator, and know nothing of either.
May import: drivers, firmware_protocol, bench.algorithms, bench.records, bench.common.
Never imports bench.station, bench.reports, bench.integrations, bench.cli or bench.web.
"""
