"""The qvla benchmark: every configuration on the same seeds and the same calibration buffer.

    python bench/run.py [--episodes 100] [--suites all] [--configs a,b,...] [--checkpoint PATH]
                        [--out bench/results] [--build build/bench] [--resume] [--stages ...] [--jobs 2]

Stages, each writing its own small JSON under --out (models and buffers go to --build):
    export    qvla-export of the checkpoint (once per denoising-step count)   export.sN.json
    calib     qvla-calib on the float model: the one buffer every config uses  calib.json
    compile   qvla-compile per config / ORT's quantizers for the baselines    compile/<config>.json
    latency   every model's chunk latency, interleaved in one process          latency.json
    scale     bench/scale.py: the compiler on a >= 100M-parameter random VLA    scale.json
    eval      closed loop per config and suite (qvla-eval protocol)           eval/<config>/<suite>.json
    report    summary.json, RESULTS.md and the PNG plots from the JSONs above
              (also refreshed after each config's evaluation, so partial results are readable)
With --resume a stage is skipped when its JSON exists with the same key (a hash of its command and
of the sha256 of every input file) and its artifacts are still in --build; anything whose inputs
changed is redone, and so is everything downstream of it (their keys contain those hashes).

Per-step action error: for each executed step, |a - a_FP32| averaged over the 4 action dims, with
a_FP32 from the float model on the very same feeds (qvla-eval --reference); the mean over steps is
qvla-eval's `action_error.mean_abs` (checked), the 95th percentile is over the same steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from qvla_compiler.core.atomic import atomic_path, write_text_atomic

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
sys.path.insert(0, str(BENCH))

STAGES = ("export", "calib", "compile", "latency", "scale", "eval", "report")


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    label: str
    kind: str  # "fp32" | "qvla" | "ort-static" | "ort-int4"
    args: tuple[str, ...] = ()
    steps: int | None = None  # denoising steps of the export; None = the checkpoint's own
    weight_bits: int | None = None
    group: str = ""


SQ = ("--bits", "w8a8", "--no-rotate", "--no-atm", "--no-ohb", "--smooth", "0.5", "--no-smooth-heldout")
CONFIGS = {c.name: c for c in [
    Config("fp32", "FP32 (teacher)", "fp32", group="reference"),
    Config("qv-w4a8", "QuantVLA W4A8 llm+dit-mlp (default)", "qvla", (), weight_bits=4, group="quantvla"),
    Config("ort-static-w8a8", "ORT quantize_static W8A8 (QDQ, per-channel, all MatMuls)", "ort-static",
           weight_bits=8, group="baseline"),
    Config("ort-int4", "ORT MatMulNBits int4 weight-only (block 128, acc 4)", "ort-int4", weight_bits=4,
           group="baseline"),
    Config("duquant-w4a8-all", "DuQuant-style W4A8 all (DiT attention too)", "qvla",
           ("--layout", "all", "--no-atm", "--no-ohb"), weight_bits=4, group="baseline"),
    Config("sq-w8a8-llm", "SmoothQuant W8A8 llm", "qvla", (*SQ, "--layout", "llm"), weight_bits=8, group="baseline"),
    Config("sq-w8a8", "SmoothQuant W8A8 llm+dit-mlp", "qvla", (*SQ, "--layout", "llm+dit-mlp"), weight_bits=8,
           group="baseline"),
    Config("qv-w4a8-llm", "QuantVLA W4A8 llm", "qvla", ("--layout", "llm"), weight_bits=4, group="quantvla"),
    Config("qv-w4a4", "QuantVLA W4A4 llm+dit-mlp", "qvla", ("--bits", "w4a4"), weight_bits=4, group="quantvla"),
    Config("qv-w8a8", "QuantVLA W8A8 llm+dit-mlp", "qvla", ("--bits", "w8a8"), weight_bits=8, group="quantvla"),
    Config("qv-w4a8-no-atm", "default, no ATM", "qvla", ("--no-atm",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-no-ohb", "default, no OHB", "qvla", ("--no-ohb",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-rotate", "default + head rotation", "qvla", ("--rotate",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-per-step", "default, per-step scales", "qvla", ("--per-step-scales",), weight_bits=4,
           group="ablation"),
    Config("fp32-s8", "FP32, 8 steps", "fp32", steps=8, group="steps"),
    Config("qv-w4a8-s8", "QuantVLA W4A8 default, 8 steps", "qvla", (), steps=8, weight_bits=4, group="steps"),
    Config("fp32-s16", "FP32, 16 steps", "fp32", steps=16, group="steps"),
    Config("qv-w4a8-s16", "QuantVLA W4A8 default, 16 steps", "qvla", (), steps=16, weight_bits=4, group="steps"),
]}


# ------------------------------------------------------------------------------------------------
# small utilities


_SHA_CACHE: dict[tuple, str] = {}


def sha256(path) -> str:
    """sha256 of a file (cached by path, size and mtime: a run hashes each model once)."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        from qvla_compiler.runtime.policy import file_sha256
        _SHA_CACHE[key] = file_sha256(path)
    return _SHA_CACHE[key]


_NOT_COMPILER = {"__init__.py", "demo.py", "plots.py", "testing.py"}  # no effect on a compiled model


@functools.cache
def compiler_digest() -> str:
    """sha256 of the compiler's sources (qvla_compiler/, passes/, bench/baselines.py): a compiled
    model is redone when the code that made it changes, e.g. a default such as head rotation."""
    h = hashlib.sha256()
    for f in sorted([*(REPO / "qvla_compiler").glob("*.py"), *(REPO / "passes").glob("*.py"), BENCH / "baselines.py"]):
        if not f.name.endswith("_test.py") and f.name not in _NOT_COMPILER:
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:20]


def stage_key(command: list[str], inputs: dict[str, str]) -> str:
    blob = json.dumps({"command": [str(c) for c in command], "inputs": inputs}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, payload: dict) -> None:
    from qvla_compiler.core.atomic import write_json_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, payload)


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "qvla_compiler", "passes", "runtime", "models"],
                               cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def checkpoint_step(path) -> int | None:
    """The training step a qvla checkpoint was saved at (its ``step`` entry), if recorded."""
    import torch

    try:
        step = torch.load(path, map_location="cpu", weights_only=False).get("step")
        return int(step) if step is not None else None
    except Exception:  # provenance only: never fail the benchmark over it
        return None


