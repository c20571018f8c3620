"""Upstream chatter a qvla user never needs, silenced around the calls that make it.

onnxscript logs through `logging` from its converters (a refused conversion, with a traceback) and
its optimizer ("Skipping constant folding for op Split ...", once per node): qvla checks the
outcome of each call itself and reports one line, so those records are noise on a user's terminal.
"""

from __future__ import annotations

import contextlib
import logging


@contextlib.contextmanager
def quiet_logger(name: str = "onnxscript", level: int = logging.CRITICAL):
    """Records of logger `name` (and its children) below `level` are dropped inside the block."""
    logger = logging.getLogger(name)
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)
