"""Handoff to another runtime: the bundled policy's `--target qdq` output in OpenVINO vs ONNX Runtime.

What it measures, all in one process on one thread per session (CPU int8 features from
/proc/cpuinfo recorded beside every number):
- latency: FP32 / W8A8 / W4A8 (qdq, plus the ORT-lowered `ort-cpu` forms) in ORT's CPU provider and
  OpenVINO's CPU plugin, every session called in turn (interleaved, so machine load hits each
  alike), median of --reps calls on sample 0 of the recorded feeds;
- what OpenVINO really runs: its compiled model's runtime graph
  (`compiled_model.get_runtime_model()`, rt_info `layerType`, `runtimePrecision`,
  `primitiveType` and the element types of each node's inputs): how many FullyConnected nodes
  compute on int8 activations, on decompressed 4-bit weights, or in float; and, for comparison,
  the integer ops in ORT's own optimized graph;
- output error on recorded feeds (held-out rollouts of the float policy, batch 1 each): OpenVINO
  vs ORT on the same quantized model, vs ORT executing the QDQ graph as written (basic
  optimizations: the ONNX semantics), and each vs the float model;
- closed loop: `qvla-eval MODEL --runtime {onnxruntime,openvino}` on the same seeds.

    python -m bench.handoff --prepare          # runs the missing export / compile / feed-recording commands first

from the repository root.

Writes bench/results/handoff.json and handoff.md (every number with the command that made it) and
bench/results/handoff.eval.<config>.<runtime>.json (the qvla-eval result files).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
from onnx import numpy_helper, version_converter
from onnx.reference import ReferenceEvaluator

from bench.block_graphs import attention_graph, linear_graph
from qvla_compiler.cli import main as compile_main
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.cpu import INT8_FLAGS, cpu_flags, cpu_model
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.runtime.latency import summarize, time_in_turn
from qvla_compiler.runtime.policy import OnnxPolicy, import_openvino

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
CALIB = "models/checkpoints/calib.npz"
OTHER_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
RUNTIMES = ("onnxruntime", "openvino")
LINEAR_LAYERS = ("FullyConnected", "MatMul", "Convolution", "Gemm")
ORT_INTEGER_OPS = ("MatMulIntegerToFloat", "MatMulInteger", "QLinearMatMul", "MatMulNBits", "QGemm", "QLinearConv",
                   "ConvInteger", "DynamicQuantizeMatMul")


def sh(cmd: list[str]) -> str:
    return " ".join(shlex.quote(c) for c in cmd)


def configs(build: str) -> dict[str, dict]:
    """name -> model path and the command that makes it (run from the repo root)."""
    fp32 = f"{build}/vla.onnx"
    out = {"fp32": {"path": fp32, "command": ["qvla-export", "-o", fp32], "form": "float"}}
    for bits in ("w8a8", "w4a8"):
        path = f"{build}/vla.{bits}.qdq.onnx"
        out[bits] = {"path": path, "form": "qdq", "command": ["qvla-compile", fp32, "--calib", CALIB, "-o", path,
                                                              "--bits", bits, "--target", "qdq"]}
    for bits in ("w8a8", "w4a8"):
        path = f"{build}/vla.{bits}.ortcpu.onnx"
        out[f"{bits}-ort-cpu"] = {"path": path, "form": "ort-cpu",
                                  "command": ["qvla-compile", fp32, "--calib", CALIB, "-o", path, "--bits", bits]}
    return out


def feeds_command(build: str, feeds: str, samples: int) -> list[str]:
    return ["qvla-calib", f"{build}/vla.onnx", "-o", feeds, "--samples", str(samples), "--seed", "700000",
            "--threads", "1", "--no-progress"]


def cpu_info() -> dict:
    flags = cpu_flags()
    return {"model": cpu_model(), "cpu_count": os.cpu_count(),
            "int8_flags": {f: f in flags for f in INT8_FLAGS}, "other_flags": {f: f in flags for f in OTHER_FLAGS},
            "int8_dot_product": any(f in flags for f in INT8_FLAGS)}


def prepare(cfgs: dict, build: str, feeds: str, samples: int, run_missing: bool) -> list[dict]:
    steps = [(cfgs["fp32"]["path"], cfgs["fp32"]["command"]), (feeds, feeds_command(build, feeds, samples))]
    steps += [(c["path"], c["command"]) for n, c in cfgs.items() if n != "fp32"]
    return make_missing(steps, run_missing, "bench/handoff.py")


def make_missing(steps: list[tuple[str, list[str]]], run_missing: bool, script: str) -> list[dict]:
    """Each (path, command) in turn: a missing file is made by its command (run from the repo root)
    with `run_missing`, else `script` exits naming the command; returns path, command and sha256 of each."""
    done = []
    for path, cmd in steps:
        if not (REPO / path).exists():
            if not run_missing:
                sys.exit(f"{script}: {path} is missing; make it with `{sh(cmd)}` or pass --prepare")
            print(f"[{Path(script).stem}] {sh(cmd)}", flush=True)
            subprocess.run(cmd, cwd=REPO, check=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        done.append({"path": path, "command": sh(cmd), "sha256": file_sha256(REPO / path)})
    return done


def ort_session(path, as_written: bool = False, optimized_path: str | None = None):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if as_written:
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    if optimized_path:
        opts.optimized_model_filepath = optimized_path
        opts.log_severity_level = 3  # not the warning that a serialized ENABLE_ALL graph is hardware-specific
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def ort_integer_ops(path) -> dict:
    """Integer ops in ORT's own optimized graph (what its CPU provider runs)."""
    with tempfile.TemporaryDirectory() as tmp:
        opt = str(Path(tmp) / "optimized.onnx")
        ort_session(path, optimized_path=opt)
        ops = Counter(n.op_type for n in onnx.load(opt, load_external_data=False).graph.node)
    return {op: ops[op] for op in ORT_INTEGER_OPS if ops[op]}


