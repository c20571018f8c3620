"""`python -m bench.scale --sweep` (issue 34): compile time and peak memory against the graph's node count.

Default W4A8 compiles (`qvla-compile M --calib C -o OUT --report R`, a subprocess each) of (a) a
small action-head model, 6 linears (in/out projections, two MLP blocks with RMSNorm and erf-GELU,
an Euler step), whose velocity passes through a float remainder of N elementwise nodes (Mul, Add,
Tanh, Mul, Add, Relu repeating; `float_remainder_model`), for each N in --sizes, and (b) the
bundled policy exported at each of --steps denoise steps (`qvla-export -o X.onnx --steps N
--legacy`). Each row: the graph's node count, wall and CPU seconds (user + system of the compile
process and its threads, from os.wait4) and peak resident size, the exact command and the load
average around it; the CPU model and the core count are recorded once. Written to --sweep-out
(JSON) and beside it as Markdown, with the fitted slope of CPU time against nodes (log-log, and
seconds per 1,000 nodes) and t(20,000) / t(2,000). `--taskset K` pins each compile to core K (one
core; `taskset` from util-linux); `--compile-cmd` replaces `qvla-compile` (another checkout, for a
before/after).
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from bench.resume import REPO
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.cpu import cpu_model

CALIB_SAMPLES = 16  # samples in each float-remainder model's calibration buffer
SEED = 0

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
    return len(onnx.load(str(path), load_external_data=False).graph.node)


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
        cases.append(("float remainder", n, model, buffer, f"python -m bench.scale --sweep (float_remainder_model({n}))"))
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
    payload = {"stage": "scale_sweep", "command": "python -m bench.scale " + " ".join(args.argv),
               "cpu": cpu_model(), "cores": os.cpu_count(), "taskset": args.taskset,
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
