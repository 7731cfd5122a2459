"""The compass bench application: pure numpy algorithms, procedures over a board, and the CLI."""

__version__ = "0.1.0"
