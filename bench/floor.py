"""The floor beside a latency figure: a graph's latency if every linear its layout quantizes ran at
its shape's best ORT CPU kernel (the --cpu kernel table) and all else at its FP32 cost; the best any
quantizer of this layout can do on this CPU, against what the compiled graph achieves.

    python -m bench.floor FP32.onnx --report R.json [--compiled C.onnx] [--cpu vnni] [--threads 1 2]

writes bench/results/floor_<name>_<cpu>.{json,md}. FP32.onnx may be the export through the compile's
fusions (bench/fuse_latency.py's fp32-fused): the others at their fused cost.

- Profile: FP32.onnx in ORT's profiler at the level qvla's sessions run (ORT_ENABLE_ALL, spinning
  off), `--calls` calls after WARMUP: t = a node's median kernel time (robust to a busy machine's
  preemptions), FP32 = the sum of the nodes' t. The profiler adds a few us to every node's time and
  more between nodes (microsoft/onnxruntime#20238): the sum holds the former (a conservative floor:
  `smallest_node_us` bounds it), not the latter, nor ORT's own ~1 us between nodes. `timed_floor`
  takes FP32 = its fastest call timed without the profiler (bench/timing.py; least disturbed, as the
  medians are): the profiler's bias out, a busy machine's partly in.
- Attribution: a report linear (`node`) owns the profiled node of its name or fused from it
  (`<node>/...`, e.g. `/MatMulAddFusion`) and its bias Add (an Add of a constant, its output's only
  user) where ORT left that a node: the table's ratios are to float32 MatMul+Add. Other nodes are
  "other", by op type (so are the Reshapes ORT puts around an N-D MatMulAddFusion). A linear without
  a profiled node is listed: constant-folded by ORT (input computed from constants: it costs
  nothing) or fused into a node not named after it (which stays "other", at FP32 cost: the floor is
  then higher than it could be). M: the product of its input shape but the last, as profiled.
- r: a linear the layout quantizes (report `quantized`/`weight_only`, bits, block) takes the least
  median ratio of the forms core/kernel_choice.py may choose for it (`candidate_forms`, float included)
  on its nearest cell (`nearest_cell`); one the layout keeps float 1. floor = FP32 - sum t (1 - r);
  its range: each r at its cell's range (the table is measured at 1 thread).
- Achieved: --compiled timed with FP32 by that protocol; achieved / floor = their ratios to FP32's.
"""

from __future__ import annotations

import argparse
import bisect
import functools
import json
import math
import os
import shlex
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from bench.timing import RUNS, cell, cpu_record, measure, others_cores, protocol_text
from qvla_compiler.core.kernel_choice import KernelTable, candidate_forms, cell_timing, load_table, nearest_cell
from qvla_compiler.core.probes import session_options
from qvla_compiler.runtime.latency import SESSION_CONFIG, ort_session

REPO = Path(__file__).resolve().parents[1]
WARMUP, LINEAR_OPS = 3, ("MatMul", "Gemm", "FusedMatMul")  # untimed calls; the op types a linear runs as
SUFFIX, RUN = "_kernel_time", "model_run"  # ORT's profile: a node's event, a call's


def _session(path: Path, threads: int, profile_dir: str | None = None) -> ort.InferenceSession:
    if profile_dir is None:
        return ort_session(path, threads)
    opts = session_options()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    for entry, value in SESSION_CONFIG.items():
        opts.add_session_config_entry(entry, value)
    opts.enable_profiling, opts.profile_file_prefix = True, os.path.join(profile_dir, "floor")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def profile_calls(events: list[dict], warmup: int = 0) -> list[dict]:
    """ORT profile events -> per call (each `model_run` after the first `warmup`) {"run_us", "nodes":
    {node: {"op", "us", "shape"}}}: the kernel times inside that run (summed where a node runs more
    than once) and the node's first input shape."""
    runs = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if (e.get("cat"), e.get("name")) == ("Session", RUN))
    starts, calls = [a for a, _ in runs], [{"run_us": float(b - a), "nodes": {}} for a, b in runs]
    for e in events:
        i = bisect.bisect_right(starts, e.get("ts", -1)) - 1
        if e.get("cat") != "Node" or not e.get("name", "").endswith(SUFFIX) or i < 0 or e["ts"] > runs[i][1]:
            continue
        args = e.get("args", {})
        shapes = [next(iter(s.values())) for s in args.get("input_type_shape", []) if s]
        node = calls[i]["nodes"].setdefault(e["name"][: -len(SUFFIX)], {"op": args.get("op_name", "?"), "us": 0.0,
                                                                         "shape": shapes[0] if shapes else None})
        node["us"] += float(e["dur"])
    return calls[warmup:]


