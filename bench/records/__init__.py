"""Calibration records in use: made from a fit, checked, applied to readings (pure functions).

The record's bytes are the wire contract (firmware_protocol.calibration); this package is what the
host does with one. May import: bench.algorithms, firmware_protocol, bench.common.
"""
