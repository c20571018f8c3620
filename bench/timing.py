"""The latency protocol of every latency row (bench/real_latency.py, bench/fuse_latency.py,
bench/openvino_peer.py and the benchmark's latency stage), made to survive a busy machine.

- A round calls every model once, in an order rotated by one a round (runtime/latency.py
  `paired_rounds`): the model's and the reference's calls of one round are moments apart, so
  their ratio, the *per-round ratio*, cancels most of whatever else the machine was doing.
- A run is one fresh set of sessions (`make_calls(threads)`): `rounds` rounds after `warmup`
  untimed ones. Its ratio per model is the median of its per-round ratios to the reference.
- At least `RUNS` runs per thread count, the thread counts taken in turn run by run; runs of
  several processes (invocations) pool by `append_runs`: a row's range then spans the machine's
  changes between them, which one process's runs do not see.
- A row: `ratio` = the median of the run ratios; `ratio_range` = their min and max;
  `ratio_ci95` = a percentile bootstrap 95% interval of the median of all runs' per-round ratios
  pooled (`BOOTSTRAP` resamples, seed 0: the same from the stored rounds); `interval` = the hull of
  the two, the one tables print (`cell`). ms likewise (`median_ms`, `ms_range`).
- A difference between two rows is stated only where their intervals do not overlap (`differs`).
- Beside the rows: the CPU (`cpu_record`: model, class as ORT's MLAS dispatches kernels, flags),
  the threads, the cores other processes took in each run and a warning when they took the
  measurement's (runtime/latency.py `other_load`, `busy_warning`), and the command (the caller's).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

import numpy as np

from bench.kernel_table import ISA_FLAGS
from qvla_compiler.core.cpu import cpu_flags, cpu_model
from qvla_compiler.core.kernel_choice import host_class
from qvla_compiler.runtime.latency import busy_warning, cpu_int8_features, load_snapshot, other_load, paired_rounds

RUNS = 3
BOOTSTRAP = 2000
LEVEL = 0.95


def cpu_record() -> dict:
    """This CPU as latency results record it: runtime/latency.py's int8 features (what
    `describe_cpu` reads), its model name, its class (core/kernel_choice.py host_class: vnni,
    avx512, avx2, amx, ...) and its instruction-set flags."""
    flags = cpu_flags()
    return {**cpu_int8_features(), "model": cpu_model(), "class": host_class(),
            "flags": [f for f in ISA_FLAGS if f in flags]}


def _reference_of(reference: str | dict, name: str) -> str | None:
    return reference.get(name) if isinstance(reference, dict) else reference


def round_ratios(times: dict[str, list[float]], reference: str | dict) -> dict[str, np.ndarray]:
    """Per-round ratio of each model's time to its reference's in the same round. ``reference``: one
    name for every model, or {model: reference name or None}; a model without one is left out."""
    out = {}
    for name, t in times.items():
        ref = _reference_of(reference, name)
        if ref is not None and ref in times:
            out[name] = np.asarray(t, float) / np.asarray(times[ref], float)
    return out


def bootstrap_median_ci(values, resamples: int = BOOTSTRAP, level: float = LEVEL, seed: int = 0) -> list[float]:
    """Percentile bootstrap interval of the median of ``values``."""
    values = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    medians = np.median(values[rng.integers(0, len(values), (resamples, len(values)))], axis=1)
    return [float(np.quantile(medians, (1 - level) / 2)), float(np.quantile(medians, (1 + level) / 2))]


def _r(x: float, digits: int = 4) -> float:
    return round(float(x), digits)


def summarize_runs(runs: list[dict[str, list[float]]], reference: str | dict) -> dict[str, dict]:
    """{model: row} from the per-round seconds of each run (`paired_rounds`' output, one dict a run)."""
    rows = {}
    ratios = [round_ratios(times, reference) for times in runs]
    for name in runs[0]:
        ms = [np.asarray(times[name], float) * 1e3 for times in runs]
        run_ms = [float(np.median(m)) for m in ms]
        pooled_ms = np.concatenate(ms)
        row = {"median_ms": _r(np.median(run_ms), 3), "ms_range": [_r(min(run_ms), 3), _r(max(run_ms), 3)],
               "p10_ms": _r(np.percentile(pooled_ms, 10), 3), "p90_ms": _r(np.percentile(pooled_ms, 90), 3),
               "runs": len(runs), "rounds": len(ms[0]), "vs": None}
        if name in ratios[0]:
            run_ratio = [float(np.median(r[name])) for r in ratios]
            ci = bootstrap_median_ci(np.concatenate([r[name] for r in ratios]))
            rng = [min(run_ratio), max(run_ratio)]
            row.update(vs=_reference_of(reference, name), ratio=_r(np.median(run_ratio)),
                       ratio_range=[_r(x) for x in rng], ratio_ci95=[_r(x) for x in ci],
                       interval=[_r(min(rng[0], ci[0])), _r(max(rng[1], ci[1]))], run_ratios=[_r(x) for x in run_ratio])
        rows[name] = row
    return rows


def differs(a: dict, b: dict) -> bool:
    """Whether two rows' ratios may be stated as different: their intervals do not overlap."""
    (a_lo, a_hi), (b_lo, b_hi) = a["interval"], b["interval"]
    return a_hi < b_lo or b_hi < a_lo


def cell(row: dict | None, digits: int = 3) -> str:
    """'0.677 [0.653, 0.701]': the ratio and its interval ('-' for no row; a row of an older
    protocol, without an interval, prints its ratio alone)."""
    if not row or row.get("ratio") is None:
        return "-"
    if "interval" not in row:
        return f"{row['ratio']:.{digits}f}"
    lo, hi = row["interval"]
    return f"{row['ratio']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def measure(make_calls: Callable[[int], dict], reference: str | dict, threads, runs: int = RUNS, rounds: int = 40,
            warmup: int = 3, feed=None, order: str = "rotate", log: Callable[[str], None] | None = None,
            clock: Callable[[], float] = time.perf_counter) -> dict:
    """The protocol: for each of ``runs`` runs and each thread count, fresh callables from
    ``make_calls(threads)`` timed by `paired_rounds`; then the rows of `summarize_runs`.

    {"rows": {threads: {model: row}}, "runs": {threads: [{"load": other_load, "rounds_ms": {model: [ms]}}]},
     "busy_warning": str or None, "protocol": the settings}; threads as ints."""
    if runs < 1 or rounds < 1:
        raise ValueError("runs and rounds must be >= 1")
    threads = list(threads)
    record: dict[int, list[dict]] = {t: [] for t in threads}
    for i in range(runs):
        for t in threads:
            calls = make_calls(t)
            if log:
                log(f"run {i + 1}/{runs} at {t} thread(s): {len(calls)} models x {rounds} rounds")
            before = load_snapshot()
            times = paired_rounds(calls, rounds, feed=feed, warmup=warmup, order=order, clock=clock)
            load = other_load(before, load_snapshot(), t)
            del calls
            gc.collect()  # the run's sessions go before the next run's are made
            record[t].append({"load": {k: (_r(v, 3) if isinstance(v, float) else v) for k, v in load.items()},
                              "rounds_ms": {n: [_r(x * 1e3, 4) for x in v] for n, v in times.items()}})
    protocol = {"runs": runs, "processes": 1, "rounds": rounds, "warmup": warmup, "order": order,
                "run": "a fresh set of sessions", "ratio": "median over runs of each run's median per-round ratio to the reference",
                "interval": f"hull of the range over runs and the bootstrap {LEVEL:.0%} interval "
                            f"({BOOTSTRAP} resamples, seed 0) of the median of the pooled per-round ratios",
                "date": time.strftime("%Y-%m-%d %H:%M")}
    return _settle(record, reference, protocol)