def median_profile(calls: list[dict]) -> dict:
    """{node: {"op", "us": its median over the calls (0 in a call without it), "shape"}}."""
    names = {n: c["nodes"][n] for c in calls for n in c["nodes"]}
    return {n: {**v, "us": float(np.median([c["nodes"].get(n, {"us": 0.0})["us"] for c in calls]))}
            for n, v in names.items()}


def profile(path: Path, feed: dict, threads: int, calls: int) -> list[dict]:
    """`profile_calls` of `calls` calls of `path` in ORT's profiler after WARMUP untimed ones."""
    with tempfile.TemporaryDirectory() as tmp:
        s = _session(path, threads, tmp)
        inputs = {i.name: feed[i.name] for i in s.get_inputs()}
        for _ in range(WARMUP + calls):
            s.run(None, inputs)
        return profile_calls(json.loads(Path(s.end_profiling()).read_text()), WARMUP)


def graph_facts(path: Path, linear_nodes: set) -> tuple[dict, dict]:
    """From the FP32 graph: {linear: its bias Add's node name}, {linear: why ORT runs no node of it}
    for those not in the graph and those whose input is computed from constants alone (folded)."""
    g = onnx.load(str(path), load_external_data=False).graph
    const, users = {i.name for i in g.initializer}, defaultdict(list)
    for n in g.node:  # topological order: a node of constant inputs only gives constants
        for x in n.input:
            users[x].append(n)
        if n.op_type == "Constant" or (n.input and all(x in const or not x for x in n.input)):
            const.update(n.output)
    bias, why = {}, dict.fromkeys(linear_nodes - {n.name for n in g.node}, "not a node of this graph")
    for n in (n for n in g.node if n.name in linear_nodes):
        if n.input[0] in const:
            why[n.name] = "constant-folded by ORT"
        nxt = users[n.output[0]]
        if len(nxt) == 1 and nxt[0].op_type == "Add" and any(x in const for x in nxt[0].input if x != n.output[0]):
            bias[n.name] = nxt[0].name
    return bias, why


def attribute(nodes: dict, layers: list[dict], bias: dict, why: dict) -> tuple[dict, dict, dict]:
    """({linear: {"us", "m", "nodes", "by_op"}}, {op type: FP32 us of the other nodes}, {linear: why
    it has no node in the profile}). A node several linears own is split between them by K x N."""
    own = defaultdict(list)  # the names a linear's nodes may have: its own, its bias Add's
    for l in layers:
        for name in filter(None, (l["node"], bias.get(l["node"]))):
            own[name].append(l)
    mine, others = {}, defaultdict(float)
    for name, v in nodes.items():
        owners = [l for p in [name] + [name[:i] for i, c in enumerate(name) if c == "/"] for l in own.get(p, ())]
        if not owners:
            others[v["op"]] += v["us"]
        for l in owners:
            entry = mine.setdefault(l["node"], {"us": 0.0, "m": None, "nodes": [], "by_op": defaultdict(float)})
            share = v["us"] * l["in_features"] * l["out_features"] / sum(o["in_features"] * o["out_features"]
                                                                          for o in owners)
            entry["us"] += share
            entry["by_op"][v["op"]] += share
            entry["nodes"].append(name)
            if v["op"] in LINEAR_OPS and v["shape"] and v["shape"][-1] == l["in_features"]:
                entry["m"] = math.prod(v["shape"][:-1])
    missing = {l["node"]: why.get(l["node"], "fused into a node not named after it") for l in layers
               if l["node"] not in mine}
    return mine, dict(others), missing


