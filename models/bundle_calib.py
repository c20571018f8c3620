"""Record the bundled calibration buffer beside the bundled checkpoint.

qvla-demo compiles the bundled policy with this buffer instead of recording one from rollouts, so
the main job's scales do not depend on the machine's renderer and no rollouts are recorded. The
buffer is what `qvla-calib` records with its defaults (128 samples, at most 5 episodes per task,
seeds from 500000) on the checkpoint's export, deflated (142 KB for the bundled policy). ``calib.json`` beside it names
the checkpoint's sha256: qvla-demo takes the buffer only for that checkpoint and records a fresh
one otherwise, and tests/test_model.py fails when the checkpoint changes without it.

    python -m qvla_compiler.models.bundle_calib        # after models/bundle.py wrote a new checkpoint
    python -m qvla_compiler.models.bundle_calib --suite mt10   # vla-mt10.pt -> calib-mt10.npz, from MT10 rollouts
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.hashing import file_sha256

from qvla_compiler.runtime import calibrate

from . import export
from .export import DEFAULT_CHECKPOINT, MT10_CHECKPOINT

DEFAULT_CALIBRATION = DEFAULT_CHECKPOINT.with_name("calib.npz")
MT10_CALIBRATION = MT10_CHECKPOINT.with_name("calib-mt10.npz")
# --suite: the bundled checkpoint and buffer of each benchmark, and qvla-calib's suite arguments
BUNDLED = {"tabletop": (DEFAULT_CHECKPOINT, DEFAULT_CALIBRATION, []),
           "mt10": (MT10_CHECKPOINT, MT10_CALIBRATION, ["--suite", "mt10"])}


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
    p.add_argument("--suite", choices=tuple(BUNDLED), default="tabletop",
                   help="whose rollouts: the tabletop suites' (default) or MT10's, with that benchmark's default paths")
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the suite's bundled checkpoint")
    p.add_argument("-o", "--output", type=Path, default=None, help="default: calib.npz / calib-mt10.npz beside it")
    args = p.parse_args(argv)
    checkpoint, output, suite_args = BUNDLED[args.suite]
    args.checkpoint, args.output = args.checkpoint or checkpoint, args.output or output
    digest = file_sha256(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        onnx = str(Path(tmp) / "vla.onnx")
        if export.main(["--checkpoint", str(args.checkpoint), "-o", onnx]) != 0:
            return 1
        if calibrate.main([onnx, "-o", str(args.output), "--no-progress", *suite_args]) != 0:
            return 1
    # written after the buffer: an interrupted run leaves a stale digest, so the buffer is not used
    write_json_atomic(provenance_path(args.output), {
        "checkpoint": args.checkpoint.name, "checkpoint_sha256": digest,
        "command": " ".join(["qvla-calib", f"<qvla-export --checkpoint {args.checkpoint.name}>", "-o", args.output.name,
                             *suite_args])})
    print(f"wrote {args.output} and {provenance_path(args.output).name} (checkpoint sha256 {digest[:12]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
