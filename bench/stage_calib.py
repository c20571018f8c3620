"""Stage calib: qvla-calib on the float model, the one buffer every config uses (calib.json)."""

from __future__ import annotations

import time

from bench.context import Bench, rel
from bench.resume import run_once, sha256, stage_key
from qvla_compiler.runtime import calibrate


def calib_command(b: Bench) -> list[str]:
    a = b.args
    command = ["qvla-calib", rel(b.fp32_path(None)), "-o", rel(b.calib_path), "--samples", str(a.calib_samples),
               "--per-task", str(a.calib_per_task), "--threads", str(a.threads), "--no-progress"]
    command += ["--suite", "mt10"] if a.benchmark == "mt10" else []  # the buffer comes from the benchmark's own rollouts
    return command + (["--max-steps", str(a.max_steps)] if a.max_steps else [])


def run(b: Bench) -> None:
    model, out = b.fp32_path(None), b.calib_path
    command = calib_command(b)
    key = stage_key(command, {"model": sha256(model)})

    def make() -> dict:
        start = time.perf_counter()
        if calibrate.main(command[1:]) != 0:
            raise SystemExit(f"bench: calibration failed: {' '.join(command)}")
        return {"stage": "calib", "key": key, "command": command, "model_sha256": sha256(model),
                "buffer": rel(out), "buffer_sha256": sha256(out), "seconds": round(time.perf_counter() - start, 2),
                "revision": b.revision}

    run_once(b, b.out / "calib.json", key, make, artifacts=[(out, "buffer_sha256")], message=" ".join(command))
