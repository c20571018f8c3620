"""The compiler on a larger graph of the bundled architecture (random weights, no closed loop), and
its compile time and peak memory against the graph's node count (`--sweep`).

    python bench/scale.py [--out bench/results/scale.json] [--build build/bench/scale] [--resume]
    python bench/scale.py --sweep [--sizes 1000,2000,5000,20000,50000] [--steps 4,8,16] [--taskset 0]
                          [--timeout S] [--compile-cmd CMD] [--sweep-out bench/results/scale_sweep.json]

`--sweep` (issue 34): default W4A8 compiles (`qvla-compile M --calib C -o OUT --report R`, a
subprocess each) of (a) a small action-head model, 6 linears (in/out projections, two MLP blocks
with RMSNorm and erf-GELU, an Euler step), whose velocity passes through a float remainder of N
elementwise nodes (Mul, Add, Tanh, Mul, Add, Relu repeating; `float_remainder_model`), for each N
in --sizes, and (b) the bundled policy exported at each of --steps denoise steps
(`qvla-export -o X.onnx --steps N --legacy`). Each row: the graph's node count, wall and CPU
seconds (user + system of the compile process and its threads, from os.wait4) and peak resident
size, the exact command and the load average around it; the CPU model and the core count are
recorded once. Written to --sweep-out (JSON) and beside it as Markdown, with the fitted slope of
CPU time against nodes (log-log, and seconds per 1,000 nodes) and t(20,000) / t(2,000).
`--taskset K` pins each compile to core K (one core; `taskset` from util-linux); `--compile-cmd`
replaces `qvla-compile` (another checkout, for a before/after).

The model is models/vla.py's VLA with wider and deeper pieces (LARGE below, ~106M parameters),
randomly initialised (seed 0; the zero-initialised action head output is given small random
weights so the output depends on the input), exported to ONNX with its weights in external data.
A calibration buffer of random policy inputs (`export.example_inputs`) stands in for rollouts.

Measured: `qvla-compile` (default W4A8) as a subprocess, its wall time and its peak resident set
size (ru_maxrss from os.wait4 on that very child) as a ratio to the float model's bytes on disk
(.onnx + .data), and the compiled model's output error against float on fresh random inputs, in
ONNX Runtime: mean |y - y_fp32| / mean |y_fp32|, and relative to what the network adds to the
start noise, mean |y - y_fp32| / mean |y_fp32 - y_0| with y_0 = clip(noise * std + mean) the output
of a zero velocity field (the output is noise + integrated velocity, so |y| alone flatters).
RSS counts file pages only while they are mapped and resident, and the compiler keeps its weights
in temporary files between ORT sessions (qvla_compiler/core/probes.py), so the peak size of those
files is reported beside it (peak_weight_file_ratio, from the instrumented run).

Why the export runs in its own process: Linux carries a process's resident high-water mark across
fork and exec, so a compile forked from a process holding the exported model would report that
process's size. This process stays small (no torch, no model) and forks only the measured child.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

if not __package__:  # run as a file: bench.resume imports as `python -m bench.scale` does from the repo root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from qvla_compiler.core.atomic import write_json_atomic

REPO = Path(__file__).resolve().parent.parent

LARGE = dict(vision_dim=256, vision_layers=4, vision_heads=4, vision_mlp=1024,
             llm_dim=768, llm_layers=10, llm_heads=12, llm_mlp=2048,
             dit_dim=512, dit_blocks=8, dit_heads=8, dit_mlp=2048)
SEED = 0
CALIB_SAMPLES = 16


ACTION_STD = 0.3  # action de-normalisation: keeps the clamp to [-1, 1] from hiding the output


def build_large_model(overrides: dict, seed: int = SEED):
    import torch

    from qvla_compiler.models.vla import VLA, VLAConfig

    torch.manual_seed(seed)
    model = VLA(VLAConfig(**overrides))
    # action_out is zero-initialised for training; with it the output would not depend on the input.
    torch.nn.init.normal_(model.dit.action_out.weight, std=0.02)
    cfg = model.cfg
    model.set_normalization(torch.zeros(cfg.state_dim), torch.ones(cfg.state_dim), torch.zeros(cfg.action_dim),
                            torch.full((cfg.action_dim,), ACTION_STD))
    return model.eval()


def export_external(model, path: Path) -> float:
    """ONNX export (models/export.py) re-saved with every weight in `<name>.data`; returns seconds."""
    import onnx

    from qvla_compiler.models.export import export_onnx

    start = time.perf_counter()
    tmp = path.with_name(".inline." + path.name)
    export_onnx(model, tmp)
    proto = onnx.load(str(tmp))
    for f in (path, path.with_name(path.name + ".data")):
        f.unlink(missing_ok=True)
    onnx.save_model(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=path.name + ".data", size_threshold=1024)
    tmp.unlink()
    return time.perf_counter() - start


def random_inputs(model, batch: int, seed: int) -> dict[str, np.ndarray]:
    from qvla_compiler.models.export import example_inputs, input_names

    ex = example_inputs(model, batch=batch, seed=seed)
    return {n: ex[n].numpy() for n in input_names(model)}


def export_stage(model_path: Path, buffer_path: Path, test_path: Path) -> None:
    """(child process) export the model with external data, the random buffer and the test feeds."""
    model = build_large_model(LARGE)
    print(f"scale: exporting a {model.num_parameters() / 1e6:.1f}M-parameter VLA with external data to {model_path}",
          flush=True)
    seconds = export_external(model, model_path)
    np.savez(buffer_path, **random_inputs(model, CALIB_SAMPLES, seed=0))
    np.savez(test_path, **random_inputs(model, 4, seed=1))
    (model_path.parent / "export.json").write_text(json.dumps({"parameters": model.num_parameters(),
                                                               "config": model.cfg.to_dict(),
                                                               "export_seconds": round(seconds, 1)}))


def compile_subprocess(command: list[str]) -> dict:
    """Run qvla-compile; its wall time and the peak RSS of that process (ru_maxrss, KiB on Linux)."""
    start = time.perf_counter()
    proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": proc.returncode, "seconds": round(time.perf_counter() - start, 2),
            "peak_rss_bytes": int(usage.ru_maxrss) * 1024, "output": output.strip().splitlines()[-3:]}


# The compile's phases whose resident-size high-water mark is attributed: functions, or a pass's
# `Class.call`, looked up by name (one that no longer exists is simply not attributed). The
# reparameterization passes run ORT statistics over the buffer; "CalibrateActivations" the
# teacher; ATM/OHB the student; "kernels_in_ort" builds the session whose optimized graph the
# census reads.
PHASES = (("qvla_compiler.cli", "load_model"),
          ("qvla_compiler.passes.rotate_residual_stream", "RotateResidual.call"),
          ("qvla_compiler.passes.smooth_linear_inputs", "SmoothActivations.call"),
          ("qvla_compiler.passes.rotate_head_channels", "RotateHeads.call"),
          ("qvla_compiler.passes.calibrate_activations", "CalibrateActivations.call"),
          ("qvla_compiler.passes.insert_qdq", "QuantizeLinears.call"),
          ("qvla_compiler.passes.fold_attention_temperature", "MatchAttentionTemperature.call"),
          ("qvla_compiler.passes.fold_output_balance", "BalanceOutputHeads.call"),
          ("qvla_compiler.compiler", "kernels_in_ort"), ("qvla_compiler.cli", "save_model"))


def rss_phases(compile_argv: list[str]) -> dict:
    """(child process) qvla-compile's cli.main in this process, with the peak RSS seen inside each phase.

    A sampling thread reads VmRSS every 20 ms and credits it to the innermost PHASES function
    running (else "other"); it also records the peak size of the weight files the compiler keeps
    in its temporary folder (qvla_compiler/core/probes.py: page cache and disk, not RSS). Diagnostic
    only: the headline number is the separate run's ru_maxrss.
    """
    import functools
    import importlib
    import threading

    from qvla_compiler.core.probes import weight_file_bytes

    stack, peaks, files = ["other"], {}, [0]

    def sample():
        while True:
            r = _rss_self()
            peaks[stack[-1]] = max(peaks.get(stack[-1], 0), r)
            files[0] = max(files[0], weight_file_bytes())
            time.sleep(0.02)

    def wrap(fn, name):
        @functools.wraps(fn)
        def wrapped(*a, **k):
            stack.append(name)
            try:
                return fn(*a, **k)
            finally:
                stack.pop()
        return wrapped

    for module_name, name in PHASES:
        owner = importlib.import_module(module_name)
        *path, attr = name.split(".")
        for part in path:
            owner = getattr(owner, part, None)
        if callable(getattr(owner, attr, None)):
            setattr(owner, attr, wrap(getattr(owner, attr), name.split(".")[0]))
    threading.Thread(target=sample, daemon=True).start()
    from qvla_compiler import cli

    rc = cli.main(compile_argv)
    time.sleep(0.05)
    return {"rc": rc, "peak_rss_bytes_by_phase": dict(sorted(peaks.items(), key=lambda kv: -kv[1])),
            "peak_weight_file_bytes": files[0]}


def output_error(fp32: Path, compiled: Path, feeds: dict[str, np.ndarray]) -> dict:
    import onnxruntime as ort

    def run(path):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        s = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        return s.run(["actions"], {i.name: feeds[i.name] for i in s.get_inputs()})[0].astype(np.float64)

    ref, y = run(fp32), run(compiled)
    y0 = np.clip(feeds["noise"].astype(np.float64) * ACTION_STD, -1.0, 1.0)
    diff = np.abs(y - ref)
    return {"mean_rel": float(diff.mean() / np.abs(ref).mean()),
            "mean_rel_to_signal": float(diff.mean() / np.abs(ref - y0).mean()), "max_abs": float(diff.max()),
            "mean_abs_ref": float(np.abs(ref).mean()), "mean_abs_signal": float(np.abs(ref - y0).mean()),
            "saturated_fraction_ref": float((np.abs(ref) >= 1.0).mean()), "batch": int(ref.shape[0])}


def _key(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:20]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "scale.json"))
    p.add_argument("--build", default=str(REPO / "build" / "bench" / "scale"))
    p.add_argument("--resume", action="store_true", help="skip when --out exists with the same key")
    p.add_argument("--compile-args", default="", help="extra qvla-compile arguments (default: none = W4A8 default)")
    p.add_argument("--sweep", action="store_true", help="compile time and peak memory against node count")
    p.add_argument("--sizes", default=",".join(map(str, SWEEP_SIZES)), help="--sweep: float-remainder node counts")
    p.add_argument("--steps", default=",".join(map(str, SWEEP_STEPS)), help="--sweep: bundled export's denoise steps")
    p.add_argument("--taskset", type=int, default=None, help="--sweep: pin each compile to this core")
    p.add_argument("--timeout", type=float, default=None, help="--sweep: stop a compile after this many seconds")
    p.add_argument("--compile-cmd", dest="compile_cmd", default="", help="--sweep: the compiler command (qvla-compile)")
    p.add_argument("--sweep-out", default=str(REPO / "bench" / "results" / "scale_sweep.json"))
    p.add_argument("--export-only", action="store_true", help=argparse.SUPPRESS)  # the export child
    p.add_argument("--rss-phases", action="store_true", help=argparse.SUPPRESS)  # the phase-attribution child
    args = p.parse_args(argv)
    if args.sweep:
        args.argv = argv
        if args.build == str(REPO / "build" / "bench" / "scale"):
            args.build = str(REPO / "build" / "bench" / "scale_sweep")
        return sweep(args)
    out, build = Path(args.out), Path(args.build)
    build.mkdir(parents=True, exist_ok=True)
    model_path, buffer_path, test_path = build / "vla_large.onnx", build / "calib_random.npz", build / "test_inputs.npz"
    if args.export_only:
        export_stage(model_path, buffer_path, test_path)
        return 0
    compiled, report_path = build / "vla_large.w4a8.onnx", build / "vla_large.w4a8.report.json"
    if args.rss_phases:
        phase_out = build / "phases.w4a8.onnx"
        result = rss_phases([str(model_path), "--calib", str(buffer_path), "-o", str(phase_out), *args.compile_args.split()])
        phase_out.unlink(missing_ok=True)
        print("RSS_PHASES " + json.dumps(result))
        return 0
    exe = shutil.which("qvla-compile")
    base = [exe] if exe else [sys.executable, "-m", "qvla_compiler.cli"]
    compile_cmd = [*base, str(model_path), "--calib", str(buffer_path), "-o", str(compiled), "--report", str(report_path),
                   *args.compile_args.split()]
    key = _key({"large": LARGE, "seed": SEED, "samples": CALIB_SAMPLES, "action_std": ACTION_STD,
                "compile_args": args.compile_args, "measurements": ["rss_by_phase"]})
    # the result is the compiler's too: a change to its code or defaults redoes the compile (the
    # random model, keyed without it, is kept)
    from bench.resume import compiler_digest

    result_key = _key({"model": key, "compiler": compiler_digest()})
    if args.resume and out.exists() and json.loads(out.read_text()).get("key") == result_key:
        print(f"scale: {out} is up to date")
        return 0
    meta = build / "model.json"
    data_path = model_path.with_name(model_path.name + ".data")
    fresh = meta.exists() and json.loads(meta.read_text()).get("key") == key
    if not (fresh and all(f.exists() for f in (model_path, data_path, buffer_path, test_path, build / "export.json"))):
        meta.unlink(missing_ok=True)
        rc = subprocess.run([sys.executable, __file__, "--build", str(build), "--export-only"], cwd=REPO).returncode
        if rc != 0:
            print(f"scale: export failed (exit {rc})", file=sys.stderr)
            return 1
        meta.write_text(json.dumps({"key": key}))
    exported = json.loads((build / "export.json").read_text())
    model_bytes = model_path.stat().st_size + data_path.stat().st_size

    print("scale: " + " ".join(compile_cmd), flush=True)
    compiled.unlink(missing_ok=True)
    run = compile_subprocess(compile_cmd)
    payload = {"stage": "scale", "key": result_key, "command": "python bench/scale.py" + (" " + " ".join(argv) if argv else ""),
               "compile_command": ["qvla-compile", *compile_cmd[len(base):]],
               "config": exported["config"], "parameters": exported["parameters"],
               "model_bytes": model_bytes, "export_seconds": exported["export_seconds"],
               "calib_samples": CALIB_SAMPLES, "rc": run["rc"], "compile_output": run["output"],
               "compile_seconds": run["seconds"], "peak_rss_bytes": run["peak_rss_bytes"],
               "peak_rss_ratio": round(run["peak_rss_bytes"] / model_bytes, 3),
               "parent_rss_bytes_at_fork": _rss_self()}
    if run["rc"] == 0:
        report = json.loads(report_path.read_text())
        with np.load(test_path) as t:
            feeds = {k: t[k] for k in t.files}
        payload.update(report_compile_seconds=report.get("compile_seconds"), census=report["census"],
                       compiled_bytes=compiled.stat().st_size, error=output_error(model_path, compiled, feeds))
        phases = subprocess.run([sys.executable, __file__, "--build", str(build), "--rss-phases",
                                 "--compile-args", args.compile_args], cwd=REPO, capture_output=True, text=True)
        line = next((ln for ln in phases.stdout.splitlines() if ln.startswith("RSS_PHASES ")), None)
        if line:
            result = json.loads(line[len("RSS_PHASES "):])
            payload["peak_rss_ratio_by_phase"] = {k: round(v / model_bytes, 3)
                                                  for k, v in result["peak_rss_bytes_by_phase"].items()}
            payload["peak_weight_file_ratio"] = round(result["peak_weight_file_bytes"] / model_bytes, 3)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, payload)
    print(json.dumps({k: v for k, v in payload.items() if k not in ("config",)}, indent=1))
    return 0 if run["rc"] == 0 else 1


SWEEP_SIZES = (1000, 2000, 5000, 20000, 50000)
SWEEP_STEPS = (4, 8, 16)
_TAIL_OPS = ("Mul", "Add", "Tanh", "Mul", "Add", "Relu")


def float_remainder_model(n_tail: int, path: Path, buffer_path: Path, *, action_dim: int = 32, dim: int = 64,
                          mlp: int = 128, blocks: int = 2, horizon: int = 8, samples: int = CALIB_SAMPLES,
                          seed: int = SEED) -> int:
    """A small action head whose velocity passes through `n_tail` elementwise nodes, and its buffer.

    noise (B, horizon, action_dim) -> in projection -> `blocks` x [RMSNorm -> fc1 -> erf-GELU -> fc2,
    residual Add] -> RMSNorm -> out projection -> n_tail nodes (_TAIL_OPS repeating, scalar
    constants) -> actions = noise + 0.25 * that (one Euler step: the roles pass finds the noise
    input and the action region). Default W4A8 quantizes the four MLP linears. Returns the node count.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    inits, nodes = [], []

    def const(name, array):
        inits.append(numpy_helper.from_array(np.asarray(array, dtype=np.float32), name))
        return name

    def node(op, inputs, name, **attrs):
        nodes.append(helper.make_node(op, inputs, [name + "_out"], name=name, **attrs))
        return name + "_out"

    def linear(x, k, n, tag):
        y = node("MatMul", [x, const(f"{tag}.w", rng.standard_normal((k, n)) / np.sqrt(k))], tag)
        return node("Add", [y, const(f"{tag}.b", rng.standard_normal(n) * 0.02)], f"{tag}.bias")

    def rms_norm(x, tag):
        mean_square = node("ReduceMean", [node("Pow", [x, const(f"{tag}.two", 2.0)], f"{tag}.pow")], f"{tag}.mean",
                           axes=[-1], keepdims=1)
        rms = node("Sqrt", [node("Add", [mean_square, const(f"{tag}.eps", 1e-6)], f"{tag}.add")], f"{tag}.sqrt")
        return node("Mul", [node("Div", [x, rms], f"{tag}.div"), const(f"{tag}.g", 1 + 0.1 * rng.standard_normal(dim))],
                    f"{tag}.scale")

    def gelu(x, tag):
        erf = node("Erf", [node("Div", [x, const(f"{tag}.sqrt2", np.sqrt(2.0))], f"{tag}.div")], f"{tag}.erf")
        half = node("Mul", [x, node("Add", [erf, const(f"{tag}.one", 1.0)], f"{tag}.add")], f"{tag}.mul")
        return node("Mul", [half, const(f"{tag}.half", 0.5)], f"{tag}.half")

    x = linear("noise", action_dim, dim, "action_in")
    for b in range(blocks):
        hidden = gelu(linear(rms_norm(x, f"block{b}.norm"), dim, mlp, f"block{b}.fc1"), f"block{b}.act")
        x = node("Add", [x, linear(hidden, mlp, dim, f"block{b}.fc2")], f"block{b}.residual")
    y = linear(rms_norm(x, "final_norm"), dim, action_dim, "action_out")
    scalars = {"Mul": const("tail.scale", 1.0005), "Add": const("tail.shift", 1e-3)}
    for i in range(n_tail):
        op = _TAIL_OPS[i % len(_TAIL_OPS)]
        y = node(op, [y, scalars[op]] if op in scalars else [y], f"tail{i}")
    y = node("Add", ["noise", node("Mul", [y, const("dt", 0.25)], "euler.dt")], "euler")
    shape = ["B", horizon, action_dim]
    graph = helper.make_graph(nodes, "float_remainder", [helper.make_tensor_value_info("noise", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info(y, TensorProto.FLOAT, shape)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    onnx.save(model, str(path))
    np.savez(buffer_path, noise=rng.standard_normal((samples, horizon, action_dim)).astype(np.float32))
    return len(nodes)


def _node_count(path: Path) -> int:
    import onnx

    return len(onnx.load(str(path), load_external_data=False).graph.node)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "unknown")
    except OSError:
        return "unknown"


def measure(command: list[str], timeout: float | None) -> dict:
    """Run `command`; its wall and CPU seconds (user + system, all its threads) and peak RSS (os.wait4),
    or, past `timeout`, the seconds it ran before it was stopped."""
    load = os.getloadavg()[0]
    start = time.perf_counter()
    with open(os.devnull, "w") as sink:
        proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=sink, text=True)
    timed_out = False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if timeout is not None and time.perf_counter() - start > timeout:
            proc.kill()  # our own child, by its id
            _, status, usage = os.wait4(proc.pid, 0)
            timed_out = True
            break
        time.sleep(0.2)
    wall = time.perf_counter() - start
    output = proc.stdout.read().strip().splitlines()
    proc.stdout.close()
    return {"rc": None if timed_out else os.waitstatus_to_exitcode(status), "timed_out": timed_out,
            "wall_seconds": round(wall, 2), "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1), "load_before": round(load, 2),
            "load_after": round(os.getloadavg()[0], 2), "output": output[-1:] if output else []}


def _fit(rows: list[dict], key: str) -> dict | None:
    """CPU or wall seconds against nodes: the log-log slope and a line t = a + b * nodes."""
    points = [(r["nodes"], r[key]) for r in rows if r["rc"] == 0]
    if len(points) < 2:
        return None
    n, t = np.array(points, dtype=np.float64).T
    slope = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    per_node, base = np.polyfit(n, t, 1)
    return {"loglog_slope": round(slope, 3), "seconds_per_1000_nodes": round(float(per_node) * 1000, 3),
            "intercept_seconds": round(float(base), 2), "points": len(points)}


def sweep(args) -> int:
    """--sweep: compile time and peak memory against node count (module docstring)."""
    build = Path(args.build)
    build.mkdir(parents=True, exist_ok=True)
    out = Path(args.sweep_out)
    compile_cmd = shlex.split(args.compile_cmd) if args.compile_cmd else [shutil.which("qvla-compile") or "qvla-compile"]
    shown = shlex.split(args.compile_cmd) if args.compile_cmd else ["qvla-compile"]
    pin = ["taskset", "-c", str(args.taskset)] if args.taskset is not None else []
    sizes = [int(x) for x in args.sizes.split(",") if x]
    steps = [int(x) for x in args.steps.split(",") if x]
    cases = []
    for n in sizes:
        model, buffer = build / f"float_remainder_{n}.onnx", build / f"float_remainder_{n}.calib.npz"
        if not (model.exists() and buffer.exists()):
            float_remainder_model(n, model, buffer)
        cases.append(("float remainder", n, model, buffer, f"python bench/scale.py --sweep (float_remainder_model({n}))"))
    calib = REPO / "models" / "checkpoints" / "calib.npz"
    for k in steps:
        model = build / f"vla_steps{k}.onnx"
        export = ["qvla-export", "-o", str(model), "--steps", str(k), "--legacy"]
        if not model.exists():
            rc = subprocess.run([shutil.which("qvla-export") or "qvla-export", *export[1:]], cwd=REPO,
                                stdout=subprocess.DEVNULL).returncode
            if rc != 0:
                print(f"scale: {' '.join(export)} failed (exit {rc})", file=sys.stderr)
                return 1
        cases.append(("bundled export", k, model, calib, " ".join(_relative(a) for a in export)))
    rows = []
    for kind, size, model, buffer, made_by in cases:
        compiled, report = build / f"{model.stem}.w4a8.onnx", build / f"{model.stem}.w4a8.report.json"
        for f in (compiled, report):
            f.unlink(missing_ok=True)
        command = [*pin, *compile_cmd, str(model), "--calib", str(buffer), "-o", str(compiled), "--report", str(report)]
        print("scale: " + " ".join(command), flush=True)
        run = measure(command, args.timeout)
        row = {"graph": kind, ("tail_nodes" if kind == "float remainder" else "steps"): size,
               "nodes": _node_count(model), "model_made_by": made_by,
               "command": " ".join(_relative(c) for c in [*pin, *shown, *command[len(pin) + len(compile_cmd):]]), **run}
        if run["rc"] == 0 and report.exists():
            rep = json.loads(report.read_text())
            row.update(nodes_after=rep.get("nodes_after"), report_compile_seconds=rep.get("compile_seconds"),
                       fusions=rep.get("fusions"))
        rows.append(row)
        print("scale: " + json.dumps({k: row[k] for k in ("nodes", "rc", "wall_seconds", "cpu_seconds", "peak_rss_mb")}),
              flush=True)
    remainder = [r for r in rows if r["graph"] == "float remainder"]
    by_nodes = {r["tail_nodes"]: r for r in remainder}
    ratio = {}
    if 2000 in by_nodes and 20000 in by_nodes and by_nodes[2000]["rc"] == 0 and by_nodes[20000]["rc"] == 0:
        ratio = {key: round(by_nodes[20000][key] / by_nodes[2000][key], 2) for key in ("cpu_seconds", "wall_seconds")}
    payload = {"stage": "scale_sweep", "command": "python bench/scale.py " + " ".join(args.argv),
               "cpu": _cpu_model(), "cores": os.cpu_count(), "taskset": args.taskset,
               "compile_cmd": " ".join(shown), "timeout": args.timeout, "rows": rows,
               "fit": {"float_remainder": {k: _fit(remainder, k) for k in ("cpu_seconds", "wall_seconds")},
                       "bundled": {k: _fit([r for r in rows if r["graph"] == "bundled export"], k)
                                   for k in ("cpu_seconds", "wall_seconds")}},
               "t20000_over_t2000": ratio}
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, payload)
    out.with_suffix(".md").write_text(sweep_markdown(payload))
    print(f"scale: wrote {out} and {out.with_suffix('.md')}")
    return 0 if all(r["rc"] == 0 for r in rows) else 1


