"""Stage scale: bench.scale, the compiler on a >= 100M-parameter random VLA (scale.json).

bench/scale.py keeps its own resume key (its model and measurements), so it runs as a subprocess
(`python -m bench.scale`) with --resume passed through."""

from __future__ import annotations

import subprocess
import sys

from bench.context import Bench, rel
from bench.resume import REPO, log


def run(b: Bench) -> None:
    command = [sys.executable, "-m", "bench.scale", "--out", rel(b.out / "scale.json"),
               "--build", rel(b.build / "scale")] + (["--resume"] if b.args.resume else [])
    log("scale: " + " ".join(command))
    rc = subprocess.run(command, cwd=REPO).returncode
    if rc != 0:
        log(f"scale stage failed (exit {rc})")