def _settle(record: dict, reference: str | dict, protocol: dict) -> dict:
    """`measure`'s result from the recorded runs ({threads: [{"load", "rounds_ms"}]})."""
    rows = {t: summarize_runs([{n: [x / 1e3 for x in v] for n, v in r["rounds_ms"].items()} for r in runs], reference)
            for t, runs in record.items()}
    worst = {t: max((r["load"] for r in runs), key=lambda x: -1 if x["others"] is None else x["others"])
             for t, runs in record.items()}
    runs = {len(r) for r in record.values()}
    return {"rows": rows, "runs": record, "busy_warning": busy_warning(worst), "protocol": {**protocol, "runs": min(runs)}}


def append_runs(previous: dict, new: dict, reference: str | dict) -> dict:
    """`measure`'s result over the runs of both ``previous`` (an earlier process's result, as read
    back from its JSON) and ``new``: the same models, thread counts, rounds, warm-up and order."""
    old = {int(t): runs for t, runs in previous["runs"].items()}
    same = ("rounds", "warmup", "order")
    if set(old) != set(new["runs"]) or any(previous["protocol"][k] != new["protocol"][k] for k in same) or any(
            set(old[t][0]["rounds_ms"]) != set(new["runs"][t][0]["rounds_ms"]) for t in old):
        raise ValueError("append_runs: the earlier result timed other models, thread counts or rounds")
    protocol = {**new["protocol"], "processes": previous["protocol"].get("processes", 1) + new["protocol"].get("processes", 1),
                "date": f"{previous['protocol']['date']} .. {new['protocol']['date']}"}
    return _settle({t: old[t] + new["runs"][t] for t in old}, reference, protocol)


def others_cores(runs: dict) -> list[float]:
    """The cores other processes took in each run of `measure`'s "runs" ({threads: [run]})."""
    return [r["load"]["others"] for by_threads in runs.values() for r in by_threads if r["load"]["others"] is not None]


def protocol_text(protocol: dict, others: list[float] = (), warning: str | None = None) -> str:
    """One paragraph for a results file: `measure`'s protocol, the cores other processes took in
    its runs (`others_cores`) and its busy warning."""
    p = protocol
    processes = f" in {p['processes']} processes" if p.get("processes", 1) > 1 else ""
    text = (f"Protocol (bench/timing.py): {p['runs']} runs (each {p['run']}){processes} x {p['rounds']} rounds after "
            f"{p['warmup']} warm-up rounds; a round calls every model once, "
            + ("in an order rotated by one a round. " if p["order"] == "rotate" else "always in the same order. ")
            + f"Ratio = {p['ratio']}; [lo, hi] = {p['interval']}. A difference is stated only where two intervals "
            "do not overlap.")
    if others:
        text += f" Other processes used {min(others):.2f}-{max(others):.2f} cores during the runs."
    if warning:
        text += f" {warning[0].upper()}{warning[1:]}."
    return text