def rel(path) -> str:
    """A path as written in commands: relative to the repo when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Bench:
    """Paths, options and the resume check shared by the stages."""

    def __init__(self, args):
        self.args = args
        self.out = Path(args.out)
        self.build = Path(args.build)
        self.out.mkdir(parents=True, exist_ok=True)
        self.build.mkdir(parents=True, exist_ok=True)
        self.configs = [CONFIGS[n] for n in args.configs]
        self.revision = git_revision()

    def done(self, path: Path, key: str, artifacts=()) -> dict | None:
        """The stage's previous result if --resume and it is still valid, else None."""
        if not self.args.resume:
            return None
        prev = read_json(path)
        if prev is None or prev.get("key") != key:
            return None
        for a in artifacts:
            if not Path(a).exists():
                return None
        return prev

    def fp32_path(self, steps: int | None) -> Path:
        return self.build / ("fp32.onnx" if steps is None else f"fp32.s{steps}.onnx")

    def model_path(self, config: Config) -> Path:
        return self.fp32_path(config.steps) if config.kind == "fp32" else self.build / f"{config.name}.onnx"

    @property
    def calib_path(self) -> Path:
        return self.build / "calib.npz"

    def reference_of(self, config: Config) -> Path | None:
        """The float model a config's actions are compared against: FP32 with the same steps."""
        if config.kind == "fp32":
            return None if config.steps is None else self.fp32_path(None)
        return self.fp32_path(config.steps)


# ------------------------------------------------------------------------------------------------
# stages: export, calib, compile


def stage_export(b: Bench) -> None:
    from baselines import weight_accounting

    from qvla_compiler.models import export

    ckpt = Path(b.args.checkpoint)
    for steps in dict.fromkeys(c.steps for c in b.configs):
        out = b.fp32_path(steps)
        command = ["qvla-export", "--checkpoint", rel(ckpt), "-o", rel(out)] + ([] if steps is None else ["--steps", str(steps)])
        key = stage_key(command, {"checkpoint": sha256(ckpt)})
        path = b.out / f"export.s{steps or 'default'}.json"
        if b.done(path, key, [out]):
            continue
        log(" ".join(command))
        start = time.perf_counter()
        if export.main(command[1:]) != 0:
            raise SystemExit(f"bench: export failed: {' '.join(command)}")
        write_json(path, {"stage": "export", "key": key, "command": command, "checkpoint": rel(ckpt),
                          "checkpoint_sha256": sha256(ckpt), "checkpoint_step": checkpoint_step(ckpt),
                          "model": rel(out), "model_sha256": sha256(out),
                          "model_bytes": weight_accounting(out)["model_bytes"],
                          "seconds": round(time.perf_counter() - start, 2), "revision": b.revision})


def stage_calib(b: Bench) -> None:
    from qvla_compiler.runtime import calibrate

    model, out = b.fp32_path(None), b.calib_path
    command = ["qvla-calib", rel(model), "-o", rel(out), "--samples", str(b.args.calib_samples),
               "--per-task", str(b.args.calib_per_task), "--threads", str(b.args.threads), "--no-progress"]
    command += ["--max-steps", str(b.args.max_steps)] if b.args.max_steps else []
    key = stage_key(command, {"model": sha256(model)})
    path = b.out / "calib.json"
    if b.done(path, key, [out]):
        return
    log(" ".join(command))
    start = time.perf_counter()
    if calibrate.main(command[1:]) != 0:
        raise SystemExit(f"bench: calibration failed: {' '.join(command)}")
    write_json(path, {"stage": "calib", "key": key, "command": command, "model_sha256": sha256(model),
                      "buffer": rel(out), "buffer_sha256": sha256(out), "seconds": round(time.perf_counter() - start, 2),
                      "revision": b.revision})


def _report_summary(report: dict) -> dict:
    """The small parts of a qvla compile report the benchmark keeps (the full one stays in --build)."""
    quantized = {}
    for layer in report["layers"]:
        if layer["quantized"]:
            quantized[layer["name"]] = (layer["in_features"], layer["out_features"], layer["role"], layer["region"])
    transforms = report.get("transforms", {})
    return {
        "census": report["census"],
        "roles": report.get("roles"),
        "nodes_before": report.get("nodes_before"),
        "nodes_after": report.get("nodes_after"),
        "report_compile_seconds": report.get("compile_seconds"),
        "quantized_linears": len(quantized),
        "quantized_linears_by_role": _count(f"{v[3]}/{v[2]}" for v in quantized.values()),
        "quantized_fp32_weight_bytes": sum(4 * k * n for k, n, _, _ in quantized.values()),
        "smoothed": sum(bool(t.get("smoothed")) for t in transforms.values()),
        "rotated": sum(bool(t.get("rotated")) for t in transforms.values()),
        "atm": report.get("atm", {}),
        "ohb": report.get("ohb", {}),
        "logit_std": report.get("logit_std", {}),
    }


def _count(items) -> dict:
    out: dict[str, int] = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return dict(sorted(out.items()))


def compile_one(b: Bench, config: Config) -> None:
    from baselines import ort_int4_weight_only, ort_kernel_census, ort_quantize_static, weight_accounting

    from qvla_compiler import cli

    src, out, calib = b.fp32_path(config.steps), b.model_path(config), b.calib_path
    report_path = b.build / f"{config.name}.report.json"
    if config.kind == "qvla":
        command = ["qvla-compile", rel(src), "--calib", rel(calib), "-o", rel(out), "--report", rel(report_path),
                   *config.args]
    elif config.kind == "ort-static":
        command = ["python", "bench/baselines.py", "static", rel(src), "--calib", rel(calib), "-o", rel(out)]
    else:
        command = ["python", "bench/baselines.py", "int4", rel(src), "-o", rel(out)]
    inputs = {"model": sha256(src), "compiler": compiler_digest()} | (
        {"calib": sha256(calib)} if "--calib" in command else {})
    key = stage_key(command, inputs)
    path = b.out / "compile" / f"{config.name}.json"
    if b.done(path, key, [out]):
        return
    log(" ".join(command))
    for stale in (out, report_path):
        stale.unlink(missing_ok=True)
    start = time.perf_counter()
    payload = {"stage": "compile", "config": config.name, "label": config.label, "key": key, "command": command,
               "inputs_sha256": inputs, "revision": b.revision, "load_average": list(os.getloadavg())}
    if config.kind == "qvla":
        rc = cli.main(command[1:])
        payload["seconds"] = round(time.perf_counter() - start, 2)
        payload["rc"] = rc
        if report_path.exists():
            payload.update(_report_summary(read_json(report_path)))
    else:
        settings = ort_quantize_static(src, calib, out) if config.kind == "ort-static" else ort_int4_weight_only(src, out)
        payload.update(rc=0, seconds=round(time.perf_counter() - start, 2), settings=settings)
    payload["ok"] = payload["rc"] == 0 and out.exists()
    if payload["ok"]:
        payload["output_sha256"] = sha256(out)
        payload["bytes"] = weight_accounting(out)
        payload["bytes"]["fp32_model_bytes"] = weight_accounting(src)["model_bytes"]
        payload["ort_census"] = ort_kernel_census(out)
        if config.kind == "qvla":  # the report's quantized linears must be the file's quantized weights
            payload["bytes"]["matches_report"] = (
                payload["bytes"]["quantized_weights"] == payload["quantized_linears"]
                and payload["bytes"]["quantized_parts_fp32_weight_bytes"] == payload["quantized_fp32_weight_bytes"])
    write_json(path, payload)
    if not payload["ok"]:
        log(f"compile of {config.name} failed (exit {payload['rc']}); its later stages are skipped")


