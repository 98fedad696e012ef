"""``python -m benchmarks.vs_authors``: see ``benchmarks.vs_authors``."""

import sys

from benchmarks.vs_authors import cli

sys.exit(cli.main())
