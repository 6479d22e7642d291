"""``python -m farnav.bench``: the benchmark harness's command line."""

import sys

from .cli import main

sys.exit(main())
