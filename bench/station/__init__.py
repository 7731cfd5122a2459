"""The production station: the run (station), stages, limits, outcome, results, power switches.

May import: everything below it (drivers, firmware_protocol, bench.algorithms, bench.records,
bench.procedures, bench.common, bench.reports), and mocks only to start or turn a simulator (stages,
schemes), and the chamber run (a board in a climatic chamber). Never imports bench.cli or bench.web.
"""