def stage_compile(b: Bench) -> None:
    for config in b.configs:
        if config.kind != "fp32":
            compile_one(b, config)


def built(b: Bench, config: Config) -> bool:
    if config.kind == "fp32":
        return b.model_path(config).exists()
    prev = read_json(b.out / "compile" / f"{config.name}.json")
    return bool(prev and prev.get("ok")) and b.model_path(config).exists()


# ------------------------------------------------------------------------------------------------
# stage: latency


# Round-robin over many sessions: a spinning pool would take the cores from the session timed next
# (bench/thread_spinning.py).
LATENCY_SESSION_CONFIG = {"session.intra_op.allow_spinning": "0"}


def stage_latency(b: Bench) -> None:
    """Median chunk latency of every model, all sessions in this process, timed round-robin."""
    import onnxruntime as ort

    configs = [c for c in b.configs if built(b, c)]
    models = {c.name: b.model_path(c) for c in configs}
    reps, threads = b.args.latency_reps, b.args.latency_threads
    command = ["python", "bench/run.py", "--stages", "latency", "--configs", ",".join(models), "--latency-reps", str(reps),
               "--latency-threads", *map(str, threads)]
    inputs = {name: sha256(p) for name, p in models.items()} | {"feed": sha256(b.calib_path)}
    key = stage_key(command, inputs | LATENCY_SESSION_CONFIG)  # a result timed otherwise is not resumed
    path = b.out / "latency.json"
    if b.done(path, key):
        return
    log(f"latency: {len(models)} models x threads {threads}, {reps} interleaved calls each")
    load_before = list(os.getloadavg())  # before timing: afterwards it counts this stage's own threads
    with np.load(b.calib_path) as data:
        feed_all = {k: data[k][:1] for k in data.files}
    rows = []
    for t in threads:
        sessions = {}
        for name, p in models.items():
            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = t, 1
            for entry, value in LATENCY_SESSION_CONFIG.items():
                opts.add_session_config_entry(entry, value)
            sessions[name] = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
        feeds = {n: {i.name: feed_all[i.name] for i in s.get_inputs()} for n, s in sessions.items()}
        times = {n: [] for n in sessions}
        for _ in range(3):
            for n, s in sessions.items():
                s.run(None, feeds[n])
        for _ in range(reps):
            for n, s in sessions.items():
                start = time.perf_counter()
                s.run(None, feeds[n])
                times[n].append(time.perf_counter() - start)
        med = {n: float(np.median(v)) * 1e3 for n, v in times.items()}
        for c in configs:
            base = CONFIGS["fp32"] if c.steps is None else next((x for x in configs if x.kind == "fp32" and x.steps == c.steps), None)
            base_ms = med.get(base.name) if base is not None else None
            rows.append({"config": c.name, "threads": t, "calls": reps, "median_ms": round(med[c.name], 3),
                         "p10_ms": round(float(np.percentile(times[c.name], 10)) * 1e3, 3),
                         "p90_ms": round(float(np.percentile(times[c.name], 90)) * 1e3, 3),
                         "vs": base.name if base_ms else None,
                         "ratio_to_fp32": round(med[c.name] / base_ms, 4) if base_ms else None})
        del sessions
    import onnxruntime
    write_json(path, {"stage": "latency", "key": key, "command": command, "inputs_sha256": inputs,
                      "onnxruntime": onnxruntime.__version__, "cpu_count": os.cpu_count(),
                      "load_average": load_before, "rows": rows, "revision": b.revision,
                      "note": "ratio_to_fp32 is against the FP32 export with the same denoising steps; "
                              "feed = sample 0 of the calibration buffer (batch 1); ORT thread spinning off"})


def stage_latency_all(b: Bench) -> None:
    stage_latency(b)
    stage_latency_breakdown(b)


