"""Latency of policies measured apart from the closed loop: interleaved timing on recorded feeds.

In the closed loop a chunk's time includes whatever else shares the cores (rendering, physics, a
float reference run in turn), so it is not a latency figure. Here every model gets its own
ONNX Runtime session, they are called in turn on the same feed (each round calls every model once,
in an order rotated by one a round, so a slow phase of the machine hits every model alike:
`paired_rounds`), ORT's thread spinning off (sessions called in turn would
otherwise take each other's cores: bench/thread_spinning.py), after warm-up calls; each model's
median (p10, p90) over `rounds` calls and its ratio to the first model are reported, with the
CPU's int8 features (VNNI / AMX-INT8 decide how fast ORT's int8 GEMMs are). The benchmarks repeat
this over fresh sessions and report intervals (bench/timing.py).

Whether the machine was free meanwhile (`load_snapshot` before and after, `busy_warning`): the CPU
time other processes took during the measurement, the machine's busy time (/proc/stat, Linux) less
this process's (os.times), as cores used on average; where /proc/stat is absent, the 1-minute load
average (os.getloadavg) less the measuring threads. It is busy when those and the `threads`
measuring need more cores than os.cpu_count() has. The load average alone would not do after the
closed loop: it still holds the minute of rollouts this process ran before the measurement.
"""

from __future__ import annotations

import functools
import os
import platform
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from qvla_compiler.core.cpu import INT8_FLAGS, cpu_flags
from qvla_compiler.core.probes import session_options
from qvla_compiler.runtime.policy import OpenVinoSession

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
    opts = session_options()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    for entry, value in SESSION_CONFIG.items():
        opts.add_session_config_entry(entry, value)
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def paired_rounds(calls: dict, rounds: int, feed=None, warmup: int = 3, order: str = "rotate",
                  clock=time.perf_counter) -> dict[str, list[float]]:
    """Seconds per call of each callable, round by round: each round calls every one once (with
    ``feed`` when given), after ``warmup`` untimed rounds; entry i of each list is round i, so two
    models' times of one round are a pair. ``order`` "rotate" starts round i at the (i mod n)-th
    callable (over n rounds each takes every position once: no model always runs after the same
    one), "fixed" calls them in the dict's order every round."""
    if order not in ("rotate", "fixed"):
        raise ValueError(f"order must be rotate or fixed, got {order!r}")
    names = list(calls)
    run = (lambda n: calls[n]()) if feed is None else (lambda n: calls[n](feed))
    for _ in range(warmup):
        for n in names:
            run(n)
    times: dict[str, list[float]] = {n: [] for n in names}
    for i in range(rounds):
        shift = i % len(names) if order == "rotate" and names else 0
        for n in names[shift:] + names[:shift]:
            start = clock()
            run(n)
            times[n].append(clock() - start)
    return times


def time_in_turn(calls: dict, rounds: int, warmup: int = 3) -> dict[str, list[float]]:
    """Seconds per call of each callable, called in turn (rotating order) after `warmup` rounds."""
    return paired_rounds(calls, rounds, warmup=warmup)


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


# Margin of other CPU use tolerated beyond the free cores (system daemons, the terminal): in cores.
BUSY_MARGIN = 0.25


def _machine_busy_seconds() -> float | None:
    """CPU seconds all cores spent busy since boot (/proc/stat's first line: everything but idle and
    iowait; steal counts, it is time another machine took), or None where there is no /proc/stat."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)
    guests = sum(ticks[8:10])  # guest time is counted in user time already
    return (sum(ticks) - idle - guests) / os.sysconf("SC_CLK_TCK")


def load_snapshot() -> dict:
    """What `busy_warning` compares: wall time, this process's CPU time, the machine's busy time."""
    own = os.times()
    return {"wall": time.perf_counter(), "own": own.user + own.system, "busy": _machine_busy_seconds()}


def other_load(before: dict, after: dict, threads: int) -> dict:
    """{"others": cores other processes used on average between two `load_snapshot`s (or, without
    /proc/stat, the 1-minute load average less ``threads``), "load1": the 1-minute load average,
    "cpus": os.cpu_count()}."""
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    wall = after["wall"] - before["wall"]
    if before["busy"] is not None and after["busy"] is not None and wall > 0:
        others = ((after["busy"] - before["busy"]) - (after["own"] - before["own"])) / wall
    else:
        others = None if load1 is None else load1 - threads
    return {"others": None if others is None else max(0.0, others), "load1": load1, "cpus": os.cpu_count() or 1}


def busy_warning(loads: dict[int, dict]) -> str | None:
    """One line when, at some thread count, other processes took cores the measurement needed
    (``loads``: {threads: `other_load`}); None when the machine was free enough."""
    busy = {t: x for t, x in loads.items()
            if x["others"] is not None and t + x["others"] > x["cpus"] + BUSY_MARGIN}
    if not busy:
        return None
    t, x = max(busy.items(), key=lambda item: item[0] + item[1]["others"])  # the most oversubscribed
    load = f", load average {x['load1']:.2f}" if x["load1"] is not None else ""
    return (f"warning: the machine was busy while this was measured: other processes used {x['others']:.1f} of "
            f"its {x['cpus']} cores beside the {t} measuring thread(s){load}; the times and ratios are not "
            "reliable, rerun on an idle machine")
