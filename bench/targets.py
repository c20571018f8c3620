"""The issue's performance targets, each with its measured number, from summary.json's rows.

targets()       the tabletop benchmark's (latency, bytes, compile time, success, action error, scale)
mt10_targets()  issue 19's on Meta-World MT10
"""

from __future__ import annotations

import numpy as np

from bench.configs import CONFIGS, Config


def _find(summary: dict, name: str) -> dict | None:
    return next((c for c in summary["configs"] if c["name"] == name), None)


def _lat_ratio(c: dict | None, threads: str) -> float | None:
    r = (c or {}).get("latency", {}).get(threads)
    return r["ratio_to_fp32"] if r else None


def _avg(c: dict | None) -> float | None:
    return c["pooled"]["average_success_rate"] if c and c.get("pooled") else None


def _err(c: dict | None, key: str = "mean") -> float | None:
    return c["pooled"].get("per_step_error", {}).get(key) if c and c.get("pooled") else None


def _arg(config: Config, flag: str) -> str | None:
    """The value a benchmark config gives `flag` (None: the compiler's default)."""
    args = list(config.args)
    return args[args.index(flag) + 1] if flag in args else None


def _success_of(summary: dict, chosen) -> dict[str, float]:
    """Average success of the measured rows whose Config satisfies `chosen`."""
    rows = {n: _avg(_find(summary, n)) for n, c in CONFIGS.items() if chosen(c)}
    return {n: a for n, a in rows.items() if a is not None}


def _target(name: str, measured, limit, ok, detail: str = "") -> dict:
    """One target row; `met` is None while anything it measures is missing."""
    return {"target": name, "measured": measured, "limit": limit,
            "met": None if measured is None or any(m is None for m in np.atleast_1d(measured)) else bool(ok),
            "detail": detail}


def _success_drop(summary: dict, cfg: str, pp: float) -> dict:
    """Target: `cfg`'s average success at most `pp` percentage points below FP32's (with the paired
    McNemar p of its episodes against FP32's, when paired)."""
    a, fp = _avg(_find(summary, cfg)), _avg(_find(summary, "fp32"))
    d = None if a is None or fp is None else round(100 * (a - fp), 2)
    p = ((_find(summary, cfg) or {}).get("paired") or {}).get("mcnemar_p")
    return _target(f"{cfg} average success >= FP32 - {pp:g} pp", d, -pp, d is not None and d >= -pp,
                   "measured = difference in percentage points" + ("" if p is None else f"; paired McNemar p = {p:.3g}"))


def targets(summary: dict) -> list[dict]:
    """The issue's performance targets, each with the measured number (None = not measured yet)."""
    f = lambda n: _find(summary, n)  # noqa: E731
    rows = []

    def add(*row, **kw):
        rows.append(_target(*row, **kw))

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
    rows += [_success_drop(summary, "qv-w4a8", 1.0), _success_drop(summary, "qv-w4a4", 3.0)]
    w4a4 = _success_of(summary, lambda c: c.kind == "qvla" and _arg(c, "--bits") == "w4a4")
    best = max(w4a4, key=w4a4.get) if w4a4 else None
    d = None if best is None or fp is None else round(100 * (w4a4[best] - fp), 2)
    add("best qvla W4A4 row average success >= FP32 - 3 pp", d, -3.0, d is not None and d >= -3.0,
        f"measured = difference in percentage points, row {best}" if best else "")
    every = _success_of(summary, lambda c: c.kind == "qvla" and _arg(c, "--layout") == "all"
                        and "--no-atm" not in c.args and "--no-ohb" not in c.args)
    best = max(every, key=every.get) if every else None
    d = None if best is None or fp is None else round(100 * (every[best] - fp), 2)
    add("best qvla `all` row (DiT attention quantized, ATM+OHB) average success >= FP32 - 2 pp", d, -2.0,
        d is not None and d >= -2.0, f"measured = difference in percentage points, row {best}" if best else "")
    for bits, ours, others in ((4, "qv-w4a8", ("duquant-w4a8-all", "ort-int4")),
                               (8, "qv-w8a8", ("sq-w8a8-llm", "sq-w8a8", "ort-static-w8a8"))):
        mine = _err(f(ours))
        theirs = {o: _err(f(o)) for o in others}
        vals = [mine, *theirs.values()]
        add(f"W{bits}: {ours} per-step action error (mean) below every baseline ({', '.join(others)})",
            vals, None, None not in vals and all(mine < v for v in theirs.values()),
            "measured = [ours, " + ", ".join(others) + "]")
    fused, plain = _err(f("qv-w4a8")), _err(f("qv-w4a8-no-fuse"))
    d = None if fused is None or plain is None else round(abs(fused - plain), 6)
    add("the fusions leave W4A8's per-step action error within 1e-4 of the unfused build (mean)", d, 1e-4,
        d is not None and d <= 1e-4, "measured = |error(qv-w4a8) - error(qv-w4a8-no-fuse)|, closed loop: "
        "each build's own trajectories (on identical feeds: bench/fuse_latency.py --feeds)")
    sc = summary.get("scale")
    ratio = sc.get("peak_rss_ratio") if sc else None
    add("scale: compile peak RSS <= 3x the model's bytes", ratio, 3.0, ratio is not None and ratio <= 3.0)
    return rows


def mt10_targets(summary: dict) -> list[dict]:
    """Issue 19's targets on MT10: the float policy's level, and W4A8 / W8A8 against it."""
    fp = _avg(_find(summary, "fp32"))
    tasks = [t["success_rate"] for v in ((_find(summary, "fp32") or {}).get("suites") or {}).values()
             for t in (v.get("tasks") or {}).values()]
    worst = min(tasks) if tasks else None
    return [_target("FP32 average success over the MT10 tasks >= 80%", fp, 0.8, fp is not None and fp >= 0.8),
            _target("FP32: no MT10 task below 40%", worst, 0.4, worst is not None and worst >= 0.4,
                    "measured = the worst task"),
            _success_drop(summary, "qv-w4a8", 1.0), _success_drop(summary, "qv-w8a8", 0.5)]
