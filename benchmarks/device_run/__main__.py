"""``python -m benchmarks.device_run``: see ``benchmarks.device_run``."""

import sys

from benchmarks.device_run import cli

sys.exit(cli.main())
