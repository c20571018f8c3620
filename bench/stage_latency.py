"""Stage latency: every model's chunk latency by bench/timing.py's protocol (latency.json: runs of
fresh sessions, rounds in rotating order, ratios to FP32 with their intervals), and where a chunk's
time goes by ORT's profiler (latency_breakdown.json).

The recorded commands are `python -m bench.run ...`; results recorded as `python bench/run.py ...`
(the single-run protocol before bench/timing.py) keep their rows for the tables, but their keys are
not the current ones, so a resumed run re-times them (and re-profiles the breakdown)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

from bench.configs import CONFIGS
from bench.context import Bench
from bench.resume import log, run_once, sha256, stage_key
from bench.timing import RUNS, cpu_record, measure

# Round-robin over many sessions: a spinning pool would take the cores from the session timed next
# (bench/thread_spinning.py).
from qvla_compiler.runtime.latency import SESSION_CONFIG as LATENCY_SESSION_CONFIG  # enters the resume key
from qvla_compiler.runtime.latency import ort_session

INTEGER_PATH_OPS = ("MatMulIntegerToFloat", "QuantizeLinear", "MatMulNBits", "QLinearMatMul", "DynamicQuantizeLinear",
                    "MatMulInteger", "DequantizeLinear", "Clip")
# how the rows were timed: enters the resume key, so a result timed by another protocol is re-timed
PROTOCOL = {"protocol": f"bench/timing.py: {RUNS} runs of fresh sessions, rotating order"}


def latency_command(models, reps: int, threads) -> list[str]:
    return ["python", "-m", "bench.run", "--stages", "latency", "--configs", ",".join(models), "--latency-reps", str(reps),
            "--latency-threads", *map(str, threads)]


def breakdown_command(models) -> list[str]:
    return ["python", "-m", "bench.run", "--stages", "latency", "--configs", ",".join(models)]


def _feed(b: Bench) -> dict:
    with np.load(b.calib_path) as data:
        return {k: data[k][:1] for k in data.files}


def _base(c, configs) -> str | None:
    """The FP32 export with the config's denoising steps, if it is timed too."""
    base = CONFIGS["fp32"] if c.steps is None else next((x for x in configs if x.kind == "fp32" and x.steps == c.steps), None)
    return base.name if base is not None and base in configs else None


def _sessions(models: dict, threads: int, feed_all: dict) -> dict:
    calls = {}
    for name, p in models.items():
        session = ort_session(p, threads)
        inputs = {i.name: feed_all[i.name] for i in session.get_inputs()}
        calls[name] = lambda s=session, f=inputs: s.run(None, f)
    return calls


def _rows(configs, timed: dict) -> list[dict]:
    """latency.json's rows: one per config and thread count (the fields bench/summary.py reads, and
    the protocol's range and intervals)."""
    rows = []
    for t, by_name in timed["rows"].items():
        for c in configs:
            r = by_name[c.name]
            rows.append({"config": c.name, "threads": t, "calls": r["rounds"], "runs": r["runs"],
                         "median_ms": r["median_ms"], "ms_range": r["ms_range"], "p10_ms": r["p10_ms"],
                         "p90_ms": r["p90_ms"], "vs": r["vs"], "ratio_to_fp32": r.get("ratio"),
                         **{k: r[k] for k in ("ratio_range", "ratio_ci95", "interval", "run_ratios") if k in r}})
    return rows


