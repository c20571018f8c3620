"""Export the bundled VLA policy to ONNX.

The graph takes raw observations plus the flow-matching start noise and returns the action chunk
in env units: inputs ``image`` (B,3,64,64) float32 in [0,1], ``tokens`` (B,T) int64, ``state``
(B,STATE_DIM) float32, ``noise`` (B,H,4) float32 (and ``wrist`` (B,3,64,64) when the model uses the
wrist view); output ``actions`` (B,H,4). The N Euler steps are unrolled, so every DiT weight is one
initializer consumed N times. Batch (axis 0) is dynamic.

    qvla-export [--checkpoint models/checkpoints/vla.pt] -o build/vla.onnx [--steps N] [--legacy]

A LeRobot policy folder (config.json + model.safetensors, what policy.save_pretrained writes) is
exported with ``--lerobot DIR -o OUT [--unroll N]``: its prefix and denoise-step graphs (and, with
--unroll, the whole chunk) and their I/O contract, OUT/contract.json (models/lerobot.py).
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.core.cli_guard import OneLineParser, one_line, parse_args, run_guarded
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.runtime.tokenizer import VOCAB_METADATA_KEY

from .dynamo_export import drop_stack_traces, quiet_registry
from .lerobot import run_export
from .vla import VLA, ExportPolicy, load_checkpoint

DEFAULT_CHECKPOINT = Path(__file__).with_name("checkpoints") / "vla.pt"
MT10_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vla-mt10.pt")  # the Meta-World MT10 policy (qvla-reproduce --suite mt10)


def input_names(model: VLA) -> list[str]:
    names = ["image", "tokens", "state", "noise"]
    return names + (["wrist"] if model.cfg.use_wrist else [])


def example_inputs(model: VLA, batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random inputs of the right shapes/dtypes (word ids avoid the pad id in the first half)."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randint(2, cfg.vocab_size, (batch, cfg.max_tokens), generator=g)
    tokens[:, cfg.max_tokens // 2:] = 0
    inputs = {
        "image": torch.rand(batch, 3, cfg.image_size, cfg.image_size, generator=g),
        "tokens": tokens,
        "state": torch.randn(batch, cfg.state_dim, generator=g),
        "noise": torch.randn(batch, cfg.horizon, cfg.action_dim, generator=g),
    }
    if cfg.use_wrist:
        inputs["wrist"] = torch.rand(batch, 3, cfg.image_size, cfg.image_size, generator=g)
    return inputs


def export_onnx(model: VLA, path: str | Path, steps: int | None = None, legacy: bool = False,
                opset: int = 18) -> Path:
    """Write the unrolled policy to ``path`` (temp file + rename); returns the path."""
    with atomic_path(path) as tmp:
        _write_onnx(model, tmp, steps, legacy, opset)
    return Path(path)


def export_checked(model: VLA, path: str | Path, steps: int | None = None, legacy: bool = False,
                   opset: int = 18, rtol: float = 1e-4) -> float:
    """Export, then compare with PyTorch before the file is renamed into place: an export that
    fails its check never appears at ``path`` (nor replaces what was there). Returns the max rel. error."""
    with atomic_path(path) as tmp:
        _write_onnx(model, tmp, steps, legacy, opset)
        return check_onnx(model, tmp, steps=steps, rtol=rtol)


def _write_onnx(model: VLA, out: Path, steps: int | None, legacy: bool, opset: int) -> None:
    model = model.eval()
    steps = model.cfg.num_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    policy = ExportPolicy(model, steps).eval()
    names = input_names(model)
    ex = example_inputs(model)
    args = tuple(ex[n] for n in names)
    with torch.no_grad(), warnings.catch_warnings(), quiet_registry():
        warnings.simplefilter("ignore")
        if legacy:
            torch.onnx.export(
                policy, args, str(out), dynamo=False, opset_version=opset,
                input_names=names, output_names=["actions"],
                dynamic_axes={n: {0: "batch"} for n in names + ["actions"]})
        else:
            batch = torch.export.Dim("batch", min=1, max=4096)
            dyn = {n: {0: batch} for n in names}
            onnx_program = torch.onnx.export(
                policy, args, dynamo=True, opset_version=opset, input_names=names,
                output_names=["actions"], dynamic_shapes=dyn, optimize=True,
                verbose=False)
            drop_stack_traces(onnx_program.model)
            if model.cfg.vocab:  # a vocabulary of its own travels with the policy (runtime/tokenizer.py)
                onnx_program.model.metadata_props[VOCAB_METADATA_KEY] = "\n".join(model.cfg.vocab)
            onnx_program.save(str(out), external_data=False)
    if legacy and model.cfg.vocab:  # the TorchScript exporter writes the file itself: set it afterwards
        _set_metadata(out, {VOCAB_METADATA_KEY: "\n".join(model.cfg.vocab)})


def _set_metadata(path: Path, entries: dict[str, str]) -> None:
    proto = onnx.load(str(path))
    kept = [p for p in proto.metadata_props if p.key not in entries]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    for key, value in entries.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(path))


def check_onnx(model: VLA, path: str | Path, steps: int | None = None, batch: int = 3,
               rtol: float = 1e-4) -> float:
    """Run ``path`` in ONNX Runtime against the PyTorch model; returns the max relative error."""
    steps = model.cfg.num_steps if steps is None else steps
    ex = example_inputs(model, batch=batch, seed=1)
    with torch.no_grad():
        ref = model.sample(ex["image"], ex["tokens"], ex["state"], ex["noise"], steps=steps,
                           wrist=ex.get("wrist")).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {i.name: ex[i.name].numpy() for i in sess.get_inputs()}
    out = sess.run(["actions"], feed)[0]
    err = float(np.max(np.abs(out - ref)) / (np.max(np.abs(ref)) + 1e-12))
    if not err <= rtol:
        raise RuntimeError(f"{path}: ONNX Runtime output differs from PyTorch (max rel error {err:.2e})")
    return err


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="qvla-export", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                   help="checkpoint (.pt) to export (default: the bundled policy, models/checkpoints/vla.pt)")
    p.add_argument("-o", "--output", required=True,
                   help="output .onnx path (with --lerobot: the output folder); required")
    p.add_argument("--steps", type=int, default=None, help="Euler steps to unroll (default: the model's, 4)")
    p.add_argument("--legacy", action="store_true", help="use the TorchScript exporter instead of dynamo")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset of the exported graph (default: %(default)s)")
    p.add_argument("--no-check", action="store_true", help="skip the ONNX Runtime comparison with PyTorch")
    p.add_argument("--lerobot", metavar="DIR", help="a LeRobot policy folder (config.json + model.safetensors): "
                   "write its deployment graphs and OUT/contract.json into the folder -o OUT (models/lerobot.py) "
                   "(default: none, the bundled policy's export)")
    p.add_argument("--unroll", type=int, metavar="N", help="with --lerobot: also OUT/chunk.onnx, the whole sampling "
                   "loop with N denoise steps unrolled (default: none, no chunk graph)")
    return p


def main(argv=None) -> int:
    """Exit status: 0; 2 bad input or usage (one line); 1 when the export or its check fails, or on an
    internal error (one line, --debug for the traceback); 143 / 130 on SIGTERM / SIGINT."""
    args = parse_args(build_parser(), argv)
    if args.lerobot is not None:
        return run_guarded("qvla-export", lambda: run_export(args), debug=args.debug)
    return run_guarded("qvla-export", lambda: run(args), debug=args.debug)


def run(args) -> int:
    if getattr(args, "unroll", None) is not None:
        raise QvlaInputError("--unroll needs --lerobot (the bundled policy's export unrolls --steps)")
    if not os.path.isfile(args.checkpoint):
        raise QvlaInputError(f"checkpoint not found: {args.checkpoint}")
    if args.steps is not None and args.steps < 1:
        raise QvlaInputError(f"--steps must be >= 1, got {args.steps}")
    io_contract.check_output_paths({"-o": args.output}, io_contract.protected_inputs(
        others=[("the checkpoint", args.checkpoint)]))
    try:
        model = load_checkpoint(args.checkpoint)
        msg = f"wrote {args.output} ({model.num_parameters() / 1e6:.2f}M params, {args.steps or model.cfg.num_steps} steps)"
        if args.no_check:
            export_onnx(model, args.output, steps=args.steps, legacy=args.legacy, opset=args.opset)
        else:
            err = export_checked(model, args.output, steps=args.steps, legacy=args.legacy, opset=args.opset)
            msg += f"; ONNX Runtime matches PyTorch (max rel error {err:.1e})"
    except (ValueError, RuntimeError) as e:
        print(f"qvla-export: {one_line(e)}", file=sys.stderr)
        return 1
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
