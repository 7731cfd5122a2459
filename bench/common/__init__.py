"""What every layer of bench/ shares: progress on long work and the one way a file is written.

May import: the standard library, numpy, firmware_protocol. Nothing else of bench.
"""
