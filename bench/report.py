"""RESULTS.md and README's benchmark table, from summary.json (bench/summary.py).

markdown()       RESULTS.md: closed loop, per task, deployment, targets, ATM/OHB drift, latency
                 breakdown, scale, commands (SECTIONS, one function each)
readme_table()   README's table (tests/test_bench.py keeps the README equal to it)
"""

from __future__ import annotations

import os

import numpy as np

from qvla_compiler.runtime.latency import describe_cpu


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _num(x, fmt="{:.3g}") -> str:
    return "-" if x is None else fmt.format(x)


def _cell(s: dict | None) -> str:
    if not s:
        return "pending"
    return f"{s['successes']}/{s['episodes']} ({_pct(s['success_rate'])}) [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"


def _header(summary: dict) -> list[str]:
    title = {"mt10": "# qvla benchmark results: Meta-World MT10"}.get(summary.get("benchmark"), "# qvla benchmark results")
    L = [title, "",
         f"Re-create every file here: `python -m bench.run --resume` (a row whose inputs changed is redone). Last "
         f"written by `{summary.get('bench_command', 'python -m bench.run --resume')}` (code revision "
         f"{summary['revision']}), which may have redone only some rows. Every number below comes from the command listed for its row "
         "under *Commands* (success and action error: that row's `qvla-eval` commands; bytes, compile time and "
         "census: its compile command; latency: the latency command).", ""]
    if summary.get("export"):
        e = summary["export"]
        L += [f"Model: `{e['checkpoint']}` (training step {e.get('checkpoint_step')}, sha256 {e['checkpoint_sha256'][:12]}), "
              f"exported by `{' '.join(e['command'])}`.", ""]
    if summary.get("calib"):
        c = summary["calib"]
        L += [f"Calibration buffer (shared by every config): `{' '.join(c['command'])}` ({c['seconds']:.0f} s).", ""]
    return L


def _closed_loop(summary: dict) -> list[str]:
    suites = summary["suites"]
    L = ["## Closed loop", "",
         "Success: successes/episodes (%) [95% Wilson interval]; same seeds and noise for every row. "
         "Per-step action error: |a - a_FP32| of each executed step averaged over the 4 action dims, FP32 run on the "
         "same feeds (for the 8/16-step FP32 rows: vs the 4-step FP32). Paired vs FP32: over the episodes both "
         "ran (same suite and seed), b = FP32 succeeded and this row failed, c = the reverse, and the exact "
         "McNemar p-value (runtime/stats.py); p >= 0.05 means the two success rates are not told apart. "
         "Paired vs qv-w4a8: the same against the default build (b = qv-w4a8 succeeded and this row failed).", "",
         "| config | " + " | ".join(suites) + " | avg % | err mean | err p95 | paired vs FP32: b / c, p "
         "| paired vs qv-w4a8: b / c, p |",
         "|---" * (len(suites) + 6) + "|"]
    for c in summary["configs"]:
        p = c.get("pooled") or {}
        err = p.get("per_step_error", {})
        L.append(f"| {c['name']} | " + " | ".join(_cell(c["suites"].get(s)) for s in suites) +
                 f" | {_pct(p.get('average_success_rate'))} | {_num(err.get('mean'))} | {_num(err.get('p95'))} | "
                 f"{_paired_cell(c.get('paired'))} | {_paired_cell(c.get('paired_default'), against=False)} |")
    return L


def _task_names(summary: dict, suite: str) -> dict | None:
    """{task id: its entry (instruction, ...)} from the first config whose result lists the suite's tasks."""
    return next((v["tasks"] for c in summary["configs"] if (v := c["suites"].get(suite)) and v.get("tasks")), None)


def _per_task(summary: dict) -> list[str]:
    """Success per task for the suites whose results carry their tasks (MT10's ten)."""
    L = []
    for s in summary["suites"]:
        names = _task_names(summary, s)
        if not names or len(names) < 2:
            continue
        ids = sorted(names, key=int)
        L += ["", f"### {s}: success per task", "",
              "Tasks: " + "; ".join(f"{t} = {names[t]['instruction']}" for t in ids) + ".", "",
              "| config | " + " | ".join(ids) + " | worst |", "|---" * (len(ids) + 2) + "|"]
        for c in summary["configs"]:
            tasks = (c["suites"].get(s) or {}).get("tasks")
            if not tasks:
                continue
            cells = [f"{tasks[t]['successes']}/{tasks[t]['episodes']}" for t in ids]
            L.append(f"| {c['name']} | " + " | ".join(cells) + f" | {_pct(min(tasks[t]['success_rate'] for t in ids))} |")
    return L


def _paired_cell(paired: dict | None, against: bool = True) -> str:
    """b / c (episodes only the reference / only the model solved), McNemar's p, and (against) whom."""
    if not paired:
        return "-"
    cell = f"{paired['reference_only']} / {paired['model_only']}, p = {paired['mcnemar_p']:.3g}"
    return f"{cell} ({paired['reference']})" if against else cell


def _deployment_row(c: dict, fp32_bytes) -> str:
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
    return f"| {c['name']}{failed} | {parts} | {model} | {lats[0]} | {lats[1]} | {secs} | {census} |"


