"""Reports: per-board HTML and JSON, station summaries, characterisation files, plots.

May import: bench.algorithms, bench.records, bench.procedures (result types), bench.common, and the
station's result types (bench.station.outcome, bench.station.results). Never imports bench.cli or bench.web.
"""
