"""Whole-chunk latency of a LeRobot policy through qvla's runner: FP32 vs qvla builds, 1 and 2 threads.

A chunk call is LeRobotRunner.__call__ (runtime/lerobot_runner.py): preprocessing, the prefix graph
once, the denoise graph at every sampling step on the prefix's K/V, postprocessing; timed by
bench/timing.py's protocol, ORT's spinning off in every session (runtime/latency.py ort_session);
with each build's per-graph times, a runner's memory (a fresh process: the RSS it adds, the peak
after a call) and its action error against FP32 on held-out frames (same observation and noise).

    python -m bench.chunk_latency make --out build/chunk/smolvla    # policy, VLM folder, dataset
    python -m bench.chunk_latency time --export DIR --dataset DATASET --build NAME=prefix.X.onnx,denoise.X.onnx ...

from the repository root, with the lerobot extra. `make`: a SmolVLA at LeRobot's default config
(SmolVLM2-500M's widths and depths, bench/real_graphs/smolvla.py), random weights, save_pretrained;
the VLM folder's tokenizer and the dataset are tests/lerobot_tiny.py's (no hub). Results:
--out, default bench/results/chunk_latency_POLICY_CLASS (CLASS: bench/timing.py cpu_record).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import shlex
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np

from bench.resume import REPO

SMOLVLA_DEFAULTS = dict(num_vlm_layers=16, chunk_size=50, n_action_steps=50, num_steps=10, max_state_dim=32,
                        max_action_dim=32, resize_imgs_with_padding=(512, 512), tokenizer_max_length=48)


def _lerobot_tiny():
    """tests/lerobot_tiny.py (the offline VLM tokenizer, policy and dataset makers), by path."""
    spec = importlib.util.spec_from_file_location("lerobot_tiny", REPO / "tests" / "lerobot_tiny.py")
    spec.loader.exec_module(module := importlib.util.module_from_spec(spec))
    return module


def make(out: Path) -> dict:
    """out/vlm (SmolVLM2-500M's config, a local tokenizer), out/policy (save_pretrained), out/dataset."""
    out = out.resolve()  # the policy config names its VLM folder by this path
    from transformers import SmolVLMConfig  # optional: the lerobot extra

    from bench.real_graphs.smolvla import SMOLVLM2_500M_TEXT, SMOLVLM2_500M_VISION
    from qvla_compiler.runtime.lerobot_env import prepare_offline_imports

    prepare_offline_imports()
    tiny = _lerobot_tiny()
    vlm = tiny.make_vlm(out / "vlm")  # the tokenizer; its tiny config is replaced by SmolVLM2-500M's
    image_token = json.loads((vlm / "config.json").read_text())["image_token_id"]
    SmolVLMConfig(text_config=dict(SMOLVLM2_500M_TEXT), vision_config=dict(SMOLVLM2_500M_VISION), scale_factor=4,
                  image_token_id=image_token).save_pretrained(vlm)
    return {"vlm": str(vlm), "policy": str(tiny.make_policy(out / "policy", vlm, **SMOLVLA_DEFAULTS)),
            "dataset": str(tiny.make_dataset(out / "dataset"))}


def parse_build(spec: str, export: Path) -> tuple[str, dict[str, Path]]:
    """'NAME=prefix.w4a8.onnx,denoise.w4a8.onnx' or 'NAME=chunk.onnx' (files named GRAPH....onnx, or
    GRAPH:FILE) -> (NAME, {graph: file}), a file relative to ``export`` unless absolute or present as given."""
    name, _, files = spec.partition("=")
    if not name or not files:
        raise ValueError(f"--build {spec!r}: NAME=FILE[,FILE] (a file per graph: prefix/denoise, or chunk)")
    graphs = {}
    for item in filter(None, files.split(",")):
        graph, sep, file = item.partition(":")
        if not sep:
            graph, file = Path(item).name.split(".", 1)[0], item
        if graph not in ("prefix", "denoise", "chunk") or graph in graphs:
            raise ValueError(f"--build {spec!r}: {item!r} names no graph (prefix, denoise or chunk) or one twice")
        graphs[graph] = Path(file) if Path(file).is_absolute() or Path(file).exists() else export / file
    if "chunk" in graphs and len(graphs) > 1:  # the runner would run the chunk graph alone
        raise ValueError(f"--build {spec!r}: a chunk graph runs alone")
    return name, graphs


def make_runner(export: Path, graphs: dict[str, Path], stats: dict, threads: int):
    """The runner as a deployment builds it (its sessions: runtime/latency.py ort_session, spinning off)."""
    from qvla_compiler.runtime import lerobot_runner as lr

    return lr.LeRobotRunner(export, graphs, dataset_stats=stats, threads=threads)


def timed(runner):
    """The runner, its graph runs timed per graph into runner.spent (seconds, summed over a call)."""
    run = runner._run

    def _run(name, feed):
        start = time.perf_counter()
        out = run(name, feed)
        runner.spent[name] += time.perf_counter() - start
        return out
    runner._run = _run
    return runner


def rss_mb() -> dict[str, float]:
    """This process's resident set and its peak so far, MB ({"VmRSS": .., "VmHWM": ..})."""
    with open("/proc/self/status") as f:
        return {l.split(":")[0]: round(int(l.split()[1]) / 1024, 1) for l in f if l.startswith(("VmRSS", "VmHWM"))}


def memory_child(export: Path, graphs: dict[str, Path], dataset_root: Path, frame: int) -> dict:
    """In a fresh process: the RSS building the runner adds (sessions, processors), the peak after a call."""
    from qvla_compiler.runtime import lerobot_runner as lr
    from qvla_compiler.runtime.lerobot_contract import load_contract

    contract, _ = load_contract(export)
    dataset = lr.open_dataset(dataset_root, contract)
    obs = {k: v for k, v in lr.frame_observation(dataset, frame, contract).items() if k != "episode_index"}
    before = rss_mb()["VmRSS"]
    runner = lr.LeRobotRunner(export, graphs, dataset_stats=dataset.meta.stats, threads=1)
    loaded = rss_mb()["VmRSS"]
    runner(obs, noise=lr.frame_noise(contract, 0, frame))
    after = rss_mb()
    return {"rss_before_mb": before, "runner_mb": round(loaded - before, 1), "rss_after_call_mb": after["VmRSS"],
            "peak_mb": after["VmHWM"]}


def memory(export: Path, graphs: dict[str, Path], dataset_root: Path, frame: int) -> dict:
    spec = ",".join(f"{g}:{f}" for g, f in graphs.items())
    args = [sys.executable, "-m", "bench.chunk_latency", "memory", "--export", str(export), "--dataset",
            str(dataset_root), "--frame", str(frame), "--build", f"fp32={spec}"]
    proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True)
    return json.loads(proc.stdout.splitlines()[-1]) if proc.returncode == 0 else {"error": proc.stderr[-500:]}


