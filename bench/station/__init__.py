"""The production station: the run (station), stages, limits, outcome, results, power switches, the
chamber run (a board in a climatic chamber), and the one registry of names and URL schemes (registry:
ports, stages, power switches, chambers; ports opens a board by its port string).

May import: everything below it (drivers, firmware_protocol, bench.algorithms, bench.records,
bench.procedures, bench.common), and mocks only to start or turn a simulator (stages, ports). Never
imports bench.reports, bench.integrations, bench.cli or bench.web: the registry names the integrations'
schemes as ``module:function`` and loads them only when asked (docs/plugins.md).
"""

DEFAULT_DB_URL = "sqlite:///compass-results.sqlite"  # the results store's (bench.station.results), here where the
# command line's help can name it without loading the store (issue 28, start-up)