def _deployment(summary: dict) -> list[str]:
    L = ["", "## Deployment (ONNX Runtime CPU)", "",
         "Quantized parts: the weights of the linears quantized (report-marked for qvla rows; for ORT's baselines the "
         "MatMuls their tools quantized), FP32 = 4KN (+4N bias), quantized = integer weights (INT4 = 0.5 byte) + scales "
         "+ zero points (+ float bias). Model = all initializers as stored (x FP16 = against the FP32 model's "
         "bytes / 2). Latency: median chunk latency over the interleaved calls (ORT thread spinning off: the sessions are timed in turn) as a ratio to FP32 with the same steps (ms in brackets). Census: selected linears on an "
         "integer kernel / selected (qvla report; per unrolled node), or for ORT baselines quantized weights on an "
         "integer kernel / quantized weights, from ORT's optimized graph.", "",
         ]
    if summary.get("latency_cpu"):
        L += [f"Latency measured on: {describe_cpu(summary['latency_cpu'])} (the int8 dot product decides the "
              "integer kernels' speed; ratios compare only within this run).", ""]
    load = summary.get("latency_load_average")
    if load and load[0] > 0.5 * (os.cpu_count() or 1):
        L += [f"**Caveat:** the latency stage ran with a 1-minute load average of {load[0]:.2f} on {os.cpu_count()} cores "
              "(other jobs running); the timings are interleaved so the ratios share the load, but the 2-thread "
              "numbers compete for cores and are not representative of an idle machine.", ""]
    L += ["| config | quant. parts MB (x FP32, x FP16) | model MB (x FP32, x FP16) | latency 1T | latency 2T | compile s | census |",
          "|---|---|---|---|---|---|---|"]
    fp32_bytes = next(((c["compile"] or {}).get("bytes", {}).get("model_bytes") for c in summary["configs"]
                       if c["name"] == "fp32"), None)
    return L + [_deployment_row(c, fp32_bytes) for c in summary["configs"]]


README_TABLE_HEADER = ("| config | spatial | object | goal | long | avg % | action err mean / p95 | quant. weights x FP32 "
                       "| model x FP32 | latency x FP32 (1T / 2T) | census |")


def _mt10_readme_table(summary: dict) -> list[str]:
    """README's MT10 table: successes per task (50 variations each), the average with its Wilson
    interval, the per-step error and the paired comparison with FP32, chunk latency."""
    (suite,) = summary["suites"]
    names = _task_names(summary, suite) or {}
    ids = sorted(names, key=int)
    L = ["Tasks: " + "; ".join(f"{t} = {names[t]['instruction']}" for t in ids) + ".", "",
         "| config | " + " | ".join(ids) + " | avg % [95% CI] | action err mean / p95 | paired vs FP32: b / c, p "
         "| latency x FP32 (1T / 2T) |", "|---" * (len(ids) + 5) + "|"]
    for c in summary["configs"]:
        v = c["suites"].get(suite) or {}
        tasks = v.get("tasks") or {}
        err = (c.get("pooled") or {}).get("per_step_error") or {}
        lat = " / ".join("-" if not (c.get("latency") or {}).get(t) else f"{c['latency'][t]['ratio_to_fp32']:.2f}"
                         for t in ("1", "2"))
        avg = "-" if not v else f"{100 * v['success_rate']:.1f} [{100 * v['ci95'][0]:.1f}, {100 * v['ci95'][1]:.1f}]"
        L.append(f"| {c['name']} | " + " | ".join(f"{tasks[t]['successes']}/{tasks[t]['episodes']}" if t in tasks
                                                  else "-" for t in ids)
                 + f" | {avg} | " + ("-" if err.get("mean") is None else f"{err['mean']:.4f} / {err['p95']:.3f}")
                 + f" | {_paired_cell(c.get('paired'), against=False)} | {lat} |")
    return L


def readme_table(summary: dict) -> list[str]:
    """README's benchmark table, from summary.json (tests/test_bench.py keeps the README equal to it)."""
    if summary.get("benchmark") == "mt10":
        return _mt10_readme_table(summary)
    L = [README_TABLE_HEADER, "|---" * 11 + "|"]
    fp32_bytes = next(((c["compile"] or {}).get("bytes", {}).get("model_bytes") for c in summary["configs"]
                       if c["name"] == "fp32"), None)
    for c in summary["configs"]:
        suites = [f"{v['successes']}/{v['episodes']}" if v else "-" for v in (c["suites"].get(s) for s in summary["suites"])]
        p = c.get("pooled") or {}
        err = p.get("per_step_error") or {}
        comp = c["compile"] or {}
        by = comp.get("bytes") or {}
        parts = "-" if not by.get("quantized_parts_bytes") else f"{by['quantized_parts_vs_fp32']:.3f}"
        model = "-" if c["kind"] == "fp32" or not by.get("model_bytes") or not fp32_bytes else \
            f"{by['model_bytes'] / fp32_bytes:.3f}"
        lat = " / ".join("-" if not c["latency"].get(t) else f"{c['latency'][t]['ratio_to_fp32']:.2f}" for t in ("1", "2"))
        census = _deployment_row(c, fp32_bytes).rsplit("|", 2)[1].strip()
        avg = p.get("average_success_rate")
        L.append(f"| {c['name']} | " + " | ".join(suites) + f" | {'-' if avg is None else f'{100 * avg:.1f}'} | "
                 + ("-" if err.get("mean") is None else f"{err['mean']:.4f} / {err['p95']:.3f}")
                 + f" | {parts} | {model} | {lat} | {census} |")
    return L