def openvino_census(compiled) -> dict:
    """What the CPU plugin's compiled graph runs: per linear-type node its runtime precision, the
    element types of its activation and weight inputs, and the kernel (primitiveType)."""
    rt = compiled.get_runtime_model()
    nodes, by_kind, by_type = [], Counter(), Counter()
    for op in rt.get_ordered_ops():
        info = op.get_rt_info()
        layer = info["layerType"].astype(str)
        by_type[(layer, info["runtimePrecision"].astype(str))] += 1
        if layer not in LINEAR_LAYERS:
            continue
        ins = [op.input(i).get_element_type().get_type_name() for i in range(op.get_input_size())]
        act, weight = ins[0], ins[1] if len(ins) > 1 else "-"
        if act in ("u8", "i8"):
            kind = "int8 compute"
        elif weight in ("i4", "u4", "i8", "u8", "nf4", "f4e2m1"):
            kind = f"{weight} weights decompressed, {act} compute"
        else:
            kind = f"{act} compute"
        by_kind[(layer, kind)] += 1
        nodes.append({"name": op.get_friendly_name(), "layerType": layer, "kind": kind,
                      "runtimePrecision": info["runtimePrecision"].astype(str),
                      "primitiveType": info["primitiveType"].astype(str), "input_precisions": ins,
                      "originalLayersNames": info["originalLayersNames"].astype(str)})
    return {"linear_nodes_by_kind": {f"{l}: {k}": v for (l, k), v in sorted(by_kind.items())},
            "layers_by_type_and_precision": {f"{l} {p}": v for (l, p), v in sorted(by_type.items())},
            "linear_nodes": nodes}


def time_interleaved(calls: dict, reps: int, warmup: int = 3) -> dict:
    return {k: {**summarize(v), "calls": reps} for k, v in time_in_turn(calls, reps, warmup).items()}


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-12))