def profile_ops(path: Path, feed: dict, reps: int) -> dict:
    """Per-call time by op type of one model in ORT's own profiler (1 thread)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.enable_profiling = True
    opts.profile_file_prefix = str(path.parent / f".profile-{path.stem}")
    s = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = {i.name: feed[i.name] for i in s.get_inputs()}
    for _ in range(3):
        s.run(None, feed)
    profile = Path(s.end_profiling())
    s = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    profile.unlink(missing_ok=True)
    for _ in range(reps):
        s.run(None, feed)
    profile = Path(s.end_profiling())
    events = json.loads(profile.read_text())
    profile.unlink(missing_ok=True)
    by_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + e["dur"] / reps
    return {"us_per_call": round(sum(by_op.values()), 1),
            "by_op_us": {k: round(v, 1) for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])}}


INTEGER_PATH_OPS = ("MatMulIntegerToFloat", "QuantizeLinear", "MatMulNBits", "QLinearMatMul", "DynamicQuantizeLinear",
                    "MatMulInteger", "DequantizeLinear", "Clip")


def stage_latency_breakdown(b: Bench, names=("fp32", "qv-w4a8", "qv-w8a8", "ort-static-w8a8"), reps: int = 20) -> None:
    """Where a chunk's time goes (ORT profiler, 1 thread): the floor a quantized model cannot go below.

    floor = (time outside the integer-path ops of the quantized model) / FP32 time: the latency
    ratio it would have if its integer kernels (and their activation quantization) took no time.
    """
    configs = [CONFIGS[n] for n in names if n in CONFIGS and CONFIGS[n] in b.configs and built(b, CONFIGS[n])]
    if not configs or configs[0].name != "fp32":
        return
    models = {c.name: b.model_path(c) for c in configs}
    command = ["python", "bench/run.py", "--stages", "latency", "--configs", ",".join(models)]
    inputs = {n: sha256(p) for n, p in models.items()} | {"feed": sha256(b.calib_path)}
    key = stage_key(command + ["breakdown", str(reps)], inputs)
    path = b.out / "latency_breakdown.json"
    if b.done(path, key):
        return
    log(f"latency breakdown (ORT profiler, 1 thread, {reps} calls): {', '.join(models)}")
    with np.load(b.calib_path) as data:
        feed = {k: data[k][:1] for k in data.files}
    rows = {n: profile_ops(p, feed, reps) for n, p in models.items()}
    fp32_us = rows["fp32"]["us_per_call"]
    for n, r in rows.items():
        integer = sum(v for k, v in r["by_op_us"].items() if k in INTEGER_PATH_OPS)
        r["integer_path_us"] = round(integer, 1)
        r["ratio_to_fp32"] = round(r["us_per_call"] / fp32_us, 4)
        r["floor_ratio_to_fp32"] = round((r["us_per_call"] - integer) / fp32_us, 4)
    write_json(path, {"stage": "latency_breakdown", "key": key, "command": command, "inputs_sha256": inputs,
                      "reps": reps, "rows": rows, "integer_path_ops": list(INTEGER_PATH_OPS), "revision": b.revision,
                      "note": "sums of ORT profiler kernel times per call (1 thread); floor = the ratio if the "
                              "integer-path ops were free"})


# ------------------------------------------------------------------------------------------------
# stage: closed-loop evaluation


def _recording_policy_class():
    from qvla_compiler.runtime.policy import OnnxPolicy

    class RecordingPolicy(OnnxPolicy):
        """An OnnxPolicy that keeps every action chunk it returns, in call order."""

        def __init__(self, path, threads=None):
            super().__init__(path, threads=threads)
            self.chunks: list[np.ndarray] = []

        def run(self, feeds):
            out = super().run(feeds)
            self.chunks.append(np.array(out[0], dtype=np.float64))
            return out

    return RecordingPolicy


def per_step_errors(result: dict, chunks: list[np.ndarray], ref_chunks: list[np.ndarray]) -> np.ndarray:
    """|a - a_ref| averaged over action dims, for every executed step, from the recorded chunks."""
    execute = result["execute"]
    counts = [min(execute, ep["steps"] - c * execute) for ep in result["episodes"]
              for c in range(math.ceil(ep["steps"] / execute))]
    if len(counts) != len(chunks) or len(counts) != len(ref_chunks):
        raise RuntimeError(f"recorded {len(chunks)} chunks ({len(ref_chunks)} reference), "
                           f"the episodes account for {len(counts)}")
    errors = [np.abs(a - r)[:n].mean(axis=-1) for a, r, n in zip(chunks, ref_chunks, counts)]
    return np.concatenate(errors) if errors else np.zeros(0)


def eval_one(b: Bench, config: Config, suite: str) -> None:
    import importlib.metadata

    import onnxruntime

    from qvla_compiler.runtime.evaluate import evaluate

    model, ref = b.model_path(config), b.reference_of(config)
    a = b.args
    command = ["qvla-eval", rel(model), "--suite", suite, "--episodes", str(a.episodes), "--seed", str(a.seed),
               "--threads", str(a.threads)]
    command += ["--reference", rel(ref)] if ref else []
    command += ["--max-steps", str(a.max_steps)] if a.max_steps else []
    inputs = {"model": sha256(model)} | ({"reference": sha256(ref)} if ref else {})
    key = stage_key(command, inputs)
    path = b.out / "eval" / config.name / f"{suite}.json"
    errors_path = b.build / "eval" / f"{config.name}.{suite}.npy"
    if b.done(path, key, [errors_path] if ref else []):
        return
    log(" ".join(command))
    Policy = _recording_policy_class()
    policy = Policy(model, threads=a.threads)
    reference = Policy(ref, threads=a.threads) if ref else None
    start = time.perf_counter()
    result = evaluate(policy, (suite,), a.episodes, a.seed, reference, a.max_steps, progress=False)
    payload = {"stage": "eval", "config": config.name, "suite": suite, "key": key, "command": command,
               "inputs_sha256": inputs, "seconds": round(time.perf_counter() - start, 1), "revision": b.revision,
               "versions": {"onnxruntime": onnxruntime.__version__, "mujoco": importlib.metadata.version("mujoco")},
               **result["suites"][suite], "latency_ms": result["latency_ms"], "episode_records": result["episodes"]}
    if ref:
        err = per_step_errors(result, policy.chunks, reference.chunks)
        expected = result["action_error"]
        if err.size != expected["count"] or not np.isclose(err.mean(), expected["mean_abs"], rtol=1e-9, atol=1e-15):
            raise RuntimeError(f"per-step errors disagree with qvla-eval's: {err.mean()} vs {expected['mean_abs']}")
        with atomic_path(errors_path, suffix=".npy") as tmp:
            np.save(tmp, err.astype(np.float32))
        payload["per_step_error"] = {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)),
                                     "count": int(err.size), "file": rel(errors_path)}
    write_json(path, payload)
    s = payload
    log(f"  {config.name} {suite}: {s['successes']}/{s['episodes']} in {s['seconds']:.0f} s")


def _evaluable(b: Bench, config: Config) -> bool:
    if not built(b, config):
        log(f"eval: {config.name} has no model (compile failed or not run); skipped")
        return False
    ref = b.reference_of(config)
    if ref is not None and not ref.exists():
        log(f"eval: reference {ref} of {config.name} is missing; skipped")
        return False
    return True


def eval_cost(config: Config) -> int:
    """Relative cost of a config's evaluation: its denoising steps, twice for a quantized config,
    which also runs its fp32 reference on every chunk."""
    return (config.steps or 4) * (1 if config.kind == "fp32" else 2)


def eval_lanes(configs: list[Config], jobs: int) -> list[list[Config]]:
    """Configs split over ``jobs`` processes, costliest first onto the least-loaded lane."""
    lanes: list[list[Config]] = [[] for _ in range(jobs)]
    load = [0] * jobs
    for c in sorted(configs, key=lambda c: -eval_cost(c)):
        i = load.index(min(load))
        lanes[i].append(c)
        load[i] += eval_cost(c)
    return [lane for lane in lanes if lane]


def _eval_in_workers(b: Bench, configs: list[Config]) -> None:
    """--jobs N: N worker processes of this script (one ORT thread each), each evaluating its lane;
    the results are the same files a single process writes (same keys, same seeds)."""
    a = b.args
    common = ["--checkpoint", str(Path(a.checkpoint).resolve()), "--episodes", str(a.episodes),
              "--suites", ",".join(a.suites), "--configs", ",".join(c.name for c in b.configs),
              "--out", str(Path(a.out).resolve()), "--build", str(Path(a.build).resolve()),
              "--seed", str(a.seed), "--threads", str(a.threads), "--stages", "eval", "--jobs", "1"]
    common += ["--max-steps", str(a.max_steps)] if a.max_steps else []
    common += ["--resume"] if a.resume else []
    procs = [subprocess.Popen([sys.executable, str(BENCH / "run.py"), *common, "--lane", ",".join(c.name for c in lane)],
                              cwd=REPO) for lane in eval_lanes(configs, a.jobs)]
    try:
        codes = [p.wait() for p in procs]
    finally:
        for p in procs:  # SIGTERM first: a worker logs it and its files are written atomically
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    failed = next((c for c in codes if c != 0), 0)
    if failed:
        log(f"eval: a worker failed (exit {failed}); rerun with --resume to continue")
        raise SystemExit(1)


def stage_eval(b: Bench) -> None:
    lane = set(b.args.lane.split(",")) if b.args.lane else None
    configs = [c for c in b.configs if (lane is None or c.name in lane) and _evaluable(b, c)]
    if b.args.jobs > 1:
        _eval_in_workers(b, configs)
    for config in configs:
        if b.args.jobs == 1:
            for suite in b.args.suites:
                eval_one(b, config, suite)
        pool_one(b, config)
        if "report" in b.args.stages and b.args.jobs == 1:  # a readable partial report per config
            stage_report(b)


# ------------------------------------------------------------------------------------------------
# stage: scale


def stage_scale(b: Bench) -> None:
    command = [sys.executable, str(BENCH / "scale.py"), "--out", rel(b.out / "scale.json"),
               "--build", rel(b.build / "scale")] + (["--resume"] if b.args.resume else [])
    log("scale: " + " ".join(command))
    rc = subprocess.run(command, cwd=REPO).returncode
    if rc != 0:
        log(f"scale stage failed (exit {rc})")


# ------------------------------------------------------------------------------------------------
# stage: report


def pool_one(b: Bench, config: Config) -> None:
    """Every suite of a config together: pooled success and the per-step error over all suites' steps."""
    from qvla_compiler.runtime.stats import wilson_interval

    parts = {s: read_json(b.out / "eval" / config.name / f"{s}.json") for s in b.args.suites}
    if any(p is None for p in parts.values()):
        return
    key = stage_key(["pool", *b.args.suites], {s: p["key"] for s, p in parts.items()})
    path = b.out / "eval" / config.name / "pooled.json"
    if b.done(path, key):
        return
    succ, eps = sum(p["successes"] for p in parts.values()), sum(p["episodes"] for p in parts.values())
    payload = {"stage": "pool", "config": config.name, "key": key, "suites": list(parts),
               "successes": succ, "episodes": eps, "success_rate": succ / eps, "ci95": list(wilson_interval(succ, eps)),
               "average_success_rate": float(np.mean([p["success_rate"] for p in parts.values()]))}
    if all("per_step_error" in p for p in parts.values()):
        files = [REPO / p["per_step_error"]["file"] if not Path(p["per_step_error"]["file"]).is_absolute()
                 else Path(p["per_step_error"]["file"]) for p in parts.values()]
        if not all(f.exists() for f in files):
            log(f"pool: per-step error files of {config.name} are missing; rerun its eval stage")
            return
        err = np.concatenate([np.load(f) for f in files]).astype(np.float64)
        payload["per_step_error"] = {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)), "count": int(err.size)}
    write_json(path, payload)


