"""`python -m bench.real_graphs [--policy P] [--full] ...` from the repo root (the method: __init__.py)."""

import sys
from pathlib import Path

if not __package__:  # run as a folder, `python bench/real_graphs ...`: import as `python -m bench.real_graphs`
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.real_graphs.runner import main  # noqa: E402

sys.exit(main())