def time_builds(args) -> dict:
    from bench.context import git_revision
    from bench.timing import cpu_record, measure
    from qvla_compiler.runtime import lerobot_runner as lr
    from qvla_compiler.runtime.lerobot_contract import load_contract

    export, (contract, _) = args.export, load_contract(args.export)
    files = {"fp32": {g: export / contract["graphs"][g]["file"] for g in ("prefix", "denoise")},  # the runner's default
             **dict(parse_build(spec, export) for spec in args.build)}
    dataset = lr.open_dataset(args.dataset, contract)
    stats = dataset.meta.stats
    exclude = lr.calibration_frames(args.calib_json) if args.calib_json else []
    frames = lr.select_frames(lr.episode_ranges(dataset), args.error_frames + 1, args.seed, exclude)
    frame = frames[0]  # the timed observation; the error frames are all of them
    observation = {k: v for k, v in lr.frame_observation(dataset, frame, contract).items() if k != "episode_index"}
    noise = lr.frame_noise(contract, args.seed, frame)
    parts: dict[int, dict[str, list[list[dict]]]] = {t: {n: [] for n in files} for t in args.threads}

    def call(runner, seen):  # the whole chunk call, and the seconds of each graph in it
        runner.spent = dict.fromkeys(runner.sessions, 0.0)
        start = time.perf_counter()
        runner(observation, noise=noise)
        seen.append({"call": time.perf_counter() - start, "graphs": runner.latencies.pop(), **runner.spent})

    def make_calls(threads: int) -> dict:
        calls = {}
        for name, graphs in files.items():
            runner, seen = timed(make_runner(export, graphs, stats, threads)), []
            parts[threads][name].append(seen)
            calls[name] = functools.partial(call, runner, seen)
        return calls

    log = functools.partial(print, "[chunk_latency]", flush=True)
    timing = measure(make_calls, "fp32", args.threads, args.runs, args.rounds, warmup=args.warmup, log=log)
    for t, rows in timing["rows"].items():
        for name, row in rows.items():
            seen = [x for run in parts[t][name] for x in run[args.warmup:]]
            row["graph_share"] = round(float(np.median([x["graphs"] / x["call"] for x in seen])), 4)
            row["graph_ms"] = {g: round(1e3 * float(np.median([x[g] for x in seen])), 1) for g in seen[0] if g != "call"}
    log("memory, a fresh process per build")
    mem = {n: {**memory(export, f, args.dataset, frame), "files_mb": round(sum(
        p.stat().st_size for g in f.values() for p in g.parent.glob(g.name + "*")) / 2**20, 1)} for n, f in files.items()}
    log(f"action error on {len(frames)} held-out frames, 2 threads")
    errors = action_errors(export, files, stats, dataset, contract, frames, args.seed)
    commands = args.commands.read_text().strip().splitlines() if args.commands else []
    return {"command": shlex.join(["python", "-m", "bench.chunk_latency", *args.argv]), "build_commands": commands,
            "cpu": cpu_record(), "revision": git_revision(), "onnxruntime": version("onnxruntime"),
            "lerobot": version("lerobot"), "policy": contract["policy"], "sampling": contract["sampling"],
            "prefix_tokens": contract["prefix_tokens"], "action": contract["action"],
            "observation": {"frame": frame, "seed": args.seed, "cameras": contract["observation"]["images"]},
            "builds": {n: {g: str(p) for g, p in f.items()} for n, f in files.items()},
            "protocol": timing["protocol"], "busy_warning": timing["busy_warning"],
            "latency": {str(t): r for t, r in timing["rows"].items()},
            "runs": {str(t): r for t, r in timing["runs"].items()}, "memory": mem, "action_error": errors}


