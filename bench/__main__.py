"""`python -m bench`: the same program as the `compass-bench` entry point."""

import sys

from bench.cli.app import main

sys.exit(main())
