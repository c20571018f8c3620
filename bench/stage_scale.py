"""Stage scale: bench/scale.py, the compiler on a >= 100M-parameter random VLA (scale.json).

scale.py keeps its own resume key (its model and measurements), so it runs as a subprocess with
--resume passed through."""

from __future__ import annotations

import subprocess
import sys

from bench.context import Bench, rel
from bench.resume import BENCH, REPO, log


def run(b: Bench) -> None:
    command = [sys.executable, str(BENCH / "scale.py"), "--out", rel(b.out / "scale.json"),
               "--build", rel(b.build / "scale")] + (["--resume"] if b.args.resume else [])
    log("scale: " + " ".join(command))
    rc = subprocess.run(command, cwd=REPO).returncode
    if rc != 0:
        log(f"scale stage failed (exit {rc})")