def _latency_rows(out: Path) -> tuple[dict, dict | None]:
    lat = read_json(out / "latency.json")
    rows = {}
    for r in (lat or {}).get("rows", []):
        rows.setdefault(r["config"], {})[str(r["threads"])] = r
    return rows, lat


def current_chain(out: Path) -> tuple[dict, dict]:
    """sha256 of each config's current model, following export -> calib -> compile; and the exports'.

    A compile result counts only if its inputs are the current export and buffer, so results left
    over from an earlier checkpoint (a resumed run redoes them one by one) never mix into the table.
    """
    exports = {}
    for path in out.glob("export.s*.json"):
        e = read_json(path)
        if e:
            exports[None if path.stem == "export.sdefault" else int(path.stem.split(".s")[1])] = e["model_sha256"]
    calib = (read_json(out / "calib.json") or {}).get("buffer_sha256")
    models = {}
    for name, c in CONFIGS.items():
        src = exports.get(c.steps)
        if c.kind == "fp32":
            models[name] = src
            continue
        comp = read_json(out / "compile" / f"{name}.json")
        if comp and comp.get("ok") and comp["inputs_sha256"].get("model") == src and \
                comp["inputs_sha256"].get("calib", calib) == calib:
            models[name] = comp["output_sha256"]
    return models, exports