def action_errors(export: Path, files: dict, stats: dict, dataset, contract: dict, frames: list[int], seed: int) -> dict:
    """|a - a_FP32| of each build in the dataset's units, same observations and noise (frame_noise), one
    runner at a time; rel = mean / std of FP32's actions (as qvla-eval's evaluate_frames)."""
    from qvla_compiler.runtime import lerobot_runner as lr

    actions = {}
    for name, graphs in files.items():
        runner = make_runner(export, graphs, stats, 2)
        actions[name] = np.stack([runner.postprocess(runner.sample(
            runner.observation_inputs(lr.frame_observation(dataset, f, contract)), lr.frame_noise(contract, seed, f)))
            for f in frames])
    ref = actions.pop("fp32")
    return {n: {"mean_abs": float(np.abs(a - ref).mean()), "max_abs": float(np.abs(a - ref).max()),
                "relative": float(np.abs(a - ref).mean() / (np.std(ref) or 1.0)), "frames": frames}
            for n, a in actions.items()}


TARGET = 0.6  # issue 36: the best qvla build <= 0.6x FP32 at 1 thread


def best_build(latency: dict, threads: str = "1") -> tuple[str, dict] | None:
    """The build (not FP32) of the lowest ratio at ``threads``."""
    rows = {n: r for n, r in latency.get(threads, {}).items() if n != "fp32" and r.get("ratio") is not None}
    return min(rows.items(), key=lambda item: item[1]["ratio"]) if rows else None


def verdict(latency: dict, target: float = TARGET) -> str:
    best = best_build(latency)
    if best is None:
        return "no qvla build timed"
    name, row = best
    lo, hi = row["interval"]
    met = ("met" if hi <= target else "met by the ratio, not by its whole interval" if row["ratio"] <= target
           else "missed" if lo > target else "missed by the ratio; the interval reaches it")
    return f"{met}: {name} at {row['ratio']:.3f}x [{lo:.3f}, {hi:.3f}] of FP32 at 1 thread (target <= {target}x)"