def error_summary(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """The project's relative action-chunk error mean|a - b| / mean|b| over every feed (as
    bench/reparam_ablation.py), the same per feed (its median and worst), and the largest |a - b|."""
    a = np.stack([np.asarray(x, np.float64) for x, _ in pairs])
    b = np.stack([np.asarray(y, np.float64) for _, y in pairs])
    d = np.abs(a - b)
    per_feed = d.reshape(len(pairs), -1).mean(1) / np.maximum(np.abs(b).reshape(len(pairs), -1).mean(1), 1e-12)
    return {"rel": float(d.mean() / max(float(np.abs(b).mean()), 1e-12)), "rel_per_feed_median": float(np.median(per_feed)),
            "rel_per_feed_max": float(per_feed.max()), "max_abs": float(d.max()), "samples": len(pairs)}


def fit_int16(src, dst) -> int:
    """Copy of a W8A8 qdq model with its int8 weights re-quantized to |q| <= 63 (q/2, scale*2), so
    pairs of u8 x s8 products fit int16 (255 * 63 * 2 < 32767). Returns how many weights changed."""
    model = onnx.load(str(src))
    inits = {i.name: i for i in model.graph.initializer}
    changed = 0
    for node in model.graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in inits:
            q = numpy_helper.to_array(inits[node.input[0]])
            if q.dtype == np.int8:
                scale = numpy_helper.to_array(inits[node.input[1]])
                inits[node.input[0]].CopyFrom(numpy_helper.from_array(
                    np.clip(np.round(q.astype(np.float32) / 2), -63, 63).astype(np.int8), node.input[0]))
                inits[node.input[1]].CopyFrom(numpy_helper.from_array((scale * 2).astype(scale.dtype), node.input[1]))
                changed += 1
    onnx.save(model, str(dst))
    return changed


def small_graphs(ov) -> list[dict]:
    """bench/block_graphs.py's linear and attention blocks (as tests/test_handoff.py builds them), compiled
    with --target qdq: OpenVINO, ORT's default level and the ONNX reference evaluator vs ORT executing the
    QDQ as written; W8A8 with the default 7-bit weights and with --cpu vnni's full-range ones. Error: max |a - b| / max |b|."""
    def ov_run(path, feeds):
        core = ov.Core()
        cm = core.compile_model(core.read_model(str(path)), "CPU", {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1,
                                                                   "INFERENCE_PRECISION_HINT": "f32"})
        return cm.create_infer_request().infer(feeds, share_outputs=False)[cm.output(0)]

    def ort_run(path, feeds, as_written=True):
        return ort_session(path, as_written=as_written).run(None, feeds)[0]

    def ref_run(path, feeds):
        m = onnx.load(str(path))
        if next(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) < 19:
            m = version_converter.convert_version(m, 19)  # the evaluator has QuantizeLinear/DequantizeLinear >= 19 only
        return ReferenceEvaluator(m).run(None, feeds)[0]

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for case in ("linear", "attention"):
            model, _ = linear_graph(k=64, n=32) if case == "linear" else attention_graph(heads=2, head_dim=8)
            src = root / f"{case}.onnx"
            ir.save(model, src)
            width = 64 if case == "linear" else 16
            np.savez(root / "calib.npz", x=np.random.default_rng(0).standard_normal((16, 5, width)).astype(np.float32))
            feeds = {"x": np.random.default_rng(1).standard_normal((2, 5, width)).astype(np.float32)}
            flags = ["--layout", "all", "--noise-input", "x"] + (["--role-override", "*=mlp"] if case == "linear" else [])
            # W8A8 twice: the default (--cpu generic: 7-bit weights, safe on any x86 CPU) and --cpu vnni
            # (full-range weights, for CPUs whose int8 dot products do not saturate)
            for bits, cpu_flags in (("w8a8", []), ("w8a8", ["--cpu", "vnni"]), ("w4a8", [])):
                out = root / f"{case}.{bits}{'.full' if cpu_flags else ''}.onnx"
                compile_flags = ["--bits", bits, "--target", "qdq", *cpu_flags, *flags]
                if compile_main([str(src), "--calib", str(root / "calib.npz"), "-o", str(out), *compile_flags]) != 0:
                    raise RuntimeError(f"qvla-compile {case} {' '.join(compile_flags)} failed")
                w = ort_run(out, feeds)
                rows.append({"graph": case, "bits": bits, "compile_flags": " ".join(compile_flags),
                             "as_written_vs_float": rel(w, ort_run(src, feeds)),
                             "reference_vs_as_written": rel(ref_run(out, feeds), w),
                             "openvino_vs_as_written": rel(ov_run(out, feeds), w),
                             "onnxruntime_default_vs_as_written": rel(ort_run(out, feeds, False), w)})
    return rows


def eval_command(model: str, runtime: str, reference: str, suite: str, episodes: int, out: str) -> list[str]:
    return ["qvla-eval", model, "--runtime", runtime, "--suite", suite, "--episodes", str(episodes), "--seed", "0",
            "--threads", "1", "--no-progress", "--out", out] + (["--reference", reference] if reference else [])


def closed_loop(cfgs: dict, names: list[str], suites: list[str], episodes: int, reuse: bool) -> list[dict]:
    rows = []
    reference = cfgs["fp32"]["path"]
    for suite, item in ((s, x) for s in suites for x in names):
        name, runtime = item.split(":")
        model = cfgs[name]["path"]
        out = f"bench/results/handoff.eval.{suite}.{name}.{runtime}.json"
        cmd = eval_command(model, runtime, None if name == "fp32" else reference, suite, episodes, out)
        res = json.loads((REPO / out).read_text()) if (REPO / out).exists() else None
        fresh = not (reuse and res and res.get("command") == cmd and res.get("model_sha256") == file_sha256(REPO / model))
        if fresh:
            print(f"[handoff] {sh(cmd)}", flush=True)
            subprocess.run(cmd, cwd=REPO, check=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
            res = json.loads((REPO / out).read_text())
        s = res["suites"][suite]
        rows.append({"suite": suite, "config": name, "runtime": runtime, "command": sh(cmd), "result": out,
                     "reused": not fresh,
                     "successes": s["successes"], "episodes": s["episodes"], "ci95": s["ci95"],
                     "per_episode": [e["success"] for e in res["episodes"]],
                     "action_error_mean_abs": s["action_error"]["mean_abs"] if s["action_error"] else None,
                     "latency_ms_p50": res["latency_ms"]["p50_chunk"],
                     "inference_precision_hint": res.get("runtime_info", {}).get("inference_precision_hint")})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--build", default="build")
    p.add_argument("--feeds", default="build/handoff_feeds.npz", help="recorded feeds for the output error")
    p.add_argument("--samples", type=int, default=32, help="feeds to record with --prepare (default 32)")
    p.add_argument("--reps", type=int, default=60, help="interleaved timed calls per session (default 60)")
    p.add_argument("--suites", default="spatial,long", help="closed-loop suites (default spatial,long: spatial is "
                   "the float policy's best suite, long its hardest)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--eval", default="fp32:onnxruntime,w4a8:onnxruntime,w4a8:openvino,w8a8:onnxruntime,w8a8:openvino",
                   help="closed-loop runs CONFIG:RUNTIME,... ('' = none)")
    p.add_argument("--reuse-eval", action="store_true",
                   help="keep a handoff.eval.*.json made by the same command on the same model bytes")
    p.add_argument("--prepare", action="store_true", help="run the missing export / compile / feed commands")
    p.add_argument("--out", default="bench/results/handoff")
    p.add_argument("--render-only", action="store_true", help="rewrite OUT.md from OUT.json, measuring nothing")
    args = p.parse_args(argv)
    command = sh(["python", "-m", "bench.handoff", *(argv if argv is not None else sys.argv[1:])])
    os.chdir(REPO)
    if args.render_only:
        out = Path(args.out)
        out.with_suffix(".md").write_text(render_md(json.loads(out.with_suffix(".json").read_text()), configs(args.build)))
        return 0

    try:
        ov = import_openvino()
    except QvlaInputError as exc:
        sys.exit(f"bench/handoff.py: {exc}")
    cfgs = configs(args.build)
    load_before = list(os.getloadavg())
    artifacts = prepare(cfgs, args.build, args.feeds, args.samples, args.prepare)
    cpu = cpu_info()
    with np.load(args.feeds) as data:
        recorded = {k: data[k] for k in data.files}
    n = len(next(iter(recorded.values())))
    samples = [{k: v[i:i + 1] for k, v in recorded.items()} for i in range(n)]

    policies = {(name, rt): OnnxPolicy(c["path"], threads=1, runtime=rt) for name, c in cfgs.items() for rt in RUNTIMES}
    runtime_info = {rt: policies[("fp32", rt)].runtime_info() for rt in RUNTIMES}
    # the sessions qvla-eval --threads 1 runs (a 1-thread ORT session has no pool that could spin)
    feed0 = samples[0]
    calls = {f"{name}/{rt}": (lambda pol=pol: pol.run(feed0)) for (name, rt), pol in policies.items()}
    print(f"[handoff] timing {len(calls)} sessions x {args.reps} interleaved calls", flush=True)
    latency = time_interleaved(calls, args.reps)
    load_after_timing = list(os.getloadavg())

    print("[handoff] runtime graphs and output error", flush=True)
    census = {name: openvino_census(policies[(name, "openvino")].session) for name in cfgs}
    ort_ops = {name: ort_integer_ops(c["path"]) for name, c in cfgs.items()}
    outputs = {}
    for (name, rt), pol in policies.items():
        outputs[(name, rt)] = [pol.run(s) for s in samples]
    for name, c in cfgs.items():
        if c["form"] == "qdq":
            written = ort_session(c["path"], as_written=True)
            names = [i.name for i in written.get_inputs()]
            outputs[(name, "as-written")] = [written.run(["actions"], {k: s[k] for k in names})[0] for s in samples]
    fp32 = outputs[("fp32", "onnxruntime")]
    errors = {}
    for name in cfgs:
        e = {"openvino_vs_onnxruntime": error_summary(list(zip(outputs[(name, "openvino")], outputs[(name, "onnxruntime")]))),
             "openvino_vs_fp32": error_summary(list(zip(outputs[(name, "openvino")], fp32))),
             "onnxruntime_vs_fp32": error_summary(list(zip(outputs[(name, "onnxruntime")], fp32)))}
        if (name, "as-written") in outputs:
            w = outputs[(name, "as-written")]
            e["openvino_vs_as_written"] = error_summary(list(zip(outputs[(name, "openvino")], w)))
            e["onnxruntime_vs_as_written"] = error_summary(list(zip(outputs[(name, "onnxruntime")], w)))
            e["as_written_vs_fp32"] = error_summary(list(zip(w, fp32)))
        errors[name] = e
    del policies
    print("[handoff] small graphs", flush=True)
    small = small_graphs(ov)

    evals = closed_loop(cfgs, [x for x in args.eval.split(",") if x], args.suites.split(","), args.episodes,
                        args.reuse_eval)

    rows = []
    for name, c in cfgs.items():
        o, v = latency[f"{name}/onnxruntime"], latency[f"{name}/openvino"]
        rows.append({"config": name, "form": c["form"], "model": c["path"],
                     "onnxruntime_ms": o["median_ms"], "openvino_ms": v["median_ms"],
                     "openvino_over_onnxruntime": round(v["median_ms"] / o["median_ms"], 3),
                     "onnxruntime_vs_fp32": round(o["median_ms"] / latency["fp32/onnxruntime"]["median_ms"], 3),
                     "openvino_vs_fp32": round(v["median_ms"] / latency["fp32/openvino"]["median_ms"], 3)})
    result = {"command": command, "cpu": cpu, "load_average_before": load_before, "load_average_after_timing": load_after_timing,
              "versions": {"onnxruntime": ort.__version__, "openvino": ov.get_version(), "numpy": np.__version__,
                           "python": platform.python_version()},
              "runtime_info": runtime_info, "artifacts": artifacts, "feeds": {"path": args.feeds, "samples": n},
              "latency": {"rows": rows, "raw": latency, "reps": args.reps, "threads": 1,
                          "note": "median of interleaved calls in one process, batch 1, sample 0 of the feeds; ORT at its "
                                  "default optimization level with spinning off; OpenVINO CPU plugin, LATENCY hint, 1 stream, "
                                  "1 inference thread, INFERENCE_PRECISION_HINT f32, no core pinning"},
              "openvino_runtime_graph": census, "onnxruntime_integer_ops": ort_ops, "output_error": errors,
              "small_graphs": small,
              "closed_loop": evals}
    out = Path(args.out)
    write_json_atomic(out.with_suffix(".json"), result)
    out.with_suffix(".md").write_text(render_md(result, cfgs))
    print(f"[handoff] wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


def _flags(cpu: dict) -> str:
    return ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in {**cpu["int8_flags"], **cpu["other_flags"]}.items())


def render_md(r: dict, cfgs: dict) -> str:
    cpu, cmd = r["cpu"], r["command"]
    ov_info = r["runtime_info"]["openvino"]
    L = ["# Handoff: the qdq output in OpenVINO vs ONNX Runtime", "",
         f"Command: `{cmd}` (onnxruntime {r['versions']['onnxruntime']}, openvino {r['versions']['openvino']}; "
         f"CPU: {cpu['model']}, {cpu['cpu_count']} logical cores; /proc/cpuinfo: {_flags(cpu)}; load average before "
         f"{r['load_average_before'][0]:.2f}, after timing {r['load_average_after_timing'][0]:.2f}). OpenVINO: CPU plugin, "
         f"INFERENCE_PRECISION_HINT {ov_info['inference_precision_hint']}, EXECUTION_MODE_HINT "
         f"{ov_info['execution_mode_hint']}, PERFORMANCE_HINT {ov_info['performance_hint']}, "
         f"{ov_info['inference_num_threads']} thread, {ov_info['num_streams']} stream.", "",
         "Models and feeds (each made by the command beside it, run from the repository root):", ""]
    for a in r["artifacts"]:
        L.append(f"- `{a['path']}`: `{a['command']}` (sha256 {a['sha256'][:12]})")
    lat = r["latency"]
    L += ["", f"## Latency (batch 1, 1 thread, median of {lat['reps']} interleaved calls per session; command above)", "",
          "| config | form | ORT ms | OpenVINO ms | OpenVINO / ORT | ORT x own FP32 | OpenVINO x own FP32 |", "|---|---|---|---|---|---|---|"]
    for row in lat["rows"]:
        L.append(f"| {row['config']} | {row['form']} | {row['onnxruntime_ms']:.1f} | {row['openvino_ms']:.1f} | "
                 f"{row['openvino_over_onnxruntime']:.2f} | {row['onnxruntime_vs_fp32']:.2f} | {row['openvino_vs_fp32']:.2f} |")
    L += ["", "## What OpenVINO's compiled graph runs (`compiled_model.get_runtime_model()`; command above)", "",
          "Linear-type nodes of the runtime graph by the element type of their activation and weight inputs "
          "(rt_info `layerType`, `runtimePrecision`, `primitiveType`; per node in handoff.json), beside the "
          "integer ops in ORT's own optimized graph of the same model:", "",
          "| config | form | OpenVINO linear nodes | ORT integer ops |", "|---|---|---|---|"]
    for name, c in cfgs.items():
        kinds = "; ".join(f"{k} x{v}" for k, v in r["openvino_runtime_graph"][name]["linear_nodes_by_kind"].items())
        ops = ", ".join(f"{k} x{v}" for k, v in r["onnxruntime_integer_ops"][name].items()) or "none"
        L.append(f"| {name} | {c['form']} | {kinds} | {ops} |")
    n = r["feeds"]["samples"]
    L += ["", f"## Output error on {n} recorded feeds (`{r['feeds']['path']}`; command above)", "",
          "Each cell: relative action-chunk error mean|a - b| / mean|b| over all feeds (the metric of "
          "bench/reparam_ablation.py) / the worst single feed's. "
          "'as written' = ORT with basic optimizations only, which executes the QDQ graph in float as the ONNX "
          "semantics define it (on the small graphs of tests/test_handoff.py it equals onnx.reference.ReferenceEvaluator "
          "to 1e-4).", "",
          "| config | OpenVINO vs ORT | OpenVINO vs as written | ORT vs as written | OpenVINO vs FP32 | ORT vs FP32 | as written vs FP32 |",
          "|---|---|---|---|---|---|---|"]

    def cell(e, key):
        x = e.get(key)
        return f"{x['rel']:.2e} / {x['rel_per_feed_max']:.2e}" if x else "-"

    for name, e in r["output_error"].items():
        L.append(f"| {name} | {cell(e, 'openvino_vs_onnxruntime')} | {cell(e, 'openvino_vs_as_written')} | "
                 f"{cell(e, 'onnxruntime_vs_as_written')} | {cell(e, 'openvino_vs_fp32')} | {cell(e, 'onnxruntime_vs_fp32')} | "
                 f"{cell(e, 'as_written_vs_fp32')} |")
    if r.get("small_graphs"):
        L += ["", "## Small graphs (bench/block_graphs.py's blocks, built as tests/test_handoff.py does; command above)", "",
              "max |a - b| / max |b| on 2 random feeds, each vs ORT executing the compiled QDQ graph as written.", "",
              "| graph | compile flags | as written vs float | reference evaluator | OpenVINO | ORT default level |",
              "|---|---|---|---|---|---|"]
        for g in r["small_graphs"]:
            f = lambda k: f"{g[k]:.2e}" if k in g else "-"  # noqa: E731
            L.append(f"| {g['graph']} | `{g['compile_flags']}` | {g['as_written_vs_float']:.3f} | "
                     f"{f('reference_vs_as_written')} | {f('openvino_vs_as_written')} | {f('onnxruntime_default_vs_as_written')} |")
    if r["closed_loop"]:
        L += ["", "## Closed loop (each row: its own command; same seeds 0..N-1, same noise)", "",
              "| suite | config | runtime | success | 95% Wilson | mean abs action error vs FP32 (ORT, same feeds) | "
              "policy chunk p50 ms | command |",
              "|---|---|---|---|---|---|---|---|"]
        for e in r["closed_loop"]:
            err = f"{e['action_error_mean_abs']:.4f}" if e["action_error_mean_abs"] is not None else "-"
            L.append(f"| {e['suite']} | {e['config']} | {e['runtime']} | {e['successes']}/{e['episodes']} | "
                     f"[{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}] | {err} | {e['latency_ms_p50']:.1f} | `{e['command']}` |")
        by = {(e["suite"], e["config"], e["runtime"]): e for e in r["closed_loop"]}
        L.append("")
        for suite, name in sorted({(e["suite"], e["config"]) for e in r["closed_loop"]}):
            a, b = by.get((suite, name, "onnxruntime")), by.get((suite, name, "openvino"))
            if a and b:
                diff = sum(x != y for x, y in zip(a["per_episode"], b["per_episode"]))
                overlap = a["ci95"][0] <= b["ci95"][1] and b["ci95"][0] <= a["ci95"][1]
                L.append(f"- {suite} {name}: ORT {a['successes']}/{a['episodes']}, OpenVINO {b['successes']}/{b['episodes']}; "
                         f"{diff} of {a['episodes']} episodes end differently on the same seed; the 95% intervals "
                         f"{'overlap' if overlap else 'do not overlap'} (the two result files above).")
    L += ["", "Notes (what the tables above show, from the same command):",
          "- OpenVINO's low-precision transformations turn the W8A8 QDQ pairs into int8 FullyConnected nodes, "
          "and the W4A8 INT4 DequantizeLinear weights into weight decompression with f32 compute: at W4A8 the "
          "qdq form does not compute in integers in OpenVINO, while the ort-cpu form (INT4 -> Cast(INT8) -> "
          "com.microsoft MatMulIntegerToFloat, which OpenVINO's ONNX frontend implements) does.",
          "- ORT at its default level fuses no static W4A8 QDQ linear (it runs them in float from the "
          "dequantized weights); the W8A8 ones it fuses into MatMulIntegerToFloat are counted in the table above."]
    if not cpu["int8_dot_product"]:
        L.append("- This CPU has no VNNI/AMX-INT8: int8 GEMMs sum pairs of u8 x s8 products in int16 with saturation. "
                 "qvla's default --cpu generic therefore gives W8A8 7-bit weights in both forms; compiled with --cpu vnni "
                 "(full-range weights) W8A8 in OpenVINO and in ORT's fused kernels departs from the as-written output "
                 "on this CPU, and limiting those weights to 7 bits makes both match it to 1e-4 "
                 "(tests/test_handoff.py::test_full_range_w8a8_departs_only_by_int16_saturation).")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
