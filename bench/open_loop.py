"""Open-loop accuracy rows on the bundled policy: weight rounding (qvla's RTN vs its GPTQ vs ONNX
Runtime's own GPTQ), mixed precision (--keep-float N), and ATM/OHB where attention drifts.

    python -m bench.open_loop [--model build/vla.onnx] [--calib models/checkpoints/calib.npz]
                              [--feeds build/heldout_feeds.npz] [--out bench/results/open_loop] [--only ROWS]

from the repository root.

Every model is run on the same held-out feeds (policy inputs recorded from float rollouts with
another seed than the calibration buffer: `--feeds`, made by the command printed in the result),
and compared with the float model's actions on the very same feeds:

    per-step action error = mean over action dims of |a - a_FP32|, one value per feed (a chunk);
    mean and 95th percentile over the feeds, and the relative error sum|a - a_FP32| / sum|a_FP32|.

Rows: qvla at W4A8 / W8A8 / W4A4 (llm+dit-mlp, --target ort-cpu) and weight-only W4A16 at blocks
32 and 128, each with `--weights rtn` and `--weights gptq`; ORT's MatMulNBits int4 with its RTN
and its GPTQ (`matmul_nbits_quantizer`, damping 0.01, the same calibration buffer, block 32/128,
symmetric) on the linears qvla's W4A16 quantizes (`nodes_to_include`, from qvla's report), so
the weight-only rows compare rounding on the same linears, grid and Hessian data. Mixed precision:
W4A4 and W4A8 with `--keep-float 4` / `8` (the weights with the worst own-rounding SQNR float).
Activation clip: each bits with `--act-clip mse` (RTN and GPTQ weights). Error budget: W4A4 with
`--error-budget 0.08`. Weight-only float remainder: W4A8 with `--kept-float-weights int8` / `int4`, and int8 with
`--attention-weights int8`. Zigzag: W8A8 (head rotation on) at rotation blocks 16 and 32, with and without
`--rotate-zigzag`. ATM/OHB: the `all` layout (the DiT's q/k/v/o quantized too) and W4A4, each with and without
`--no-atm --no-ohb`, where the paper's mechanism should matter, and with narrower neutral bands
(`--atm-neutral 0.02 --ohb-neutral 0.01`: the official GR00T code's ATM band).
With `--only`, the rows run replace the rows of the same name in an existing result file.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization.matmul_nbits_quantizer import (GPTQWeightOnlyQuantConfig, MatMulNBitsQuantizer,
                                                             RTNWeightOnlyQuantConfig)

from bench.baselines import BufferReader
from qvla_compiler.runtime.latency import cpu_int8_features

# How the default --feeds were recorded (float rollouts, a seed range the calibration buffer does not use)
FEEDS_COMMAND = "qvla-calib build/vla.onnx -o build/heldout_feeds.npz --samples 256 --seed 800000 --threads 1 --no-progress"


def qvla_rows() -> list[tuple[str, list[str]]]:
    rows = []
    for bits in ("w4a8", "w8a8", "w4a4"):
        for weights in ("rtn", "gptq"):
            rows.append((f"qvla {bits} {weights}", ["--bits", bits, "--weights", weights]))
    for block in (32, 128):
        for weights in ("rtn", "gptq"):
            rows.append((f"qvla w4a16 b{block} {weights}", ["--bits", "w4a16", "--weight-block", str(block),
                                                          "--weights", weights]))
    for bits, n in (("w4a4", 4), ("w4a4", 8), ("w4a8", 4)):
        rows.append((f"qvla {bits} keep-float {n}", ["--bits", bits, "--keep-float", str(n)]))
    for bits, n in (("w4a4", 8), ("w4a8", 4)):
        rows.append((f"qvla {bits} gptq keep-float {n}", ["--bits", bits, "--weights", "gptq", "--keep-float", str(n)]))
    for block in (16, 32):  # the bundled heads are 64 wide: zigzag needs more than one block per head
        flags = ["--bits", "w8a8", "--rotate-block", str(block)]
        rows.append((f"qvla w8a8 rotate-block {block}", flags))
        rows.append((f"qvla w8a8 rotate-block {block} zigzag", [*flags, "--rotate-zigzag"]))
    for bits in ("w4a8", "w8a8", "w4a4"):
        rows.append((f"qvla {bits} act-clip mse", ["--bits", bits, "--act-clip", "mse"]))
        rows.append((f"qvla {bits} gptq act-clip mse", ["--bits", bits, "--weights", "gptq", "--act-clip", "mse"]))
    rows.append(("qvla w4a4 error-budget 0.08", ["--bits", "w4a4", "--error-budget", "0.08"]))
    for kept in ("int8", "int4"):
        rows.append((f"qvla w4a8 kept-float-weights {kept}", ["--kept-float-weights", kept]))
    rows.append(("qvla w4a8 kept-float-weights int8 attention-weights int8",
                 ["--kept-float-weights", "int8", "--attention-weights", "int8"]))
    for name, flags in (("w4a8 all", ["--layout", "all"]), ("w4a4", ["--bits", "w4a4"])):
        rows.append((f"qvla {name} atm+ohb", flags))
        rows.append((f"qvla {name} no-atm-ohb", [*flags, "--no-atm", "--no-ohb"]))
        rows.append((f"qvla {name} atm+ohb narrow bands", [*flags, "--atm-neutral", "0.02", "--ohb-neutral", "0.01"]))
    return rows


def compile_qvla(model: str, calib: str, out: Path, flags: list[str]) -> tuple[list[str], dict, float]:
    report = out.with_suffix(".json")
    cmd = ["qvla-compile", model, "--calib", calib, "-o", str(out), "--report", str(report), *flags]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return cmd, json.loads(report.read_text()), time.perf_counter() - start


def compile_ort(model: str, calib: str, out: Path, block: int, algo: str, nodes: list[str]) -> tuple[str, float]:
    logging.getLogger("onnxruntime.quantization").setLevel(logging.WARNING)
    proto = onnx.load(model)
    names = [i.name for i in proto.graph.input]
    config = (GPTQWeightOnlyQuantConfig(BufferReader(calib, names), percdamp=0.01, block_size=block)
              if algo == "gptq" else RTNWeightOnlyQuantConfig())
    start = time.perf_counter()
    q = MatMulNBitsQuantizer(proto, bits=4, block_size=block, is_symmetric=True, accuracy_level=4,
                             nodes_to_include=nodes, algo_config=config)
    q.process()
    q.model.save_model_to_file(str(out), use_external_data_format=False)
    described = (f"MatMulNBitsQuantizer(bits=4, block_size={block}, is_symmetric=True, accuracy_level=4, "
                 f"nodes_to_include=<the {len(nodes)} linears qvla w4a16 quantizes>, algo_config="
                 + (f"GPTQWeightOnlyQuantConfig(<{calib}>, percdamp=0.01, block_size={block}))" if algo == "gptq"
                    else "RTNWeightOnlyQuantConfig())"))
    return described, time.perf_counter() - start


def actions(path: Path | str, feeds: dict[str, np.ndarray]) -> np.ndarray:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    n = len(next(iter(feeds.values())))
    names = {i.name for i in session.get_inputs()}
    return np.concatenate([session.run(None, {k: v[i:i + 1] for k, v in feeds.items() if k in names})[0]
                           for i in range(n)])


def errors(got: np.ndarray, ref: np.ndarray) -> dict:
    per_step = np.abs(got - ref).reshape(len(ref), -1).mean(axis=1)
    return {"per_step_mean": float(per_step.mean()), "per_step_p95": float(np.percentile(per_step, 95)),
            "relative": float(np.abs(got - ref).sum() / np.abs(ref).sum())}


def quantized_integers(path: Path) -> int:
    m = onnx.load(str(path), load_external_data=False)
    return sum(1 for n in m.graph.node if n.op_type in ("MatMulIntegerToFloat", "MatMulNBits", "DequantizeLinear"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="build/vla.onnx")
    p.add_argument("--calib", default="models/checkpoints/calib.npz")
    p.add_argument("--feeds", default="build/heldout_feeds.npz")
    p.add_argument("--out", default="bench/results/open_loop")
    p.add_argument("--only", default="", help="comma-separated row-name prefixes (default: every row)")
    p.add_argument("--render-only", action="store_true", help="rewrite OUT.md from OUT.json, measuring nothing")
    args = p.parse_args(argv)
    if args.render_only:
        out = Path(args.out)
        out.with_suffix(".md").write_text(render_md(json.loads(out.with_suffix(".json").read_text())))
        return 0
    command = shlex.join(["python", "-m", "bench.open_loop", *(argv if argv is not None else sys.argv[1:])])
    with np.load(args.feeds) as data:
        feeds = {k: data[k] for k in data.files}
    ref = actions(args.model, feeds)
    rows, w4a16_nodes = [], None
    with tempfile.TemporaryDirectory(prefix="bench-open-loop-") as tmp:
        for name, flags in qvla_rows():
            if args.only and not any(name.startswith(s) for s in args.only.split(",")):
                continue
            out = Path(tmp) / (name.replace(" ", "_") + ".onnx")
            cmd, report, seconds = compile_qvla(args.model, args.calib, out, flags)
            if "w4a16" in name:
                w4a16_nodes = [l["node"] for l in report["layers"] if l["quantized"]]
            rows.append({"row": name, "command": shlex.join(cmd[:4] + ["-o", "OUT.onnx"] + flags),
                         "quantized_linears": report["census"]["selected"], "compile_seconds": round(seconds, 1),
                         **errors(actions(out, feeds), ref),
                         **({"kept_float": [k["linears"][0] for k in report["kept_float"]]} if "kept_float" in report else {})})
            print(f"{name}: {rows[-1]['per_step_mean']:.4f} ({seconds:.0f} s)", flush=True)
        if w4a16_nodes and (not args.only or "ort" in args.only):
            for block in (32, 128):
                for algo in ("rtn", "gptq"):
                    out = Path(tmp) / f"ort_{algo}_{block}.onnx"
                    described, seconds = compile_ort(args.model, args.calib, out, block, algo, w4a16_nodes)
                    rows.append({"row": f"ort MatMulNBits b{block} {algo}", "command": described,
                                 "quantized_linears": quantized_integers(out), "compile_seconds": round(seconds, 1),
                                 **errors(actions(out, feeds), ref)})
                    print(f"{rows[-1]['row']}: {rows[-1]['per_step_mean']:.4f} ({seconds:.0f} s)", flush=True)
    cpu = cpu_int8_features()
    for r in rows:  # a merged file holds runs of other machines: each row keeps the CPU it ran on
        r["cpu"] = cpu
    out = Path(args.out)
    commands = [command]
    if args.only and out.with_suffix(".json").exists():  # keep the other rows, and the command that made them
        old = json.loads(out.with_suffix(".json").read_text())
        mine = {r["row"] for r in rows}
        rows = [r for r in old["rows"] if r["row"] not in mine] + rows
        commands = [c for c in old.get("commands", [old.get("command")]) if c] + commands
    result = {"commands": commands, "cpu": cpu, "feeds": args.feeds, "samples": len(ref), "rows": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(render_md(result))
    print(f"wrote {out.with_suffix('.md')}")
    return 0


def _cpus(r: dict) -> str:
    """Which CPU made which rows: the errors hardly depend on it, the compile seconds do."""
    seen = {}
    for row in r["rows"]:
        seen.setdefault(str(row.get("cpu", "not recorded (rows from before the CPU was kept per row)")), []).append(row["row"])
    if len(seen) == 1:
        return f"CPU {next(iter(seen))}"
    return "CPUs: " + "; ".join(f"{c} for {len(rows)} rows ({rows[0]} ...)" for c, rows in seen.items())


def render_md(r: dict) -> str:
    lines = ["# Open-loop accuracy rows (bundled policy, per-step action error vs FP32 on held-out inputs)", "",
             "Commands: " + "; then ".join(f"`{c}`" for c in r["commands"]) +
             f" ({r['samples']} held-out feeds from `{r['feeds']}`"
             + (f", recorded by `{FEEDS_COMMAND}`" if r["feeds"] == "build/heldout_feeds.npz" else "")
             + f"; {_cpus(r)}).", "",
             "| row | linears | per-step error mean | p95 | relative | compile s | how |", "|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['row']} | {row['quantized_linears']} | {row['per_step_mean']:.4f} | "
                     f"{row['per_step_p95']:.4f} | {row['relative']:.4f} | {row['compile_seconds']} | `{row['command']}` |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