def summarize(b: Bench) -> dict:
    """Everything the table, the targets and the plots need, read back from the (current) stage JSONs."""
    out = b.out
    models, exports = current_chain(out)
    lat_rows, lat = _latency_rows(out)
    lat_inputs = (lat or {}).get("inputs_sha256", {})
    configs, stale = [], []
    for c in CONFIGS.values():
        comp = read_json(out / "compile" / f"{c.name}.json")
        if c.kind == "fp32":
            exp = read_json(out / f"export.s{c.steps or 'default'}.json")
            comp = None if exp is None else {"ok": True, "command": exp["command"], "seconds": exp["seconds"],
                                             "bytes": {"model_bytes": exp.get("model_bytes")}}
        elif comp is not None and comp.get("ok") and c.name not in models:
            stale.append(f"compile/{c.name}.json")
            comp = None
        sha = models.get(c.name)
        ref = b.reference_of(c)
        ref_sha = None if ref is None else exports.get(None if c.kind == "fp32" else c.steps)
        suites = {}
        for s in b.args.suites:
            v = read_json(out / "eval" / c.name / f"{s}.json")
            if v is None:
                continue
            if sha is None or v["inputs_sha256"].get("model") != sha or v["inputs_sha256"].get("reference") != ref_sha:
                stale.append(f"eval/{c.name}/{s}.json")
                continue
            suites[s] = v
        pooled = read_json(out / "eval" / c.name / "pooled.json")
        if pooled and (set(pooled.get("suites", [])) != set(suites) or set(suites) != set(b.args.suites) or
                       pooled["key"] != stage_key(["pool", *b.args.suites], {s: v["key"] for s, v in suites.items()})):
            pooled = None
        latency = lat_rows.get(c.name, {}) if sha is not None and lat_inputs.get(c.name) == sha else {}
        if comp is None and not suites and not latency:
            continue
        configs.append({
            "name": c.name, "label": c.label, "group": c.group, "kind": c.kind, "steps": c.steps,
            "weight_bits": c.weight_bits, "compile": comp, "latency": latency,
            "suites": {s: {k: v[k] for k in ("successes", "episodes", "success_rate", "ci95", "command", "per_step_error")
                           if k in v} for s, v in suites.items()},
            "pooled": pooled,
        })
    summary = {"suites": b.args.suites, "configs": configs, "calib": read_json(out / "calib.json"),
               "export": read_json(out / "export.sdefault.json"),
               "latency_command": lat["command"] if lat else None,
               "latency_load_average": lat.get("load_average") if lat else None,
               "scale": read_json(out / "scale.json"), "revision": b.revision, "stale": stale}
    bd = read_json(out / "latency_breakdown.json")
    if bd and all(models.get(n) == sha for n, sha in bd["inputs_sha256"].items() if n != "feed"):
        summary["latency_breakdown"] = bd
    summary["targets"] = targets(summary)
    return summary


def _find(summary: dict, name: str) -> dict | None:
    return next((c for c in summary["configs"] if c["name"] == name), None)


def _lat_ratio(c: dict | None, threads: str) -> float | None:
    r = (c or {}).get("latency", {}).get(threads)
    return r["ratio_to_fp32"] if r else None


def _avg(c: dict | None) -> float | None:
    return c["pooled"]["average_success_rate"] if c and c.get("pooled") else None


def _err(c: dict | None, key: str = "mean") -> float | None:
    return c["pooled"].get("per_step_error", {}).get(key) if c and c.get("pooled") else None


def targets(summary: dict) -> list[dict]:
    """The issue's performance targets, each with the measured number (None = not measured yet)."""
    f = lambda n: _find(summary, n)  # noqa: E731
    rows = []

    def add(name, measured, limit, ok, detail=""):
        rows.append({"target": name, "measured": measured, "limit": limit,
                     "met": None if measured is None or any(m is None for m in np.atleast_1d(measured)) else bool(ok),
                     "detail": detail})

    breakdown = (summary.get("latency_breakdown") or {}).get("rows", {})
    for cfg, limit in (("qv-w4a8", 0.5), ("qv-w8a8", 0.35)):
        r = [_lat_ratio(f(cfg), t) for t in ("1", "2")]
        floor = breakdown.get(cfg, {}).get("floor_ratio_to_fp32")
        add(f"{cfg} chunk latency <= {limit}x FP32 (1 thread, 2 threads)", r, limit,
            None not in r and max(r) <= limit,
            "" if floor is None else f"profiler: with free integer kernels it would still be {floor:.3f}x FP32")
    qs, qv = f("ort-static-w8a8"), f("qv-w4a8")
    speed = []
    for t in ("1", "2"):
        a, q = (qs or {}).get("latency", {}).get(t), (qv or {}).get("latency", {}).get(t)
        speed.append(round(a["median_ms"] / q["median_ms"], 3) if a and q else None)
    add("qv-w4a8 >= 3x faster than ORT quantize_static's output (1 thread, 2 threads)", speed, 3.0,
        None not in speed and min(speed) >= 3.0)
    part = ((qv or {}).get("compile") or {}).get("bytes", {}).get("quantized_parts_vs_fp32")
    add("W4 quantized parts' weights <= 15% of their FP32 bytes (qv-w4a8)", part, 0.15, part is not None and part <= 0.15)
    secs = ((qv or {}).get("compile") or {}).get("seconds")
    add("compile of the bundled model, calibration on the buffer included, <= 60 s (qv-w4a8, wall)", secs, 60.0,
        secs is not None and secs <= 60.0,
        "the buffer's recording (qvla-calib rollouts) is separate: " +
        (f"{summary['calib']['seconds']:.0f} s" if summary.get("calib") else "not run"))
    fp = _avg(f("fp32"))
    for cfg, pp in (("qv-w4a8", 1.0), ("qv-w4a4", 3.0)):
        a = _avg(f(cfg))
        d = None if a is None or fp is None else round(100 * (a - fp), 2)
        add(f"{cfg} average success >= FP32 - {pp:g} pp", d, -pp, d is not None and d >= -pp,
            "measured = difference in percentage points")
    for bits, ours, others in ((4, "qv-w4a8", ("duquant-w4a8-all", "ort-int4")),
                               (8, "qv-w8a8", ("sq-w8a8-llm", "sq-w8a8", "ort-static-w8a8"))):
        mine = _err(f(ours))
        theirs = {o: _err(f(o)) for o in others}
        vals = [mine, *theirs.values()]
        add(f"W{bits}: {ours} per-step action error (mean) below every baseline ({', '.join(others)})",
            vals, None, None not in vals and all(mine < v for v in theirs.values()),
            "measured = [ours, " + ", ".join(others) + "]")
    sc = summary.get("scale")
    ratio = sc.get("peak_rss_ratio") if sc else None
    add("scale: compile peak RSS <= 3x the model's bytes", ratio, 3.0, ratio is not None and ratio <= 3.0)
    return rows


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _num(x, fmt="{:.3g}") -> str:
    return "-" if x is None else fmt.format(x)


def _cell(s: dict | None) -> str:
    if not s:
        return "pending"
    return f"{s['successes']}/{s['episodes']} ({_pct(s['success_rate'])}) [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"


