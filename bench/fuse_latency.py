"""What `--fuse` and the weight-only options buy on the bundled policy: FP32, FP32 fused, W4A8 / W8A8
with and without --fuse, and fused W4A8 with the linears the layout leaves float weight-only
(`--kept-float-weights int8|int4`, `--attention-weights int8`, the memory-first build), and fused
W4A8 in the `all` layout, timed at 1 and 2 threads by bench/timing.py's protocol (runs of fresh
sessions, rounds in rotating order, ratios to the FP32 export with their intervals).

    python -m bench.fuse_latency [--model build/bench/fp32.onnx] [--calib build/bench/calib.npz]
                                 [--build build/fuse] [--runs 3] [--rounds 40] [--variants a,b,...]
                                 [--feeds build/heldout_feeds.npz] [--out bench/results/fuse_latency_CLASS]

from the repository root; CLASS is this CPU's (bench/timing.py cpu_record: vnni, avx512, avx2, ...),
so each CPU class keeps its own results (`bench/results/fuse_latency.md`: an AVX2 run of the
single-run protocol before).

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
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx_ir as ir
import onnxruntime as ort
from onnxscript.rewriter.ort_fusions import optimize_for_ort

from bench.context import git_revision
from bench.open_loop import FEEDS_COMMAND, actions, errors
from bench.timing import RUNS, append_runs, cell, cpu_record, differs, measure, others_cores, protocol_text
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.runtime.latency import describe_cpu, model_runner

VARIANTS = {"qvla-w4a8": ["--no-fuse"], "qvla-w4a8-fused": ["--fuse"], "qvla-w8a8": ["--bits", "w8a8", "--no-fuse"],
            "qvla-w8a8-fused": ["--bits", "w8a8", "--fuse"],
            # the linears the layout leaves float, weight-only (MatMulNBits, accuracy level 4), fused
            "qvla-w4a8-kf8-fused": ["--kept-float-weights", "int8"],
            "qvla-w4a8-kf4-fused": ["--kept-float-weights", "int4"],
            "qvla-w4a8-kf8-attn8-fused": ["--kept-float-weights", "int8", "--attention-weights", "int8"],
            "qvla-w4a8-memory-fused": ["--kept-float-weights", "int4", "--attention-weights", "int8", "--prefer", "memory"],
            # every linear quantized, the DiT's q/k/v/o too (the benchmark's qv-w4a8-all), fused
            "qvla-w4a8-all-fused": ["--layout", "all"],
            # one fusion kind left out (ir/ort_fusion_kinds.py): what each kind costs or buys
            "qvla-w4a8-fused-no-attention": ["--fusions", "norm,gelu,rotary"],
            "qvla-w4a8-fused-no-rotary": ["--fusions", "norm,gelu,attention"],
            "qvla-w4a8-fused-no-norm-gelu": ["--fusions", "rotary,attention"]}
# pairs whose difference the results file states only where the intervals do not overlap
PAIRS = (("qvla-w4a8", "qvla-w4a8-fused"), ("qvla-w8a8", "qvla-w8a8-fused"), ("qvla-w4a8-fused", "qvla-w8a8-fused"),
         ("qvla-w4a8-fused", "qvla-w4a8-all-fused"), ("qvla-w4a8-fused", "qvla-w4a8-memory-fused"),
         *(("qvla-w4a8-fused", f"qvla-w4a8-fused-no-{k}") for k in ("attention", "rotary", "norm-gelu")),
         *(("qvla-w4a8", f"qvla-w4a8-fused-no-{k}") for k in ("attention", "rotary", "norm-gelu")))


def build(model: Path, calib: Path, work: Path, only=None) -> dict[str, dict]:
    """{name: {path, command}}: FP32 and the variants (those in `only`, if given); existing files reused."""
    work.mkdir(parents=True, exist_ok=True)
    out = {"fp32": {"path": model}}
    fused = work / "fp32-fused.onnx"
    if only is None or "fp32-fused" in only:
        if not fused.exists():
            m = ir.load(str(model))
            optimize_for_ort(m)
            ir.save(m, str(fused))
        out["fp32-fused"] = {"path": fused, "command": "onnxscript.rewriter.ort_fusions.optimize_for_ort(export)"}
    for name, flags in VARIANTS.items():
        if only is not None and name not in only:
            continue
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


def _same_models(previous: dict, variants: dict) -> bool:
    """Whether an earlier result timed these very files (paths, and bytes where it recorded their sha256)."""
    old = previous["variants"]
    return set(old) == set(variants) and all(
        old[n]["path"] == str(v["path"]) and old[n].get("sha256", v["sha256"]) == v["sha256"] for n, v in variants.items())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=Path("build/bench/fp32.onnx"))
    p.add_argument("--calib", type=Path, default=Path("build/bench/calib.npz"))
    p.add_argument("--build", type=Path, default=Path("build/fuse"))
    p.add_argument("--runs", type=int, default=RUNS, help=f"runs of fresh sessions per thread count (default {RUNS})")
    p.add_argument("--rounds", type=int, default=40, help="rounds a run (default 40)")
    p.add_argument("--variants", help="comma-separated models besides FP32 (default: all: fp32-fused, "
                   + ", ".join(VARIANTS) + ")")
    p.add_argument("--feeds", type=Path, default=Path("build/heldout_feeds.npz"))
    p.add_argument("--out", type=Path, default=None, help="OUT.json / OUT.md (default bench/results/fuse_latency_CLASS)")
    p.add_argument("--append", action="store_true",
                   help="pool this process's runs with those of OUT.json (the same model files): bench/timing.py append_runs")
    args = p.parse_args(argv)
    only = set(args.variants.split(",")) if args.variants else None
    unknown = (only or set()) - {"fp32-fused", *VARIANTS}
    if unknown:
        p.error(f"unknown variants: {', '.join(sorted(unknown))}")
    cpu = cpu_record()
    out = args.out or Path("bench/results") / f"fuse_latency_{cpu['class']}"
    variants = build(args.model, args.calib, args.build, only)
    for v in variants.values():
        v["sha256"] = file_sha256(v["path"])
    command = shlex.join(["python", "-m", "bench.fuse_latency", *(argv if argv is not None else sys.argv[1:])])
    previous = json.loads(out.with_suffix(".json").read_text()) if args.append and out.with_suffix(".json").exists() else None
    if previous is not None and not _same_models(previous, variants):
        p.error(f"--append: {out.with_suffix('.json')} timed other models or files")
    accuracy = action_errors(variants, args.feeds)
    with np.load(args.calib) as data:
        feed = {k: data[k][:1] for k in data.files}
    timing = measure(lambda t: {n: model_runner(v["path"], t) for n, v in variants.items()}, "fp32", (1, 2), args.runs,
                     args.rounds, feed=feed, log=lambda m: print(f"[fuse_latency] {m}", flush=True))
    if previous is not None:
        timing = append_runs(previous, timing, "fp32")
    result = {"command": command, "commands": [*(previous.get("commands", [previous["command"]]) if previous else []), command],
              "cpu": cpu, "revision": git_revision(), "onnxruntime": ort.__version__, "protocol": timing["protocol"],
              "busy_warning": timing["busy_warning"],
              "variants": {n: {k: str(v) for k, v in d.items()} for n, d in variants.items()},
              "latency": {str(t): r for t, r in timing["rows"].items()}, "runs": {str(t): r for t, r in timing["runs"].items()},
              "feeds": str(args.feeds), "action_error": accuracy}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(render(result))
    print(render(result))
    return 0


def render(result: dict) -> str:
    cpu, accuracy, lat = result["cpu"], result["action_error"], result["latency"]
    commands = result.get("commands", [result["command"]])
    lines = [f"# --fuse and the weight-only options on `{result['variants']['fp32']['path']}` (ONNX Runtime CPU)", "",
             ("Commands (one process each, their runs pooled): " if len(commands) > 1 else "Command: ")
             + "; ".join(f"`{c}`" for c in commands) + f" (onnxruntime {result['onnxruntime']}, revision "
             f"{result['revision']}); CPU {cpu['model']}, class {cpu['class']}, {describe_cpu(cpu)}; flags {' '.join(cpu['flags'])}.", "",
             protocol_text(result["protocol"], others_cores(result["runs"]), result["busy_warning"]), "",
             "Each cell: median ms, then the ratio to the FP32 export [its interval]. "
             + (f"Action error: per-step |a - a_FP32| on the {accuracy['feeds']} held-out feeds of `{result['feeds']}` "
                "(mean / 95th percentile)." if accuracy else f"Action error: no feeds at `{result['feeds']}` "
                f"(`{FEEDS_COMMAND}`)."), "",
             "| model | 1 thread | 2 threads | action error | built by |", "|---|---|---|---|---|"]
    for n, v in result["variants"].items():
        cells = [f"{lat[t][n]['median_ms']:.2f} ms, {cell(lat[t][n])}" for t in ("1", "2")]
        err = accuracy.get("models", {}).get(n)
        err = "-" if err is None else f"{err['per_step_mean']:.6f} / {err['per_step_p95']:.4f}"
        lines.append(f"| {n} | {cells[0]} | {cells[1]} | {err} | `{v.get('command', 'the export')}` |")
    lines += ["", "Differences (intervals apart) and not (they overlap):", ""]
    for t in ("1", "2"):
        said = []
        for a, b in [("fp32", n) for n in lat[t] if n != "fp32"] + list(PAIRS):
            if a in lat[t] and b in lat[t]:
                said.append(f"{b} {'differs from' if differs(lat[t][a], lat[t][b]) else 'not told apart from'} {a}")
        lines.append(f"- {t} thread(s): " + "; ".join(said) + ".")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
