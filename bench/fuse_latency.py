"""What `--fuse` and the weight-only options buy on the bundled policy: FP32, FP32 fused, W4A8 / W8A8
with and without --fuse, and fused W4A8 with the linears the layout leaves float weight-only
(`--kept-float-weights int8|int4`, `--attention-weights int8`, the memory-first build), timed
interleaved in one process (runtime/latency.py) at 1 and 2 threads.

    python -m bench.fuse_latency [--model build/bench/fp32.onnx] [--calib build/bench/calib.npz]
                                 [--build build/fuse] [--rounds 60] [--feeds build/heldout_feeds.npz]
                                 [--out bench/results/fuse_latency]

from the repository root.

`fp32-fused` is the float export through the same fusions (onnxscript's `optimize_for_ort`), so
the gain from quantization (vs fp32-fused) and the total gain (vs the export) are shown apart.
With the held-out feeds (`--feeds`, made by bench/open_loop.py's FEEDS_COMMAND) each model's
per-step action error against the FP32 export on those very feeds sits beside its time: what the
fusions change in the actions, apart from closed-loop trajectory noise.
Built files are reused when present. Records the CPU's int8 features and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx_ir as ir
from onnxscript.rewriter.ort_fusions import optimize_for_ort

from bench.open_loop import FEEDS_COMMAND, actions, errors
from qvla_compiler.runtime.latency import cpu_int8_features, describe_cpu, interleaved_latency

VARIANTS = {"qvla-w4a8": ["--no-fuse"], "qvla-w4a8-fused": ["--fuse"], "qvla-w8a8": ["--bits", "w8a8", "--no-fuse"],
            "qvla-w8a8-fused": ["--bits", "w8a8", "--fuse"],
            # the linears the layout leaves float, weight-only (MatMulNBits, accuracy level 4), fused
            "qvla-w4a8-kf8-fused": ["--kept-float-weights", "int8"],
            "qvla-w4a8-kf4-fused": ["--kept-float-weights", "int4"],
            "qvla-w4a8-kf8-attn8-fused": ["--kept-float-weights", "int8", "--attention-weights", "int8"],
            "qvla-w4a8-memory-fused": ["--kept-float-weights", "int4", "--attention-weights", "int8", "--prefer", "memory"]}


def build(model: Path, calib: Path, work: Path) -> dict[str, dict]:
    work.mkdir(parents=True, exist_ok=True)
    out = {"fp32": {"path": model}}
    fused = work / "fp32-fused.onnx"
    if not fused.exists():
        m = ir.load(str(model))
        optimize_for_ort(m)
        ir.save(m, str(fused))
    out["fp32-fused"] = {"path": fused, "command": "onnxscript.rewriter.ort_fusions.optimize_for_ort(export)"}
    for name, flags in VARIANTS.items():
        path = work / f"{name}.onnx"
        cmd = ["qvla-compile", str(model), "--calib", str(calib), "-o", str(path), *flags]
        if not path.exists():
            subprocess.run(cmd, check=True, capture_output=True, text=True)
        out[name] = {"path": path, "command": shlex.join(cmd)}
    return out


def action_errors(variants: dict[str, dict], feeds_path: Path) -> dict:
    """Each model's per-step error against the FP32 export on the held-out feeds ({} without them)."""
    if not feeds_path.exists():
        return {}
    with np.load(feeds_path) as data:
        feeds = {k: data[k] for k in data.files}
    ref = actions(variants["fp32"]["path"], feeds)
    return {"feeds": len(ref), "models": {n: errors(actions(v["path"], feeds), ref) for n, v in variants.items()
                                          if n != "fp32"}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=Path("build/bench/fp32.onnx"))
    p.add_argument("--calib", type=Path, default=Path("build/bench/calib.npz"))
    p.add_argument("--build", type=Path, default=Path("build/fuse"))
    p.add_argument("--rounds", type=int, default=60)
    p.add_argument("--feeds", type=Path, default=Path("build/heldout_feeds.npz"))
    p.add_argument("--out", type=Path, default=Path("bench/results/fuse_latency"))
    args = p.parse_args(argv)
    variants = build(args.model, args.calib, args.build)
    accuracy = action_errors(variants, args.feeds)
    with np.load(args.calib) as data:
        feed = {k: data[k][:1] for k in data.files}
    load = os.getloadavg()
    timing = {t: interleaved_latency({n: v["path"] for n, v in variants.items()}, feed, t, args.rounds) for t in (1, 2)}
    result = {"command": shlex.join(["python", "-m", "bench.fuse_latency", *(argv if argv is not None else sys.argv[1:])]),
              "cpu": cpu_int8_features(), "load_average": load, "rounds": args.rounds,
              "variants": {n: {k: str(v) for k, v in d.items()} for n, d in variants.items()},
              "latency": {str(t): r for t, r in timing.items()}, "feeds": str(args.feeds), "action_error": accuracy}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    lines = ["# --fuse and the weight-only options on the bundled policy (ONNX Runtime CPU, interleaved timing)", "",
             f"Command: `{result['command']}`; CPU {describe_cpu(result['cpu'])}; load average at start "
             f"{load[0]:.2f}; {args.rounds} rounds. Median ms (ratio to the FP32 export in the same run). "
             + (f"Action error: per-step |a - a_FP32| on the {accuracy['feeds']} held-out feeds of `{args.feeds}` "
                "(mean / 95th percentile)." if accuracy else f"Action error: no feeds at `{args.feeds}` "
                f"(`{FEEDS_COMMAND}`)."), "",
             "| model | 1 thread | 2 threads | action error | built by |", "|---|---|---|---|---|"]
    for n, v in variants.items():
        cells = [f"{timing[t][n]['median_ms']:.2f} ({timing[t][n]['ratio']:.3f})" for t in (1, 2)]
        err = accuracy.get("models", {}).get(n)
        err = "-" if err is None else f"{err['per_step_mean']:.6f} / {err['per_step_p95']:.4f}"
        lines.append(f"| {n} | {cells[0]} | {cells[1]} | {err} | `{v.get('command', 'the export')}` |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
