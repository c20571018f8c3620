"""`python -m bench.real_graphs [--policy P] [--full] ...` from the repo root (the method: __init__.py)."""

import sys

from bench.real_graphs.runner import main

sys.exit(main())
