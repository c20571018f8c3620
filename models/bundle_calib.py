"""Record the bundled calibration buffer beside the bundled checkpoint.

qvla-demo compiles the bundled policy with this buffer instead of recording one from rollouts, so
the main job's scales do not depend on the machine's renderer and no rollouts are recorded. The
buffer is what `qvla-calib` records with its defaults (128 samples, at most 5 episodes per task,
seeds from 500000) on the checkpoint's export, deflated (142 KB for the bundled policy). ``calib.json`` beside it names
the checkpoint's sha256: qvla-demo takes the buffer only for that checkpoint and records a fresh
one otherwise, and tests/test_model.py fails when the checkpoint changes without it.

    python -m qvla_compiler.models.bundle_calib        # after models/bundle.py wrote a new checkpoint
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.hashing import file_sha256

from .export import DEFAULT_CHECKPOINT

DEFAULT_CALIBRATION = DEFAULT_CHECKPOINT.with_name("calib.npz")


def provenance_path(buffer: Path) -> Path:
    return buffer.with_suffix(".json")


def bundled_buffer_for(checkpoint_sha256: str, buffer: Path | None = None) -> Path | None:
    """The bundled buffer if it was recorded from the checkpoint with this digest, else None."""
    buffer = DEFAULT_CALIBRATION if buffer is None else buffer
    info = provenance_path(buffer)
    if not buffer.is_file() or not info.is_file():
        return None
    return buffer if json.loads(info.read_text()).get("checkpoint_sha256") == checkpoint_sha256 else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m qvla_compiler.models.bundle_calib", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("-o", "--output", type=Path, default=DEFAULT_CALIBRATION)
    args = p.parse_args(argv)
    from qvla_compiler.models import export
    from qvla_compiler.runtime import calibrate

    digest = file_sha256(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        onnx = str(Path(tmp) / "vla.onnx")
        if export.main(["--checkpoint", str(args.checkpoint), "-o", onnx]) != 0:
            return 1
        if calibrate.main([onnx, "-o", str(args.output), "--no-progress"]) != 0:
            return 1
    # written after the buffer: an interrupted run leaves a stale digest, so the buffer is not used
    write_json_atomic(provenance_path(args.output), {
        "checkpoint": args.checkpoint.name, "checkpoint_sha256": digest,
        "command": f"qvla-calib <qvla-export --checkpoint {args.checkpoint.name}> -o {args.output.name}"})
    print(f"wrote {args.output} and {provenance_path(args.output).name} (checkpoint sha256 {digest[:12]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
