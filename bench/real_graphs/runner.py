"""One graph end to end (export, check against eager, explain, compile, check), and the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import real_graphs
from bench.real_graphs.common import Scale
from bench.real_graphs.inventory import check_report, module_paths
from bench.real_graphs.measure import (cli_has_option, file_bytes, output_error, run_api_compile, run_cli,
                                       run_samples)
from bench.real_graphs.offline_stubs import lerobot_available
from bench.real_graphs.policies import POLICIES, Policy
from bench.real_graphs.results import save_results
from qvla_compiler.models.dynamo_export import export_batch_or_one

CALIB_SAMPLES = 8
BITS = ("w8a8", "w4a8")


def run_graph(policy: Policy, model, scale: Scale, graph: str, workdir: Path, bits=BITS) -> dict:
    """Export one graph, check it against eager, explain it, compile it and check the result."""
    import torch  # optional: torch (the lerobot extra)

    module, make_inputs = policy.graphs[graph](model, scale)
    onnx_path = workdir / f"{policy.name}-{scale.label}-{graph}.onnx"
    entry: dict = {"scale": dataclasses.asdict(scale)}
    entry["export"] = export_batch_or_one(module, lambda batch: make_inputs(batch, 0), onnx_path)
    entry["onnx_bytes"] = file_bytes(onnx_path)
    held_out = [make_inputs(1, 100 + i) for i in range(4)]
    with torch.no_grad():
        eager = np.concatenate([module(*[torch.from_numpy(v) for v in x.values()]).numpy() for x in held_out])
    floating = run_samples(onnx_path, held_out)
    entry["export"]["vs_eager"] = output_error(eager, floating)
    paths = module_paths(onnx_path)
    explain = run_cli([str(onnx_path), "--explain"])
    entry["explain"] = {k: explain[k] for k in ("returncode", "seconds", "peak_rss_mb")}
    entry["explain"]["table"] = explain["output"].strip().splitlines()
    calib = workdir / f"{onnx_path.stem}.calib.npz"
    samples = [make_inputs(1, 1000 + i) for i in range(CALIB_SAMPLES)]
    np.savez(calib, **{k: np.concatenate([s[k] for s in samples]) for k in samples[0]})
    floating_calib = run_samples(onnx_path, samples)
    entry["compiles"] = {}
    for b in bits:
        out = workdir / f"{onnx_path.stem}.{b}.onnx"
        report_path = workdir / f"{onnx_path.stem}.{b}.report.json"
        report_path.unlink(missing_ok=True)
        run = run_cli([str(onnx_path), "--calib", str(calib), "-o", str(out), "--bits", b, "--report", str(report_path)])
        result = {k: run[k] for k in ("returncode", "seconds", "peak_rss_mb")}
        result["via"] = "qvla-compile"
        if run["returncode"] != 0 and not entry["export"]["dynamic_batch"]:
            # By default qvla-compile feeds calibration batches of 8; a batch-1 graph needs batches
            # of 1: `--calib-batch 1` where the CLI has it, else the Python API's calib_batch.
            result["cli_error"] = run["output"].strip().splitlines()[-3:]
            if cli_has_option("--calib-batch"):
                run = run_cli([str(onnx_path), "--calib", str(calib), "-o", str(out), "--bits", b, "--report",
                               str(report_path), "--calib-batch", "1"])
                result["via"] = "qvla-compile --calib-batch 1"
            else:
                run = run_api_compile(onnx_path, calib, out, b, report_path, calib_batch=1)
                result["via"] = "compile_model(QuantConfig(calib_batch=1))"
            result.update({k: run[k] for k in ("returncode", "seconds", "peak_rss_mb")})
        if run["returncode"] != 0 or not report_path.exists():
            result["error"] = run["output"].strip().splitlines()[-20:]
            entry["compiles"][b] = result
            continue
        report = json.loads(report_path.read_text())
        result.update(roles=report["roles"], census=report["census"], compile_seconds=report.get("compile_seconds"),
                      nodes_before=report["nodes_before"], nodes_after=report["nodes_after"])
        result["check"] = check_report(report, paths, policy.expected)
        result["vs_float"] = output_error(floating, run_samples(out, held_out))
        # on the samples the scales were fitted on, for contrast with the held-out error
        result["vs_float_on_calib"] = output_error(floating_calib, run_samples(out, samples))
        result["output_bytes"] = file_bytes(out)
        entry["compiles"][b] = result
    return entry



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.real_graphs", description=real_graphs.__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", choices=sorted(POLICIES), help="default: all")
    parser.add_argument("--full", action="store_true", help="the denoise graph at the policy's default size")
    parser.add_argument("--graph", choices=("denoise", "loop", "both"), default="both")
    parser.add_argument("--bits", action="append", choices=BITS)
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "qvla-real-graphs")
    args = parser.parse_args(argv)
    reason = lerobot_available()
    if reason:
        print(f"real_graphs: {reason}", file=sys.stderr)
        return 2
    graphs = ["denoise"] if args.full else (["denoise", "loop"] if args.graph == "both" else [args.graph])
    for name in args.policy or sorted(POLICIES):
        policy = POLICIES[name]
        scale = policy.full if args.full else policy.reduced
        start = time.perf_counter()
        model = policy.build(scale)
        built = {"build_seconds": round(time.perf_counter() - start, 1),
                 "parameters": int(sum(p.numel() for p in model.parameters()))}
        for graph in graphs:
            print(f"[{name} {scale.label} {graph}] exporting and compiling ...", flush=True)
            try:
                entry = run_graph(policy, model, scale, graph, args.workdir, tuple(args.bits or BITS))
            except Exception as exc:  # recorded, not hidden: the table says where it stopped
                entry = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300]}
            entry["model"] = built
            save_results({name: {scale.label: {graph: entry}}})
            print(json.dumps({k: v for k, v in entry.items() if k != "explain"}, indent=1)[:3000], flush=True)
        del model
    return 0