def best_ratio(layer: dict, m: int | None, table: KernelTable) -> dict:
    """The best kernel for one linear of the report: {"form", "ratio", "range", "cell"}."""
    if not (layer["quantized"] or layer["weight_only"]):
        return {"form": "float (layout)", "ratio": 1.0, "range": [1.0, 1.0], "cell": None}
    w, a = (int(x) for x in layer["bits"].lower().removeprefix("w").split("a"))  # "w4a8", "w4a16"
    a = None if a >= 16 else a
    c = nearest_cell(table, m, layer["in_features"], layer["out_features"], w) if m else None
    if c is None:
        return {"form": "unknown (no cell or rows)", "ratio": 1.0, "range": [1.0, 1.0], "cell": None}
    timed = [(t, form) for form, key in candidate_forms(w, a, bool(layer.get("weight_block"))) if (t := cell_timing(c, key))]
    (r, lo, hi), form = min(timed)
    return {"form": form, "ratio": r, "range": [lo, hi], "cell": f"{c['M']}x{c['K']}x{c['N']}"}


def floor_of(fp32_us: float, terms: list[tuple[float, float, float, float]]) -> dict:
    """terms: (FP32 us, ratio, lowest, highest) per linear; floor = FP32 - sum t x (1 - r), i.e. the
    others + sum t x r; its range with each r at its lowest / highest."""
    lo, floor, hi = (fp32_us - sum(t * (1 - x[i]) for t, *x in terms) for i in (1, 0, 2))
    return {"fp32_us": round(fp32_us, 1), "floor_us": round(floor, 1), "floor_ratio": round(floor / fp32_us, 4),
            "floor_lo": round(lo / fp32_us, 4), "floor_hi": round(hi / fp32_us, 4)}