def latency(b: Bench) -> None:
    """Every built model's chunk latency, all sessions in this process, by bench/timing.py's protocol."""
    configs = [c for c in b.configs if b.built(c)]
    models = {c.name: b.model_path(c) for c in configs}
    reps, threads = b.args.latency_reps, b.args.latency_threads
    command = latency_command(models, reps, threads)
    inputs = {name: sha256(p) for name, p in models.items()} | {"feed": sha256(b.calib_path)}
    key = stage_key(command, inputs | LATENCY_SESSION_CONFIG | PROTOCOL)  # a result timed otherwise is not resumed

    def make() -> dict:
        load_before = list(os.getloadavg())  # before timing: afterwards it counts this stage's own threads
        feed_all = _feed(b)
        timed = measure(lambda t: _sessions(models, t, feed_all), {c.name: _base(c, configs) for c in configs}, threads,
                        RUNS, reps, log=lambda m: log(f"latency: {m}"))
        if timed["busy_warning"]:
            log(f"latency: {timed['busy_warning']}")
        return {"stage": "latency", "key": key, "command": command, "inputs_sha256": inputs,
                "onnxruntime": ort.__version__, "cpu_count": os.cpu_count(), "cpu": cpu_record(),
                "load_average": load_before, "protocol": timed["protocol"], "busy_warning": timed["busy_warning"],
                "rows": _rows(configs, timed), "rounds_ms": {str(t): r for t, r in timed["runs"].items()},
                "revision": b.revision,
                "note": "ratio_to_fp32 is against the FP32 export with the same denoising steps (the median of the runs' "
                        "median per-round ratios; interval: bench/timing.py); feed = sample 0 of the calibration buffer "
                        "(batch 1); ORT thread spinning off"}

    run_once(b, b.out / "latency.json", key, make,
             message=f"latency: {len(models)} models x threads {threads}, {RUNS} runs x {reps} rounds each")


def profile_ops(path: Path, feed: dict, reps: int) -> dict:
    """Per-call time by op type of one model in ORT's own profiler (1 thread)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.enable_profiling = True
    opts.profile_file_prefix = str(path.parent / f".profile-{path.stem}")
    s = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = {i.name: feed[i.name] for i in s.get_inputs()}
    for _ in range(3):
        s.run(None, feed)
    profile = Path(s.end_profiling())
    del s  # one session of the model alive at a time (real-size graphs)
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


def breakdown(b: Bench, names=("fp32", "qv-w4a8", "qv-w8a8", "ort-static-w8a8"), reps: int = 20) -> None:
    """Where a chunk's time goes (ORT profiler, 1 thread): the floor a quantized model cannot go below.

    floor = (time outside the integer-path ops of the quantized model) / FP32 time: the latency
    ratio it would have if its integer kernels (and their activation quantization) took no time.
    """
    configs = [CONFIGS[n] for n in names if n in CONFIGS and CONFIGS[n] in b.configs and b.built(CONFIGS[n])]
    if not configs or configs[0].name != "fp32":
        return
    models = {c.name: b.model_path(c) for c in configs}
    command = breakdown_command(models)
    inputs = {n: sha256(p) for n, p in models.items()} | {"feed": sha256(b.calib_path)}
    key = stage_key(command + ["breakdown", str(reps)], inputs)

    def make() -> dict:
        feed = _feed(b)
        rows = {n: profile_ops(p, feed, reps) for n, p in models.items()}
        fp32_us = rows["fp32"]["us_per_call"]
        for r in rows.values():
            integer = sum(v for k, v in r["by_op_us"].items() if k in INTEGER_PATH_OPS)
            r["integer_path_us"] = round(integer, 1)
            r["ratio_to_fp32"] = round(r["us_per_call"] / fp32_us, 4)
            r["floor_ratio_to_fp32"] = round((r["us_per_call"] - integer) / fp32_us, 4)
        return {"stage": "latency_breakdown", "key": key, "command": command, "inputs_sha256": inputs,
                "reps": reps, "rows": rows, "integer_path_ops": list(INTEGER_PATH_OPS), "revision": b.revision,
                "note": "sums of ORT profiler kernel times per call (1 thread); floor = the ratio if the "
                        "integer-path ops were free"}

    run_once(b, b.out / "latency_breakdown.json", key, make,
             message=f"latency breakdown (ORT profiler, 1 thread, {reps} calls): {', '.join(models)}")


def run(b: Bench) -> None:
    latency(b)
    breakdown(b)