def render(r: dict) -> str:
    from bench.timing import cell, others_cores, protocol_text

    cpu, lat, threads = r["cpu"], r["latency"], sorted(r["latency"], key=int)
    head = ("| build | " + " | ".join(f"{t}T ms | {t}T x FP32" for t in threads)
            + " | prefix / denoise ms (1T) | graphs' share | runner RSS MB | peak MB | files MB | action err mean / max / rel |")
    lines = [f"# Whole-chunk latency: {r['policy']['type']}", "",
             f"CPU: {cpu['model']} (class {cpu['class']}; {', '.join(cpu['flags'])}); onnxruntime {r['onnxruntime']}, "
             f"lerobot {r['lerobot']}, revision {r['revision']}.", "",
             f"A chunk call = LeRobotRunner.__call__: preprocessing, the prefix graph once ({r['prefix_tokens']} tokens), "
             f"the denoise graph {r['sampling']['steps']} times on its K/V, postprocessing; chunk {r['action']['chunk']} "
             f"x {r['action']['padded_dim']}; held-out frame {r['observation']['frame']}, noise seed "
             f"{r['observation']['seed']}.", "", f"Target: {verdict(lat)}.", "", head, "|" + "---|" * (head.count("|") - 1)]
    for name, files in r["builds"].items():
        cells = []
        for t in threads:
            row = lat[t][name]
            cells += [f"{row['median_ms']:.0f} [{row['ms_range'][0]:.0f}, {row['ms_range'][1]:.0f}]",
                      "1" if name == "fp32" else cell(row)]
        m, e, one = r["memory"][name], r["action_error"].get(name), lat[threads[0]][name]
        err = "-" if e is None else f"{e['mean_abs']:.4f} / {e['max_abs']:.4f} / {e['relative']:.4f}"
        split = " / ".join(f"{v:.0f}" for g, v in one["graph_ms"].items() if g != "graphs")
        lines.append(f"| {name} ({', '.join(Path(f).name for f in files.values())}) | " + " | ".join(cells) + f" | {split} | "
                     f"{one['graph_share']:.3f} | {m.get('runner_mb', '-')} | {m.get('peak_mb', '-')} | {m['files_mb']} | {err} |")
    lines += ["", "ms: median of the run medians [their min, max]; x FP32: bench/timing.py's ratio [interval]. Runner "
              "RSS: what building the runner (its ORT sessions, LeRobot's processors) added to a fresh process; peak: "
              "that process's VmHWM after one chunk call. Action error: |a - a_FP32| in the dataset's units on the "
              "held-out frames, same observation and noise (rel = mean / FP32 action std).", "",
              protocol_text(r["protocol"], others_cores(r["runs"]), r["busy_warning"]), "",
              "Commands:", "", "```", *r["build_commands"], r["command"], "```", ""]
    return "\n".join(lines + [f"- {k}: {v}" for k, v in r.get("notes", {}).items()]) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m bench.chunk_latency", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="the policy folder, its VLM folder and a tiny dataset")
    m.add_argument("--out", type=Path, default=Path("build/chunk/smolvla"))
    t = sub.add_parser("time", help="time the chunk call of FP32 and each --build")
    mem = sub.add_parser("memory", help=argparse.SUPPRESS)
    for q in (t, mem):
        q.add_argument("--export", type=Path, required=True, help="the folder qvla-export --lerobot wrote")
        q.add_argument("--dataset", type=Path, required=True, help="the LeRobotDataset (observations and stats)")
        q.add_argument("--build", action="append", default=[], help="NAME=FILE[,FILE]: a build's graph files")
    mem.add_argument("--frame", type=int, required=True)
    t.add_argument("--calib-json", type=Path, help="qvla-calib's provenance: its frames are never timed or scored")
    t.add_argument("--threads", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    for flag, default in (("--runs", 3), ("--rounds", 4), ("--warmup", 1), ("--seed", 600000)):
        t.add_argument(flag, type=int, default=default)
    t.add_argument("--error-frames", type=int, default=3, help="held-out frames besides the timed one")
    for flag, what in (("--commands", "a text file of the commands that made the builds"), ("--notes", "a JSON "
                       "object of notes for the results"), ("--out", "OUT.json / OUT.md (default: the docstring's)")):
        t.add_argument(flag, type=Path, help=what)
    args = p.parse_args(argv)
    if args.cmd != "time":  # make, or the memory subprocess of `time`
        print(json.dumps(make(args.out) if args.cmd == "make" else memory_child(
            args.export, parse_build(args.build[0], args.export)[1], args.dataset, args.frame)))
        return 0
    args.argv = argv
    result = {**time_builds(args), "notes": json.loads(args.notes.read_text()) if args.notes else {}}
    out = args.out or REPO / "bench" / "results" / f"chunk_latency_{result['policy']['type']}_{result['cpu']['class']}"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(render(result))
    print(render(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