def _relative(arg: str) -> str:
    try:
        return str(Path(arg).resolve().relative_to(REPO))
    except ValueError:
        return arg


def sweep_markdown(payload: dict) -> str:
    lines = [f"# Compile time and peak memory against graph size (`{payload['command']}`)", "",
             f"CPU: {payload['cpu']}, {payload['cores']} cores"
             + (f"; each compile pinned to core {payload['taskset']} (`taskset -c {payload['taskset']}`)"
                if payload["taskset"] is not None else "") + f"; compiler: `{payload['compile_cmd']}`. "
             "CPU s = user + system seconds of the compile process (all its threads); wall s depends on what "
             "else ran (the load average before/after each row).", "",
             "| graph | nodes | wall s | CPU s | peak RSS MB | load before/after | fusions | command |",
             "|---|---|---|---|---|---|---|---|"]
    for r in payload["rows"]:
        what = f"remainder {r['tail_nodes']}" if r["graph"] == "float remainder" else f"bundled, {r['steps']} steps"
        fusions = r.get("fusions") or {}
        fused = ", ".join(f"{k} {v}" for k, v in fusions.items() if isinstance(v, int)) or "-"
        if "held_out" in fusions:
            fused += "; held out: " + fusions["held_out"].split(" (")[0]
        wall = f"> {r['wall_seconds']} (stopped)" if r["timed_out"] else r["wall_seconds"]
        lines.append(f"| {what} | {r['nodes']} | {wall} | {r['cpu_seconds']} | {r['peak_rss_mb']} | "
                     f"{r['load_before']}/{r['load_after']} | {fused} | `{r['command']}` (model: `{r['model_made_by']}`) |")
    lines.append("")
    for graph, fits in payload["fit"].items():
        for key, fit in fits.items():
            if fit:
                lines.append(f"- {graph}, {key.replace('_', ' ')}: log-log slope {fit['loglog_slope']}, "
                             f"{fit['seconds_per_1000_nodes']} s per 1,000 nodes + {fit['intercept_seconds']} s "
                             f"({fit['points']} points)")
    if payload["t20000_over_t2000"]:
        lines.append(f"- t(20,000) / t(2,000): CPU {payload['t20000_over_t2000']['cpu_seconds']}, "
                     f"wall {payload['t20000_over_t2000']['wall_seconds']} (target <= 12)")
    return "\n".join(lines) + "\n"


def _rss_self() -> int:
    """This process's resident size now (the measured child's high-water mark starts at least here)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS"))


if __name__ == "__main__":
    sys.exit(main())
