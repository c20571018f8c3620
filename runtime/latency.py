"""Latency of policies measured apart from the closed loop: interleaved timing on recorded feeds.

In the closed loop a chunk's time includes whatever else shares the cores (rendering, physics, a
float reference run in turn), so it is not a latency figure. Here every model gets its own
ONNX Runtime session, they are called in turn on the same feed (round-robin, so a slow phase of
the machine hits every model alike), ORT's thread spinning off (sessions called in turn would
otherwise take each other's cores: bench/thread_spinning.py), after warm-up calls; each model's
median (p10, p90) over `rounds` calls and its ratio to the first model are reported, with the
CPU's int8 features (VNNI / AMX-INT8 decide how fast ORT's int8 GEMMs are).
"""

from __future__ import annotations

import functools
import platform
import time
from pathlib import Path

import numpy as np

from qvla_compiler.core.cpu import INT8_FLAGS, cpu_flags

SESSION_CONFIG = {"session.intra_op.allow_spinning": "0"}


def cpu_int8_features() -> dict:
    """Which int8 dot-product instructions this CPU has (x86 flags from /proc/cpuinfo)."""
    flags = cpu_flags()
    return {"machine": platform.machine(), **{f: f in flags for f in INT8_FLAGS}}


def describe_cpu(features: dict) -> str:
    have = [f for f in INT8_FLAGS if features.get(f)]
    return f"{features['machine']}, int8 dot product: {', '.join(have) if have else 'none (no VNNI / AMX-INT8)'}"


def ort_session(path: Path, threads: int):
    """A CPU session for timing in turn with others (spinning off, one inter-op thread)."""
    import onnxruntime as ort

    from qvla_compiler.core.probes import session_options

    opts = session_options()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    for entry, value in SESSION_CONFIG.items():
        opts.add_session_config_entry(entry, value)
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def time_in_turn(calls: dict, rounds: int, warmup: int = 3) -> dict[str, list[float]]:
    """Seconds per call of each callable, called round-robin after `warmup` rounds."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    times: dict[str, list[float]] = {n: [] for n in calls}
    for _ in range(rounds):
        for n, call in calls.items():
            start = time.perf_counter()
            call()
            times[n].append(time.perf_counter() - start)
    return times


def summarize(times: list[float]) -> dict:
    return {"median_ms": round(float(np.median(times)) * 1e3, 3), "p10_ms": round(float(np.percentile(times, 10)) * 1e3, 3),
            "p90_ms": round(float(np.percentile(times, 90)) * 1e3, 3)}


def model_runner(path: Path, threads: int, runtime: str = "onnxruntime"):
    """feed -> the model's first output, for `path` in an ORT session as `ort_session` makes it or
    (`runtime` "openvino", the optional extra) OpenVINO's CPU plugin at its default inference
    precision (runtime/policy.py OpenVinoSession: latency hint, one stream); each call takes the
    model's own inputs of the feed."""
    if runtime == "onnxruntime":
        session = ort_session(path, threads)
        names = [i.name for i in session.get_inputs()]
        return lambda feed: session.run(None, {n: feed[n] for n in names})[0]
    if runtime != "openvino":
        raise ValueError(f"runtime must be onnxruntime or openvino, got {runtime!r}")
    from qvla_compiler.runtime.policy import OpenVinoSession

    compiled = OpenVinoSession(Path(path), threads, precision="auto")
    first = compiled.session.output(0)
    return lambda feed: compiled.request.infer({n: feed[n] for n in compiled.inputs})[first]


def interleaved_latency(models: dict[str, Path | tuple[Path, str]], feed: dict[str, np.ndarray], threads: int = 1,
                        rounds: int = 50, warmup: int = 3) -> dict[str, dict]:
    """{name: {median_ms, p10_ms, p90_ms, ratio}}, ratio to the first model's median. A model is a
    path (ONNX Runtime) or (path, runtime) as `model_runner` takes it."""
    calls = {}
    for name, model in models.items():
        path, runtime = (model, "onnxruntime") if isinstance(model, (str, Path)) else model
        calls[name] = functools.partial(model_runner(path, threads, runtime), feed)
    times = time_in_turn(calls, rounds, warmup)
    first = float(np.median(times[next(iter(times))]))
    return {n: {**summarize(t), "ratio": round(float(np.median(t)) / first, 3)} for n, t in times.items()}
