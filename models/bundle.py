"""Make the committed checkpoint from a training run's policy: weights stored as float16.

The repository carries the bundled policy in git, so its size counts (the issue allows 40 MB of
model files). A run's ``policy.pt`` holds the EMA weights in float32 (26 MB at 6.5M parameters);
the bundle rounds every parameter to float16 (13 MB) and keeps the buffers (the demonstrations'
state/action mean and std) in float32. Loading upcasts to float32, so the bundled float model *is*
the float16-rounded policy: every measurement (closed loop, export, quantization error) is taken on
it, and the rounding (relative 2^-11 per weight) is part of the policy, not of the compiler.

    python -m qvla_compiler.models.bundle runs/vla4/policy.pt models/checkpoints/vla.pt
"""

from __future__ import annotations

import argparse
import sys

import torch

from qvla_compiler.core.atomic import atomic_path

from .vla import load_checkpoint


def bundle(src: str, dst: str) -> dict:
    """Write ``dst`` from the checkpoint ``src``; returns its metadata (step, parameter count)."""
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    model = load_checkpoint(src)
    params = {name for name, _ in model.named_parameters()}
    state = {k: (v.half() if k in params and v.dtype == torch.float32 else v) for k, v in ckpt["state_dict"].items()}
    meta = {k: v for k, v in ckpt.items() if k not in ("config", "state_dict")}
    meta["weights_dtype"] = "float16"
    with atomic_path(dst, suffix=".pt") as tmp:
        torch.save({"config": ckpt["config"], "state_dict": state, **meta}, tmp)
    return {"parameters": sum(p.numel() for p in model.parameters()), **meta}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="a run's policy.pt (or policy_<step>.pt)")
    p.add_argument("dst", help="the bundled checkpoint to write, e.g. models/checkpoints/vla.pt")
    args = p.parse_args(argv)
    meta = bundle(args.src, args.dst)
    print(f"wrote {args.dst}: {meta['parameters'] / 1e6:.2f}M parameters in float16, step {meta.get('step')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
