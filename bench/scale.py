"""The compiler on a larger graph of the bundled architecture (random weights, no closed loop), and
its compile time and peak memory against the graph's node count (`--sweep`, bench/scale_sweep.py).

    python -m bench.scale [--out bench/results/scale.json] [--build build/bench/scale] [--resume]
    python -m bench.scale --sweep [--sizes 1000,2000,5000,20000,50000] [--steps 4,8,16] [--taskset 0]
                          [--timeout S] [--compile-cmd CMD] [--sweep-out bench/results/scale_sweep.json]

from the repository root.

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
import functools
import hashlib
import importlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from bench.resume import REPO, compiler_digest
from bench.scale_sweep import SWEEP_SIZES, SWEEP_STEPS, sweep
from qvla_compiler import cli
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.probes import weight_file_bytes

LARGE = dict(vision_dim=256, vision_layers=4, vision_heads=4, vision_mlp=1024,
             llm_dim=768, llm_layers=10, llm_heads=12, llm_mlp=2048,
             dit_dim=512, dit_blocks=8, dit_heads=8, dit_mlp=2048)
SEED = 0
CALIB_SAMPLES = 16


ACTION_STD = 0.3  # action de-normalisation: keeps the clamp to [-1, 1] from hiding the output


def build_large_model(overrides: dict, seed: int = SEED):
    import torch  # optional: torch (the sim extra), only in the export child (module docstring)

    from qvla_compiler.models.vla import VLA, VLAConfig  # optional: torch, as above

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
    from qvla_compiler.models.export import export_onnx  # optional: torch (the export child)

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
    from qvla_compiler.models.export import example_inputs, input_names  # optional: torch (the export child)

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
# reparameterization passes run ORT statistics over the buffer; "CalibrateFloatModel" the
# teacher; ATM/OHB the student; "kernels_in_ort" builds the session whose optimized graph the
# census reads.
PHASES = (("qvla_compiler.cli", "load_model"),
          ("qvla_compiler.passes.rotate_residual_stream", "RotateResidualStream.call"),
          ("qvla_compiler.passes.smooth_linear_inputs", "SmoothLinearInputs.call"),
          ("qvla_compiler.passes.rotate_head_channels", "RotateHeadChannels.call"),
          ("qvla_compiler.passes.calibrate_float_model", "CalibrateFloatModel.call"),
          ("qvla_compiler.passes.insert_qdq", "InsertQdq.call"),
          ("qvla_compiler.passes.fold_attention_temperature", "FoldAttentionTemperature.call"),
          ("qvla_compiler.passes.fold_output_balance", "FoldOutputBalance.call"),
          ("qvla_compiler.pipeline", "kernels_in_ort"), ("qvla_compiler.cli", "save_model"))


def rss_phases(compile_argv: list[str]) -> dict:
    """(child process) qvla-compile's cli.main in this process, with the peak RSS seen inside each phase.

    A sampling thread reads VmRSS every 20 ms and credits it to the innermost PHASES function
    running (else "other"); it also records the peak size of the weight files the compiler keeps
    in its temporary folder (qvla_compiler/core/probes.py: page cache and disk, not RSS). Diagnostic
    only: the headline number is the separate run's ru_maxrss.
    """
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
        try:
            owner = importlib.import_module(module_name)
        except ModuleNotFoundError:  # a module renamed since: its phase is not attributed
            continue
        *path, attr = name.split(".")
        for part in path:
            owner = getattr(owner, part, None)
        if callable(getattr(owner, attr, None)):
            setattr(owner, attr, wrap(getattr(owner, attr), name.split(".")[0]))
    threading.Thread(target=sample, daemon=True).start()
    rc = cli.main(compile_argv)
    time.sleep(0.05)
    return {"rc": rc, "peak_rss_bytes_by_phase": dict(sorted(peaks.items(), key=lambda kv: -kv[1])),
            "peak_weight_file_bytes": files[0]}


def output_error(fp32: Path, compiled: Path, feeds: dict[str, np.ndarray]) -> dict:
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
    result_key = _key({"model": key, "compiler": compiler_digest()})
    if args.resume and out.exists() and json.loads(out.read_text()).get("key") == result_key:
        print(f"scale: {out} is up to date")
        return 0
    meta = build / "model.json"
    data_path = model_path.with_name(model_path.name + ".data")
    fresh = meta.exists() and json.loads(meta.read_text()).get("key") == key
    if not (fresh and all(f.exists() for f in (model_path, data_path, buffer_path, test_path, build / "export.json"))):
        meta.unlink(missing_ok=True)
        rc = subprocess.run([sys.executable, "-m", "bench.scale", "--build", str(build), "--export-only"],
                            cwd=REPO).returncode
        if rc != 0:
            print(f"scale: export failed (exit {rc})", file=sys.stderr)
            return 1
        meta.write_text(json.dumps({"key": key}))
    exported = json.loads((build / "export.json").read_text())
    model_bytes = model_path.stat().st_size + data_path.stat().st_size

    print("scale: " + " ".join(compile_cmd), flush=True)
    compiled.unlink(missing_ok=True)
    run = compile_subprocess(compile_cmd)
    payload = {"stage": "scale", "key": result_key, "command": "python -m bench.scale" + (" " + " ".join(argv) if argv else ""),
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
        phases = subprocess.run([sys.executable, "-m", "bench.scale", "--build", str(build), "--rss-phases",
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



def _rss_self() -> int:
    """This process's resident size now (the measured child's high-water mark starts at least here)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS"))


if __name__ == "__main__":
    sys.exit(main())