def by_op(pairs) -> dict:
    """{op: us} summed from (op, us) pairs, largest first."""
    out = defaultdict(float)
    for op, us in pairs:
        out[op] += us
    return {k: round(v, 1) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def analyse(fp32: Path, layers: list[dict], table: KernelTable, feed: dict, threads: int, calls: int) -> dict:
    """t, M and attribution from the nodes' medians over the profiled calls; the floor with FP32 = the
    sum of those medians (`kernels_us`)."""
    per_call = profile(fp32, feed, threads, calls)
    nodes, (bias, why) = median_profile(per_call), graph_facts(fp32, {l["node"] for l in layers})
    mine, others, missing = attribute(nodes, layers, bias, why)
    linears = []
    for l in layers:
        got = mine.get(l["node"], {"us": 0.0, "m": None, "nodes": []})
        linears.append({"node": l["node"], "name": l["name"], "bits": l["bits"] if l["quantized"] or l["weight_only"]
                        else None, "M": got["m"], "K": l["in_features"], "N": l["out_features"],
                        "fp32_us": round(got["us"], 1), "profiled_as": got["nodes"], **best_ratio(l, got["m"], table)})
    kernels = sum(v["us"] for v in nodes.values())
    return {**floor_of(kernels, [(x["fp32_us"], x["ratio"], *x["range"]) for x in linears]), "calls": calls,
            "kernels_us": round(kernels, 1), "nodes_profiled": len(nodes),
            "smallest_node_us": min(v["us"] for v in nodes.values()),
            "linear_us": round(sum(x["fp32_us"] for x in linears), 1), "others_us": round(sum(others.values()), 1),
            "profiled_call_us": round(float(np.median([c["run_us"] for c in per_call])), 1),
            "others_by_op_us": by_op(others.items()), "not_profiled": missing, "linears": linears,
            "bias_in_other_nodes": sorted(k for k, b in bias.items() if b not in nodes and k in mine  # not in its own
                                          and not any(n.startswith(k + "/") for n in mine[k]["nodes"])),
            "linear_by_op_us": by_op(p for x in mine.values() for p in x["by_op"].items())}


def _md(res: dict) -> str:
    t1 = next(iter(res["threads"].values()))
    lines = [f"# The floor of {res['name']} on the `{res['cpu_table']}` kernel table (bench/floor.py)", "",
             f"Command: `{res['command']}`; CPU {res['cpu']['model']}, class {res['cpu']['class']}, flags "
             f"{' '.join(res['cpu']['flags'])}; onnxruntime {res['onnxruntime']}; load average at start "
             f"{res['load_average'][0]:.2f} on {os.cpu_count()} cores. FP32: `{res['fp32']}`; compiled: "
             f"`{res['compiled']}` (layout {res['layout']}, compiled for `--cpu {res['compiled_cpu']}`).", "",
             "floor ratio = 1 - sum over linears of t_i x (1 - r_i) / FP32: t_i a linear's kernel time (MatMul/Gemm, "
             f"bias Add) in ORT's profiler (each node's median of {t1['calls']} calls after {WARMUP}), FP32 the sum of "
             "all nodes' times, r_i the least median ratio its layout bits allow on its shape's nearest kernel-table "
             "cell (1 if the layout keeps it float; range: r_i at the cell's range; measured at 1 thread). Beside it: "
             "FP32 = its fastest call timed without the profiler. floor ms = floor ratio x FP32's timed median; "
             "achieved / floor = achieved ratio / floor ratio (bench/floor.py's docstring).", "",
             "| threads | FP32 ms (timed) | profile ms: linears + others = kernels; a call | floor ratio (range) "
             "| vs fastest FP32 | floor ms | achieved ratio [interval] | achieved ms | achieved / floor (/ vs fastest) "
             "|", "|---" * 9 + "|"]
    for t, r in res["threads"].items():
        a, f, tf = r.get("achieved") or {}, r["fp32_timed"], r["timed_floor"]["floor_ratio"]
        ms = [r[k] / 1e3 for k in ("linear_us", "others_us", "kernels_us", "profiled_call_us")]
        lines.append(f"| {t} | {f['median_ms']:.2f} (fastest {r['fp32_fastest_ms']:.2f}) | {ms[0]:.2f} + {ms[1]:.2f} = "
                     f"{ms[2]:.2f}; {ms[3]:.2f} | {r['floor_ratio']:.3f} ({r['floor_lo']:.3f}-{r['floor_hi']:.3f}) | "
                     f"{tf:.3f} | {r['floor_ms']:.2f} | {cell(a)} | {a.get('median_ms', '-')} | "
                     + (f"{r['achieved_over_floor']:.3f} ({a['ratio'] / tf:.3f}) |" if a else "- |"))
    threads = res["threads"].items()
    cols = {f"FP32 {t}T": {**{f"linears: {k}": v for k, v in r["linear_by_op_us"].items()}, **r["others_by_op_us"]}
            for t, r in threads}
    cols |= {f"compiled {t}T": r["compiled_by_op_us"] for t, r in threads if "compiled_by_op_us" in r}
    ops = sorted({o for c in cols.values() for o in c}, key=lambda o: (-next(iter(cols.values())).get(o, -1.0), o))
    lines += ["", "Kernel time per call by op type, us (ORT profiler, the nodes' medians; FP32's linears apart, the "
              "compiled graph's nodes by op type):", "", f"| op | {' | '.join(cols)} |", "|---" * (len(cols) + 1)
              + "|", *(f"| {o} | {' | '.join(str(c.get(o, '-')) for c in cols.values())} |" for o in ops)]
    forms, why = Counter(x["form"] for x in t1["linears"]), Counter(t1["not_profiled"].values())
    form_ms = by_op((x["form"], x["fp32_us"] / 1e3) for x in t1["linears"])
    lines += ["", "Linears (at the first thread count), by the form of their floor: "
              + "; ".join(f"{f} {n} ({form_ms[f]:.2f} ms FP32)" for f, n in forms.items())
              + f". Without a node in the profile: {len(t1['not_profiled'])}"
              + "".join(f"; {k}: {n}" for k, n in why.items()) + f". Bias Adds ORT fused into another node (left "
              f"other): {len(t1['bias_in_other_nodes'])}. Each linear's M, K, N, cell, form, ratio: the JSON."]
    if res.get("protocol"):
        lines += ["", protocol_text(res["protocol"], res["others_cores"], res["busy_warning"])]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("fp32", type=Path)
    p.add_argument("--report", type=Path, required=True, help="the compile report (--report) of the layout")
    p.add_argument("--compiled", type=Path, help="the compiled graph, timed against FP32 (achieved)")
    p.add_argument("--cpu", default="vnni", help="the kernel table's class (core/kernel_choice.py)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--feeds", type=Path, default=REPO / "models/checkpoints/calib.npz", help="sample 0: the feed")
    p.add_argument("--calls", type=int, default=15, help="profiled calls after warm-up")
    p.add_argument("--runs", type=int, default=RUNS)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--name", help="default: the report's file stem")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = p.parse_args(argv)
    report, table = json.loads(args.report.read_text()), load_table(args.cpu)
    if table.isa == "generic":
        p.error(f"--cpu {args.cpu}: {table.note}: no kernel table, no floor")
    feed, name = {k: v[:1] for k, v in np.load(args.feeds).items()}, args.name or args.report.stem
    res = {"name": name, "command": "python -m bench.floor " + shlex.join(sys.argv[1:] if argv is None else argv),
           "cpu": cpu_record(), "onnxruntime": ort.__version__, "load_average": list(os.getloadavg()),
           "cpu_table": args.cpu, "table_source": table.source, "fp32": str(args.fp32), "report": str(args.report),
           "compiled": str(args.compiled) if args.compiled else None, "layout": report["config"].get("layout"),
           "compiled_cpu": report["config"].get("cpu"), "threads": {}}
    for t in args.threads:
        res["threads"][t] = r = analyse(args.fp32, report["layers"], table, feed, t, args.calls)
        if args.compiled:
            nodes = median_profile(profile(args.compiled, feed, t, args.calls))
            r["compiled_by_op_us"] = by_op((v["op"], v["us"]) for v in nodes.values())
    def make(t):  # FP32 is timed with or without --compiled: the floor is FP32's time less the savings
        sessions = {"fp32": _session(args.fp32, t)} | ({name: _session(args.compiled, t)} if args.compiled else {})
        return {k: functools.partial(s.run, None, {i.name: feed[i.name] for i in s.get_inputs()})
                for k, s in sessions.items()}
    timed = measure(make, "fp32", args.threads, args.runs, args.rounds, log=lambda m: print(m, file=sys.stderr))
    res |= {"protocol": timed["protocol"], "busy_warning": timed["busy_warning"], "rounds_ms": timed["runs"],
            "others_cores": others_cores(timed["runs"])}
    for t, r in res["threads"].items():
        r["fp32_timed"] = f = timed["rows"][t]["fp32"]
        r["fp32_fastest_ms"] = fast = min(min(run["rounds_ms"]["fp32"]) for run in timed["runs"][t])
        r["timed_floor"] = floor_of(fast * 1e3, [(x["fp32_us"], x["ratio"], *x["range"]) for x in r["linears"]])
        r["floor_ms"] = round(r["floor_ratio"] * f["median_ms"], 3)
        if args.compiled:
            a = r["achieved"] = timed["rows"][t][name]
            r["achieved_over_floor"] = round(a["ratio"] / r["floor_ratio"], 4)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"floor_{name}_{args.cpu}.json").write_text(json.dumps(res, indent=1) + "\n")
    print(md := _md(res), end="")
    (args.out / f"floor_{name}_{args.cpu}.md").write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