def markdown(summary: dict) -> str:
    suites = summary["suites"]
    L = ["# qvla benchmark results", "",
         f"Re-create every file here: `{summary.get('bench_command', 'python bench/run.py --resume')}` "
         f"(code revision {summary['revision']}). Every number below comes from the command listed for its row "
         "under *Commands* (success and action error: that row's `qvla-eval` commands; bytes, compile time and "
         "census: its compile command; latency: the latency command).", ""]
    if summary.get("export"):
        e = summary["export"]
        L += [f"Model: `{e['checkpoint']}` (training step {e.get('checkpoint_step')}, sha256 {e['checkpoint_sha256'][:12]}), "
              f"exported by `{' '.join(e['command'])}`.", ""]
    if summary.get("calib"):
        c = summary["calib"]
        L += [f"Calibration buffer (shared by every config): `{' '.join(c['command'])}` ({c['seconds']:.0f} s).", ""]
    L += ["## Closed loop", "",
          "Success: successes/episodes (%) [95% Wilson interval]; same seeds and noise for every row. "
          "Per-step action error: |a - a_FP32| of each executed step averaged over the 4 action dims, FP32 run on the "
          "same feeds (for the 8/16-step FP32 rows: vs the 4-step FP32).", "",
          "| config | " + " | ".join(suites) + " | avg % | err mean | err p95 |",
          "|---" * (len(suites) + 4) + "|"]
    for c in summary["configs"]:
        p = c.get("pooled") or {}
        err = p.get("per_step_error", {})
        L.append(f"| {c['name']} | " + " | ".join(_cell(c["suites"].get(s)) for s in suites) +
                 f" | {_pct(p.get('average_success_rate'))} | {_num(err.get('mean'))} | {_num(err.get('p95'))} |")
    L += ["", "## Deployment (ONNX Runtime CPU)", "",
          "Quantized parts: the weights of the linears quantized (report-marked for qvla rows; for ORT's baselines the "
          "MatMuls their tools quantized), FP32 = 4KN (+4N bias), quantized = integer weights (INT4 = 0.5 byte) + scales "
          "+ zero points (+ float bias). Model = all initializers as stored (x FP16 = against the FP32 model's "
          "bytes / 2). Latency: median chunk latency over the interleaved calls (ORT thread spinning off: the sessions are timed in turn) as a ratio to FP32 with the same steps (ms in brackets). Census: selected linears on an "
          "integer kernel / selected (qvla report; per unrolled node), or for ORT baselines quantized weights on an "
          "integer kernel / quantized weights, from ORT's optimized graph.", "",
    ]
    load = summary.get("latency_load_average")
    if load and load[0] > 0.5 * (os.cpu_count() or 1):
        L += [f"**Caveat:** the latency stage ran with a 1-minute load average of {load[0]:.2f} on {os.cpu_count()} cores "
              "(other jobs running); the timings are interleaved so the ratios share the load, but the 2-thread "
              "numbers compete for cores and are not representative of an idle machine.", ""]
    L += ["| config | quant. parts MB (x FP32, x FP16) | model MB (x FP32, x FP16) | latency 1T | latency 2T | compile s | census |",
          "|---|---|---|---|---|---|---|"]
    fp32_bytes = next(((c["compile"] or {}).get("bytes", {}).get("model_bytes") for c in summary["configs"]
                       if c["name"] == "fp32"), None)
    for c in summary["configs"]:
        comp = c["compile"] or {}
        by = comp.get("bytes") or {}
        qp = by.get("quantized_parts_bytes")
        parts = "-" if not qp else (f"{qp / 1e6:.2f} ({by['quantized_parts_vs_fp32']:.3f}, "
                                    f"{by['quantized_parts_vs_fp16']:.3f})")
        mb = by.get("model_bytes")
        model = "-" if mb is None else (f"{mb / 1e6:.2f} ({mb / fp32_bytes:.3f}, {2 * mb / fp32_bytes:.3f})" if fp32_bytes
                                        else f"{mb / 1e6:.2f}")
        lats = []
        for t in ("1", "2"):
            r = c["latency"].get(t)
            lats.append("-" if not r else f"{_num(r['ratio_to_fp32'])} ({r['median_ms']:.1f} ms)")
        if c["kind"] == "qvla" and comp.get("census"):
            census = f"{comp['census']['on_integer_kernel']}/{comp['census']['selected']}"
        elif comp.get("ort_census"):
            oc = comp["ort_census"]
            census = f"{oc['weights_on_integer_kernel']}/{oc['quantized_weights']} weights"
        else:
            census = "-"
        failed = "" if comp.get("ok", True) else f" (failed, exit {comp.get('rc')})"
        secs = "-" if c["kind"] == "fp32" else _num(comp.get("seconds"), "{:.1f}")
        L.append(f"| {c['name']}{failed} | {parts} | {model} | {lats[0]} | {lats[1]} | {secs} | {census} |")
    L += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for t in summary["targets"]:
        m = t["measured"]
        shown = "-" if m is None else (", ".join(_num(x, "{:.4g}") for x in m) if isinstance(m, list) else _num(m, "{:.4g}"))
        met = {True: "**met**", False: "**missed**", None: "not measured yet"}[t["met"]]
        L.append(f"| {t['target']} | {shown}{' (' + t['detail'] + ')' if t['detail'] else ''} | {met} |")
    bd = summary.get("latency_breakdown")
    if bd:
        L += ["", "## Where a chunk's time goes (ORT profiler, 1 thread)", "",
              f"Command: `{' '.join(bd['command'])}`; {bd['reps']} calls. Kernel time per call; *floor* = the latency "
              "ratio if the integer-path ops (" + ", ".join(bd["integer_path_ops"]) + ") took no time.", "",
              "| config | ms per call | x FP32 | integer-path ms | floor x FP32 | largest ops (ms) |", "|---|---|---|---|---|---|"]
        for n, r in bd["rows"].items():
            top = ", ".join(f"{k} {v / 1e3:.2f}" for k, v in list(r["by_op_us"].items())[:5])
            L.append(f"| {n} | {r['us_per_call'] / 1e3:.2f} | {r['ratio_to_fp32']:.3f} | {r['integer_path_us'] / 1e3:.2f} | "
                     f"{r['floor_ratio_to_fp32']:.3f} | {top} |")
    sc = summary.get("scale")
    if sc:
        L += ["", "## Scale (random weights, no closed loop)", "", f"Command: `{sc['command']}`", "",
              "| parameters | model MB | compile s | peak RSS MB | RSS / model bytes | output rel. error (mean) | census |",
              "|---|---|---|---|---|---|---|",
              f"| {sc['parameters'] / 1e6:.1f}M | {sc['model_bytes'] / 1e6:.0f} | {_num(sc.get('compile_seconds'), '{:.1f}')} | "
              f"{_num(sc.get('peak_rss_bytes') and sc['peak_rss_bytes'] / 1e6, '{:.0f}')} | {_num(sc.get('peak_rss_ratio'))} | "
              f"{_num((sc.get('error') or {}).get('mean_rel'))} | "
              f"{(sc.get('census') or {}).get('on_integer_kernel', '-')}/{(sc.get('census') or {}).get('selected', '-')} |"]
        if sc.get("peak_rss_ratio_by_phase"):
            L += ["", "Peak RSS inside each compile phase, x the model's bytes (a second, instrumented compile; "
                      "bench/scale.py `rss_phases`): " + ", ".join(f"{k} {v}" for k, v in sc["peak_rss_ratio_by_phase"].items())]
        if sc.get("peak_weight_file_ratio") is not None:
            L += ["", f"Between ORT sessions the compiler keeps its weights in temporary files (page cache and disk, "
                      f"not RSS): at most {sc['peak_weight_file_ratio']}x the model's bytes."]
        if sc.get("error"):
            e = sc["error"]
            L += ["", f"Output error vs float on {e['batch']} random inputs: mean |y - y_fp32| / mean |y_fp32| = "
                      f"{e['mean_rel']:.3g}; relative to what the network adds to the start noise: "
                      f"{e['mean_rel_to_signal']:.3g}; max |y - y_fp32| = {e['max_abs']:.3g}."]
    L += ["", "## Commands", ""]
    if summary.get("latency_command"):
        L += [f"Latency (all rows, one process, round-robin): `{' '.join(summary['latency_command'])}` "
              f"(load average when it started: {summary.get('latency_load_average')})", ""]
    for c in summary["configs"]:
        comp = c["compile"] or {}
        L.append(f"- **{c['name']}** ({c['label']}): build `{' '.join(comp['command']) if comp.get('command') else '-'}`")
        for s, v in c["suites"].items():
            L.append(f"  - {s}: `{' '.join(v['command'])}`")
    if summary.get("stale"):
        L += ["", f"Left out as stale (inputs are not the current export/buffer/model; a resumed run redoes them): "
                  f"{', '.join(summary['stale'])}"]
    L += ["", "Plots: success.png, latency.png, atm_ohb.png, logit_std.png (bench/plots.py)."]
    return "\n".join(L) + "\n"


