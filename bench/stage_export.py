"""Stage export: qvla-export of the checkpoint, once per denoising-step count (export.sN.json)."""

from __future__ import annotations

import time
from pathlib import Path

from bench.baselines import weight_accounting
from bench.context import Bench, checkpoint_step, rel
from bench.resume import run_once, sha256, stage_key


def export_command(b: Bench, steps: int | None) -> list[str]:
    return ["qvla-export", "--checkpoint", rel(b.args.checkpoint), "-o", rel(b.fp32_path(steps))] + (
        [] if steps is None else ["--steps", str(steps)])


def export_one(b: Bench, steps: int | None) -> None:
    from qvla_compiler.models import export  # optional: torch, not needed at the driver's start

    ckpt, out = Path(b.args.checkpoint), b.fp32_path(steps)
    command = export_command(b, steps)
    key = stage_key(command, {"checkpoint": sha256(ckpt)})

    def make() -> dict:
        start = time.perf_counter()
        if export.main(command[1:]) != 0:
            raise SystemExit(f"bench: export failed: {' '.join(command)}")
        return {"stage": "export", "key": key, "command": command, "checkpoint": rel(ckpt),
                "checkpoint_sha256": sha256(ckpt), "checkpoint_step": checkpoint_step(ckpt),
                "model": rel(out), "model_sha256": sha256(out),
                "model_bytes": weight_accounting(out)["model_bytes"],
                "seconds": round(time.perf_counter() - start, 2), "revision": b.revision}

    run_once(b, b.out / f"export.s{steps or 'default'}.json", key, make, artifacts=[(out, "model_sha256")], message=" ".join(command))


def run(b: Bench) -> None:
    for steps in dict.fromkeys(c.steps for c in b.configs):
        export_one(b, steps)