def _targets(summary: dict) -> list[str]:
    L = ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for t in summary["targets"]:
        m = t["measured"]
        shown = "-" if m is None else (", ".join(_num(x, "{:.4g}") for x in m) if isinstance(m, list) else _num(m, "{:.4g}"))
        met = {True: "**met**", False: "**missed**", None: "not measured yet"}[t["met"]]
        L.append(f"| {t['target']} | {shown}{' (' + t['detail'] + ')' if t['detail'] else ''} | {met} |")
    return L


def _breakdown(summary: dict) -> list[str]:
    bd = summary.get("latency_breakdown")
    if not bd:
        return []
    L = ["", "## Where a chunk's time goes (ORT profiler, 1 thread)", "",
         f"Command: `{' '.join(bd['command'])}`; {bd['reps']} calls. Kernel time per call; *floor* = the latency "
         "ratio if the integer-path ops (" + ", ".join(bd["integer_path_ops"]) + ") took no time.", "",
         "| config | ms per call | x FP32 | integer-path ms | floor x FP32 | largest ops (ms) |", "|---|---|---|---|---|---|"]
    for n, r in bd["rows"].items():
        top = ", ".join(f"{k} {v / 1e3:.2f}" for k, v in list(r["by_op_us"].items())[:5])
        L.append(f"| {n} | {r['us_per_call'] / 1e3:.2f} | {r['ratio_to_fp32']:.3f} | {r['integer_path_us'] / 1e3:.2f} | "
                 f"{r['floor_ratio_to_fp32']:.3f} | {top} |")
    return L


def _scale(summary: dict) -> list[str]:
    sc = summary.get("scale")
    if not sc:
        return []
    L = ["", "## Scale (random weights, no closed loop)", "", f"Command: `{sc['command']}`", "",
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
    return L


def _commands(summary: dict) -> list[str]:
    L = ["", "## Commands", ""]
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
    return L + ["", "Plots: success.png, latency.png, atm_ohb.png, logit_std.png (bench/plots.py)."]


def attention_drift(compile_entry: dict) -> dict | None:
    """From a compile result's ATM statistics: the student's attention-logit std relative to the
    teacher's, per head (s/t - 1), before and after ATM, and how many alphas / betas left the
    neutral band."""
    ls = (compile_entry or {}).get("logit_std") or {}
    if not ls:
        return None
    t = np.concatenate([v["teacher"] for v in ls.values()])
    before = np.concatenate([v["student"] for v in ls.values()]) / t - 1
    after = np.concatenate([v.get("student_atm", v["student"]) for v in ls.values()]) / t - 1
    alphas = [a for v in (compile_entry.get("atm") or {}).values() for a in v]
    betas = list((compile_entry.get("ohb") or {}).values())
    return {"mean_before": float(before.mean()), "abs_before": float(np.abs(before).mean()),
            "max_before": float(np.abs(before).max()), "mean_after": float(after.mean()),
            "abs_after": float(np.abs(after).mean()), "alphas_moved": sum(a != 1.0 for a in alphas), "alphas": len(alphas),
            "betas_moved": sum(b != 1.0 for b in betas), "betas": len(betas)}


def _attention(summary: dict) -> list[str]:
    rows = [(c, attention_drift(c.get("compile"))) for c in summary["configs"] if c["kind"] == "qvla"]
    rows = [(c, d) for c, d in rows if d is not None]
    if not rows:
        return []
    L = ["", "## ATM/OHB: how far the action head's attention drifts", "",
         "Per head, the student's attention-logit std over the teacher's, minus 1 (negative: flatter attention), on "
         "the calibration buffer, before and after ATM folds its alphas (compile report `logit_std`); alphas/betas "
         "moved = outside the neutral band (`--atm-neutral`, `--ohb-neutral`).", "",
         "| config | drift mean | mean abs | max abs | after ATM: mean | mean abs | alphas moved | betas moved |",
         "|---|---|---|---|---|---|---|---|"]
    for c, d in rows:
        L.append(f"| {c['name']} | {d['mean_before']:+.3f} | {d['abs_before']:.3f} | {d['max_before']:.3f} | "
                 f"{d['mean_after']:+.3f} | {d['abs_after']:.3f} | {d['alphas_moved']}/{d['alphas']} | "
                 f"{d['betas_moved']}/{d['betas']} |")
    return L


SECTIONS = (_header, _closed_loop, _per_task, _deployment, _targets, _attention, _breakdown, _scale, _commands)


def markdown(summary: dict) -> str:
    return "\n".join(line for section in SECTIONS for line in section(summary)) + "\n"