def stage_report(b: Bench) -> None:
    import plots

    for config in b.configs:
        pool_one(b, config)
    summary = summarize(b)
    summary["bench_command"] = b.args.command
    write_json(b.out / "summary.json", summary)
    write_text_atomic(b.out / "RESULTS.md", markdown(summary))
    plots.make_all(summary, b.out)
    log(f"report: {b.out / 'RESULTS.md'}")


# ------------------------------------------------------------------------------------------------


def default_checkpoint() -> str:
    bundled = REPO / "models" / "checkpoints" / "vla.pt"
    return str(bundled if bundled.exists() else REPO / "runs" / "vla" / "policy.pt")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=100, help="episodes per suite (default 100)")
    p.add_argument("--suites", default="all", help="all, or a comma list of spatial,object,goal,long")
    p.add_argument("--configs", default="all", help="all, or a comma list of: " + ",".join(CONFIGS))
    p.add_argument("--checkpoint", default=None, help="VLA checkpoint (default models/checkpoints/vla.pt, "
                                                       "else runs/vla/policy.pt)")
    p.add_argument("--out", default=str(BENCH / "results"))
    p.add_argument("--build", default=str(REPO / "build" / "bench"))
    p.add_argument("--resume", action="store_true", help="skip stages whose result is present and still valid")
    p.add_argument("--stages", default=",".join(STAGES), help="comma list of " + ",".join(STAGES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="ORT threads for calibration rollouts and evaluation")
    p.add_argument("--jobs", type=int, default=1, help="eval stage: configs split over this many processes "
                                                       "(2 on a 2-core machine with --threads 1)")
    p.add_argument("--lane", default="", help=argparse.SUPPRESS)  # a --jobs worker's configs
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: each suite's)")
    p.add_argument("--calib-samples", type=int, default=128)
    p.add_argument("--calib-per-task", type=int, default=5)
    p.add_argument("--latency-reps", type=int, default=40)
    p.add_argument("--latency-threads", type=int, nargs="+", default=[1, 2])
    return p


def parse_args(argv=None) -> argparse.Namespace:
    from qvla_compiler.runtime.envs import SUITES

    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser()
    args = p.parse_args(argv)
    args.command = " ".join(["python", "bench/run.py", *argv])
    args.checkpoint = args.checkpoint or default_checkpoint()
    args.suites = list(SUITES) if args.suites == "all" else args.suites.split(",")
    args.configs = list(CONFIGS) if args.configs == "all" else args.configs.split(",")
    args.stages = args.stages.split(",")
    for values, allowed, what in ((args.suites, SUITES, "suite"), (args.configs, CONFIGS, "config"),
                                  (args.stages, STAGES, "stage")):
        bad = [v for v in values if v not in allowed]
        if bad:
            p.error(f"unknown {what}(s) {', '.join(bad)}; choose from {', '.join(allowed)}")
    if args.episodes < 1 or args.latency_reps < 1 or args.jobs < 1:
        p.error("--episodes, --latency-reps and --jobs must be >= 1")
    if "fp32" not in args.configs:  # every ratio and every reference needs the teacher
        args.configs.insert(0, "fp32")
    if "export" in args.stages and not Path(args.checkpoint).is_file():
        p.error(f"checkpoint not found: {args.checkpoint}")
    return args


def _log_termination(signum, frame):
    log(f"terminated by signal {signum}; rerun the same command with --resume to continue")
    raise SystemExit(128 + signum)


def main(argv=None) -> int:
    import signal

    args = parse_args(argv)
    b = Bench(args)
    if __name__ == "__main__":  # a background run says why it stopped
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
            signal.signal(sig, _log_termination)
    log(args.command)
    for name, fn in (("export", stage_export), ("calib", stage_calib), ("compile", stage_compile),
                     ("latency", stage_latency_all), ("scale", stage_scale), ("eval", stage_eval), ("report", stage_report)):
        if name in args.stages:
            fn(b)
    return 0


if __name__ == "__main__":
    sys.exit(main())
