"""Algorithms of AN00022 as pure functions over numpy arrays: no I/O, no boards, no files.

Holds signal conditioning (§5), direction (§6), the interference fits (§7), true north (§8), tilt (§9),
the error budget (§10), the KMZ52 data-sheet figures and the perturbation matrix for real captures.
May import: numpy, the standard library, firmware_protocol, and each other. Nothing else of the project.
"""
