"""OpenVINO as a deployment target and a peer (issue 16 item 4): the bundled policy's FP32 export,
NNCF's int8 PTQ of it and qvla's outputs, each in ONNX Runtime and in OpenVINO's CPU plugin.

    python -m bench.openvino_peer [--prepare] [--build build] [--feeds build/heldout_feeds.npz]
                                  [--threads 1 2] [--runs 3] [--rounds 40] [--samples N] [--out bench/results/openvino_peer]

from the repository root.

Why: a user on an Intel CPU may pick OpenVINO instead of ORT, and OpenVINO's own quantizer (NNCF)
instead of qvla; qvla's outputs should be the fastest thing there at no worse action error.

Models (bench/handoff.py's files and commands; `--prepare` runs the missing ones, from the repo root):
- fp32: `qvla-export -o build/vla.onnx`;
- nncf-int8: `python -m bench.nncf_baseline build/vla.onnx --calib models/checkpoints/calib.npz -o ...`
  (quant_pre_process, then nncf.quantize with model_type TRANSFORMER on every sample of the buffer
  qvla calibrates on: each sample i is the feed {input: array[i:i+1]}, bench/baselines.py BufferReader);
- nncf-int8-io-float: the same with `--io-float` (NNCF's ignored_scope = the linears of role
  `other`, which qvla's layout keeps float);
- qvla-w4a8 and qvla-w8a8 (`--target ort-cpu`, the default: its fusions on), qvla-w4a8-qdq and
  qvla-w8a8-qdq (`--target qdq`).
Runtimes: ORT's CPU provider (spinning off: runtime/latency.py ort_session); OpenVINO's CPU plugin
(runtime/policy.py: LATENCY hint, 1 stream, no pinning) at its default INFERENCE_PRECISION_HINT (the
hint it picked is recorded: bf16 where the CPU has bf16 instructions, e.g. AMX, else f32) and with f32.
Latency: at each --threads, every (model, runtime) session called in turn on the first held-out feed
by bench/timing.py's protocol (--runs runs of fresh sessions, --rounds rounds each in rotating order):
median ms and the ratio to ORT FP32 with its interval; the fastest runtime/precision per model, and
qvla faster than a peer only where the intervals do not overlap. Error: each session at the first thread count on all
held-out feeds vs ORT FP32 (bench/open_loop.py `errors`: per-step |a - a_FP32| mean and p95, relative).
Also file bytes, quantized weights (bench/baselines.py), the weights ORT runs on an integer kernel,
what OpenVINO's compiled graph runs for its linears (bench/handoff.py), the CPU's int8 features.
Writes OUT.json and OUT.md, every number beside the command that made it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

import numpy as np
import onnxruntime

from bench.baselines import ort_kernel_census, weight_accounting
from bench.handoff import CALIB, REPO, configs, make_missing, openvino_census, sh
from bench.memory import file_bytes
from bench.open_loop import FEEDS_COMMAND, errors
from qvla_compiler.core.atomic import write_json_atomic
from bench import timing
from bench.timing import RUNS, cell, cpu_record, differs, others_cores, protocol_text
from qvla_compiler.runtime.latency import describe_cpu, model_runner
from qvla_compiler.runtime.policy import OnnxPolicy, import_openvino

RUNTIMES = {"ort": "ONNX Runtime", "ov": "OpenVINO, default precision", "ov-f32": "OpenVINO, f32"}
QVLA = {"qvla-w4a8": "w4a8-ort-cpu", "qvla-w8a8": "w8a8-ort-cpu", "qvla-w4a8-qdq": "w4a8", "qvla-w8a8-qdq": "w8a8"}  # name -> handoff config
PEERS = ("fp32", "nncf-int8", "nncf-int8-io-float")
DEFAULT_FEEDS = "build/heldout_feeds.npz"  # made by open_loop.FEEDS_COMMAND


def models(build: str) -> dict[str, dict]:
    """name -> {path, command}, the commands run from the repo root."""
    cfgs = configs(build)
    out = {"fp32": cfgs["fp32"]}
    for name, flags in (("nncf-int8", []), ("nncf-int8-io-float", ["--io-float"])):
        path = f"{build}/vla.{name}.onnx"
        out[name] = {"path": path, "command": ["python", "-m", "bench.nncf_baseline", cfgs["fp32"]["path"], "--calib",
                                               CALIB, "-o", path, *flags]}
    return {**out, **{name: cfgs[c] for name, c in QVLA.items()}}


def prepare(cfgs: dict, feeds: str, run_missing: bool) -> list[dict]:
    if feeds != DEFAULT_FEEDS and not Path(feeds).exists():
        sys.exit(f"bench/openvino_peer.py: {feeds} is missing")
    steps = [(c["path"], c["command"]) for c in cfgs.values()]
    steps.insert(1, (feeds, shlex.split(FEEDS_COMMAND)))  # after the export it records from
    # the commands' `python`, `qvla-compile`, `qvla-calib`: this interpreter's (its venv has nncf)
    os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    return make_missing(steps, run_missing, "bench/openvino_peer.py")


def session(path: str, runtime: str, threads: int):
    """(call(feed) -> actions, runtime info) for one model in one runtime."""
    if runtime == "ort":
        # the bundled policy's first output is its actions
        return model_runner(Path(path), threads), {"name": "onnxruntime", "version": onnxruntime.__version__}
    policy = OnnxPolicy(path, threads=threads, runtime="openvino", ov_precision="auto" if runtime == "ov" else "f32")
    info = policy.runtime_info()
    info["linear_nodes"] = openvino_census(policy.session)["linear_nodes_by_kind"]
    return policy.run, info


def _sessions(cfgs: dict, threads: int, info: dict) -> dict:
    """{model/runtime: call(feed)} for every model in every runtime; one that fails to load is left
    out, its error in `info`."""
    calls = {}
    for name, c in cfgs.items():
        for rt in RUNTIMES:
            key = f"{name}/{rt}"
            try:
                calls[key], info[key] = session(c["path"], rt, threads)
            except Exception as exc:  # a runtime that cannot load a form is a result, not a crash
                info[key] = {"error": f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:300]}"}
    return calls


def measure(cfgs: dict, feeds: dict, threads: list[int], rounds: int, runs: int = RUNS) -> tuple[dict, dict, dict, dict]:
    """latency[threads][model/runtime] (bench/timing.py's rows, x_ort_fp32 = the ratio), error[model/runtime],
    info[model/runtime] (sessions that fail to load: info error), and the protocol's record."""
    n = len(feeds["noise"])
    samples = [{k: v[i:i + 1] for k, v in feeds.items()} for i in range(n)]
    info: dict = {}
    print(f"[openvino_peer] action error on {n} held-out feeds at {threads[0]} thread(s)", flush=True)
    calls = _sessions(cfgs, threads[0], info)
    out = {k: np.concatenate([c(s) for s in samples]) for k, c in calls.items()}
    error = {k: errors(a, out["fp32/ort"]) for k, a in out.items()}
    del calls
    timed = timing.measure(lambda t: _sessions(cfgs, t, info), "fp32/ort", threads, runs, rounds, feed=samples[0],
                           log=lambda m: print(f"[openvino_peer] {m}", flush=True))
    latency = {t: {k: {**row, "x_ort_fp32": row["ratio"]} for k, row in rows.items()} for t, rows in timed["rows"].items()}
    record = {"protocol": timed["protocol"], "busy_warning": timed["busy_warning"],
              "rounds_ms": {str(t): r for t, r in timed["runs"].items()}}
    return latency, error, info, record


def fastest(latency: dict, names) -> dict:
    """Per thread count and model: the runtime whose median is lowest, with its ms and ratio."""
    out = {}
    for t, rows in latency.items():
        out[t] = {}
        for name in names:
            mine = {k.split("/")[1]: v for k, v in rows.items() if k.split("/")[0] == name}
            if mine:
                rt = min(mine, key=lambda r: mine[r]["median_ms"])
                out[t][name] = {"runtime": rt, **{k: v for k, v in mine[rt].items() if k in ("median_ms", "x_ort_fp32", "interval")}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--build", default="build")
    p.add_argument("--feeds", default=DEFAULT_FEEDS, help=f"held-out feeds (the default made by `{FEEDS_COMMAND}`)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=int, default=40, help="rounds a run (default 40)")
    p.add_argument("--runs", type=int, default=RUNS, help=f"runs of fresh sessions per thread count (default {RUNS})")
    p.add_argument("--samples", type=int, default=None, help="only the first N held-out feeds (default: all)")
    p.add_argument("--prepare", action="store_true", help="make the missing models and feeds first")
    p.add_argument("--out", default="bench/results/openvino_peer")
    p.add_argument("--render-only", action="store_true", help="rewrite OUT.md from OUT.json, measuring nothing")
    args = p.parse_args(argv)
    os.chdir(REPO)
    out = Path(args.out)
    if args.render_only:
        out.with_suffix(".md").write_text(render(json.loads(out.with_suffix(".json").read_text())))
        return 0
    ov = import_openvino()
    import nncf  # optional: nncf (the openvino extra), for its version

    command = sh(["python", "-m", "bench.openvino_peer", *(argv if argv is not None else sys.argv[1:])])
    cfgs = models(args.build)
    load_before = os.getloadavg()
    artifacts = prepare(cfgs, args.feeds, args.prepare)
    with np.load(args.feeds) as data:
        feeds = {k: data[k][:args.samples] for k in data.files}
    latency, error, info, record = measure(cfgs, feeds, args.threads, args.rounds, args.runs)
    rows = {}
    for name, c in cfgs.items():
        census = ort_kernel_census(c["path"]) if name != "fp32" else None
        rows[name] = {"path": c["path"], "command": sh(c["command"]), "file_bytes": file_bytes(Path(c["path"])),
                      "quantized_weights": weight_accounting(c["path"])["quantized_weights"],
                      "ort_weights_on_integer_kernel": census and census["weights_on_integer_kernel"]}
    result = {"command": command, "cpu": cpu_record(), **record,
              "openvino_device": {"name": ov.Core().get_property("CPU", "FULL_DEVICE_NAME"),
                                  "default_inference_precision_hint":
                                      str(ov.Core().get_property("CPU", "INFERENCE_PRECISION_HINT").get_type_name())},
              "versions": {"onnxruntime": onnxruntime.__version__, "openvino": ov.get_version(), "nncf": nncf.__version__},
              "load_average_before": load_before, "load_average_after": os.getloadavg(), "runs": args.runs, "rounds": args.rounds,
              "threads": args.threads, "feeds": {"path": args.feeds, "samples": len(feeds["noise"]),
                                                 "command": FEEDS_COMMAND},
              "artifacts": artifacts, "models": rows, "runtimes": RUNTIMES, "session_info": info,
              "latency": {str(t): v for t, v in latency.items()}, "error_vs_ort_fp32": error,
              "fastest": {str(t): v for t, v in fastest(latency, cfgs).items()}}
    write_json_atomic(out.with_suffix(".json"), result)
    out.with_suffix(".md").write_text(render(result))
    print(f"[openvino_peer] wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


def _x(row: dict) -> str:
    """x ORT FP32 with its interval (bench/timing.py), or alone (a result of the single-run protocol)."""
    return cell({**row, "ratio": row["x_ort_fp32"]}) if "interval" in row else f"{row['x_ort_fp32']:.3f}"


def render(r: dict) -> str:
    threads, lat, err = [str(t) for t in r["threads"]], r["latency"], r["error_vs_ort_fp32"]
    dev = r["openvino_device"]
    lines = ["# OpenVINO as a target and a peer: the bundled policy in ONNX Runtime and OpenVINO", "",
             f"Command: `{r['command']}` (onnxruntime {r['versions']['onnxruntime']}, openvino {r['versions']['openvino']}, "
             f"nncf {r['versions']['nncf']}; CPU {describe_cpu(r['cpu'])}, {dev['name']}; OpenVINO's default "
             f"INFERENCE_PRECISION_HINT here: {dev['default_inference_precision_hint']}; load average "
             f"{r['load_average_before'][0]:.2f} before, {r['load_average_after'][0]:.2f} after). Latency on the first "
             "held-out feed: median ms (x = ratio to ORT FP32" + (" [its interval])" if "protocol" in r else ")")
             + (f"; {protocol_text(r['protocol'], others_cores(r['rounds_ms']), r.get('busy_warning'))} " if "protocol" in r
                else f": median of {r['rounds']} interleaved rounds in one process. ")
             + f"Error: per-step |a - a_FP32| (mean / p95) and relative sum|a - a_FP32| / sum|a_FP32| vs "
             f"ORT FP32 on {r['feeds']['samples']} held-out feeds (`{r['feeds']['path']}`, made by "
             f"`{r['feeds']['command']}`), at {threads[0]} thread(s).", "",
             "| model | runtime | precision run | " + " | ".join(f"{t}T ms (x)" for t in threads)
             + " | error mean / p95 | relative | what OpenVINO runs for the linears |",
             "|---" * (len(threads) + 6) + "|"]
    for key, info in r["session_info"].items():
        name, rt = key.split("/")
        if "error" in info:
            lines.append(f"| {name} | {RUNTIMES[rt]} | did not load: {info['error']} |" + " |" * (len(threads) + 3))
            continue
        cells = [f"{lat[t][key]['median_ms']:.2f} ({_x(lat[t][key])})" if key in lat[t] else "-" for t in threads]
        e = err.get(key, {"per_step_mean": float("nan"), "per_step_p95": float("nan"), "relative": float("nan")})
        kinds = "; ".join(f"{k} x{v}" for k, v in info.get("linear_nodes", {}).items()) or "-"
        lines.append(f"| {name} | {RUNTIMES[rt]} | {info.get('inference_precision_hint', 'f32')} | " + " | ".join(cells)
                     + f" | {e['per_step_mean']:.4f} / {e['per_step_p95']:.4f} | {e['relative']:.4f} | {kinds} |")
    lines += ["", "Fastest runtime / precision per model (ms, x ORT FP32), file and weights; each model made by its command:",
              "", "| model | " + " | ".join(f"fastest at {t}T" for t in threads)
              + " | file MB | quantized weights | on an ORT integer kernel | made by |", "|---" * (len(threads) + 5) + "|"]
    for name, m in r["models"].items():
        cells = [f"{RUNTIMES[f['runtime']]} {f['median_ms']:.2f} ({_x(f)})" if (f := r["fastest"][t].get(name))
                 else "-" for t in threads]
        on_int = "-" if m["ort_weights_on_integer_kernel"] is None else m["ort_weights_on_integer_kernel"]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {m['file_bytes'] / 2**20:.1f} | {m['quantized_weights']} | "
                     f"{on_int} | `{m['command']}` |")
    lines += ["", "Target (issue 16): qvla's fastest output faster than every peer (FP32 in ORT or OpenVINO, NNCF int8) "
              "at equal or better action error than NNCF int8 (its best runtime's error):"]
    nncf_error = min((e["per_step_mean"] for k, e in err.items() if k.startswith("nncf")), default=float("nan"))
    for t in threads:
        best = r["fastest"][t]
        q = min((n for n in best if n.startswith("qvla")), key=lambda n: best[n]["median_ms"])
        peer = min((n for n in best if n in PEERS), key=lambda n: best[n]["median_ms"])
        q_key, peer_key = f"{q}/{best[q]['runtime']}", f"{peer}/{best[peer]['runtime']}"
        if "interval" in best[q] and "interval" in best[peer]:  # bench/timing.py's rows: faster only beyond the intervals
            verdict = "not told apart" if not differs(best[q], best[peer]) else (
                "faster" if best[q]["x_ort_fp32"] < best[peer]["x_ort_fp32"] else "slower")
        else:
            verdict = "faster" if best[q]["median_ms"] < best[peer]["median_ms"] else "not faster"
        lines.append(f"- {t} thread(s): {q_key} {best[q]['median_ms']:.2f} ms ({_x(best[q])}) vs {peer_key} "
                     f"{best[peer]['median_ms']:.2f} ms ({_x(best[peer])}): {verdict}; error "
                     f"{err[q_key]['per_step_mean']:.4f} vs NNCF's {nncf_error:.4f}.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
