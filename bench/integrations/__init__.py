"""Integrations with other test frameworks: OpenHTF, labgrid, pytest, and the conformance checker.

May import: everything below bench.cli (station, procedures, reports, ...). Never imports bench.cli or bench.web.
"""
