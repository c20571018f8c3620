"""qvla-eval: closed-loop success of an ONNX policy on the tabletop suites (or Meta-World's MT10).

Protocol (identical for every model, so results are comparable episode by episode): in each
suite, episode i resets the env with seed S+i and runs task i mod n_tasks, so with N a multiple
of n_tasks every task gets N / n_tasks episodes. The policy is re-planned every EXECUTE steps;
chunk j of an episode uses noise from ``default_rng([S+i, suite_index, j])`` (policy.chunk_noise).
Success rates come with a 95% Wilson interval (stats.wilson_interval). With ``--reference``, the
reference (float) model is run on the same feeds as the evaluated model (same observations, same
noise) and the per-step absolute action error |a - a_ref| of the executed actions is reported.
With ``--paired RESULT.json`` (another run on the same suites and seeds, e.g. the float policy's),
the result adds the paired comparison: episodes only one of the two solved and the exact McNemar
p-value (stats.paired_outcomes). ``--runtime openvino`` runs the policy in OpenVINO's CPU plugin instead of ONNX Runtime (the optional
extra ``pip install -e .[handoff]``); the reference stays in ONNX Runtime. ``--ray [ADDRESS]`` runs
the episodes as Ray tasks, in shards of ``--ray-shard`` (runtime/fanout.py): the same result up to
the wall-clock fields, each suite's ``seconds`` then summing its shards' times. ``--keep-shards DIR``
keeps each finished shard (fanout.ShardStore): the same command after a stop runs only the rest.

``--lerobot-dataset DATASET`` (the model: the folder ``qvla-export --lerobot DIR -o OUT`` wrote) is the
offline accuracy instead: the exported FP32 graphs and the ``--compiled GRAPH=FILE`` ones run on the
same held-out dataset frames with the same noise, through the policy's own pre- and postprocessing
(runtime/lerobot_runner.py); reported: the action error |a - a_fp32| in the dataset's units, each
one's error against the dataset's own action chunk, and the graphs' time per chunk. ``--calib-json
buffer.json`` (qvla-calib's provenance) keeps its calibration frames out.

Exit status: 0 on success; 2 with one line on stderr for bad input.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime
from tqdm import tqdm

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.cli_guard import OneLineParser, parse_args, run_guarded
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.hashing import file_sha256
# imported before anything that may import mujoco: it selects the headless GL backend (EGL)
from qvla_compiler.runtime.envs import STREAMS, SUITE_CHOICES, make_env, suite_instructions, suites_named
from qvla_compiler.runtime import fanout
from qvla_compiler.runtime import lerobot_runner as lr
from qvla_compiler.runtime.lerobot_contract import load_contract
from qvla_compiler.runtime.contract import EXECUTE
from qvla_compiler.runtime.policy import OV_PRECISIONS, RUNTIMES, EpisodeResult, OnnxPolicy, run_episode
from qvla_compiler.runtime.stats import episode_outcomes, paired_by_suite, paired_cell, paired_outcomes, wilson_interval


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="qvla-eval", description="Closed-loop success of an ONNX VLA policy on the qvla tabletop "
                      "suites or Meta-World's MT10.")
    p.add_argument("model", help="ONNX policy to evaluate")
    p.add_argument("--suite", choices=SUITE_CHOICES, default="all",
                   help="all = the four tabletop suites; mt10 = Meta-World's MT10 (the metaworld extra) "
                        "(default: %(default)s)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per suite, tasks cycled (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="episode i of a suite uses seed SEED+i (default: %(default)s)")
    p.add_argument("--reference", help="float ONNX policy to compare actions against on the same feeds (default: none)")
    p.add_argument("--out", help="write the result JSON here (default: none, the table only)")
    p.add_argument("--paired", metavar="RESULT.json",
                   help="another qvla-eval result on the same suites and seeds (e.g. the float policy's): add the "
                        "paired comparison (discordant episodes, exact McNemar p-value) to this result and its "
                        "table (default: none)")
    p.add_argument("--threads", type=int, default=2,
                   help="intra-op (ONNX Runtime) or inference (OpenVINO) threads (default: %(default)s)")
    p.add_argument("--runtime", choices=RUNTIMES, default="onnxruntime",
                   help="what runs the policy: ONNX Runtime's CPU provider or OpenVINO's CPU plugin "
                        "(pip install -e .[handoff]); the --reference always runs in ONNX Runtime (default: %(default)s)")
    p.add_argument("--ov-precision", choices=OV_PRECISIONS, default="f32",
                   help="OpenVINO's INFERENCE_PRECISION_HINT; auto: the plugin's own choice, bf16 on CPUs with AMX or "
                        "AVX512-BF16 (default: %(default)s)")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    p.add_argument("--execute", type=int, default=None,
                   help=f"actions executed per chunk (default: {EXECUTE}, runtime/contract.py's EXECUTE)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the episodes as Ray tasks (one ORT thread each) on the cluster at ADDRESS, or on a local "
                        "instance with a worker per core (pip install -e .[ray]) (default: none, in this process)")
    p.add_argument("--ray-shard", type=int, default=10,
                   help="episodes per Ray task, or per kept shard (default: %(default)s)")
    p.add_argument("--keep-shards", metavar="DIR", default=None,
                   help="keep every finished shard of --ray-shard episodes in DIR: rerun with the same command, a "
                        "stopped run runs only the shards it had not finished (the same result) (default: none)")
    g = p.add_argument_group("a LeRobot policy (qvla-export --lerobot): FP32 vs compiled on held-out dataset frames")
    g.add_argument("--lerobot-dataset", metavar="DATASET", help="a local LeRobotDataset folder; the model is the "
                   "qvla-export --lerobot output folder (default: none, the simulated suites)")
    g.add_argument("--compiled", action="append", default=[], metavar="GRAPH=FILE",
                   help="a compiled graph in place of the exported one (GRAPH: prefix, denoise or chunk), or the "
                        "folder `qvla-compile OUT -o DIR` wrote (its prefix and denoise); repeatable (default: none)")
    g.add_argument("--lerobot", metavar="DIR", help="the LeRobot policy folder (default: the one the contract names)")
    g.add_argument("--frames", type=int, default=16, help="held-out dataset frames (default: %(default)s)")
    g.add_argument("--calib-json", metavar="BUFFER.json",
                   help="qvla-calib's provenance: its frames are not evaluated (default: none)")
    return p


def show_progress(args) -> bool:
    """A progress bar only when asked for and stderr is a terminal: a log file gets no carriage returns."""
    return not args.no_progress and sys.stderr.isatty()


def run_lerobot(args) -> int:
    """qvla-eval OUT --lerobot-dataset DATASET --compiled prefix=... --compiled denoise=..."""
    if args.seed < 0:
        raise QvlaInputError(f"--seed must be >= 0, got {args.seed}")
    compiled = {}
    for item in args.compiled:
        graph, sep, path = item.partition("=")
        if not sep and Path(item).is_dir():  # a `qvla-compile EXPORT -o DIR` folder: its prefix and denoise graphs
            contract, base = load_contract(item)
            compiled.update({g: str(base / contract["graphs"][g]["file"]) for g in ("prefix", "denoise")})
            continue
        if not sep or not graph or not path:
            raise QvlaInputError(f"--compiled must be GRAPH=FILE or a compiled folder, got {item!r}")
        compiled[graph] = path
    if not compiled:
        raise QvlaInputError("--lerobot-dataset needs --compiled GRAPH=FILE (the compiled graphs to evaluate)")
    if "chunk" in compiled and len(compiled) > 1:
        raise QvlaInputError("--compiled chunk=FILE runs the whole chunk: give it alone, or prefix/denoise without it")
    exclude = lr.calibration_frames(args.calib_json) if args.calib_json else []
    io_contract.check_output_paths({"--out": args.out}, [(f"the {g} graph", Path(f).resolve()) for g, f in compiled.items()],
                                   create_folders=False)
    result = lr.evaluate_frames(args.model, args.lerobot_dataset, compiled, args.frames, args.seed, exclude,
                                args.lerobot, None,
                                threads=args.threads, progress=show_progress(args))
    e, d, ms = result["action_error"], result["vs_dataset"], result["latency_ms"]
    print(f"{len(result['frames'])} held-out frames" + (f" ({result['excluded_frames']} calibration frames left out)"
                                                         if exclude else "")
          + ": " + ", ".join(f"{g}={Path(f).name}" for g, f in result["graphs"].items()))
    print(f"compiled vs FP32: mean |a - a_fp32| {e['mean_abs']:.4g}, max {e['max_abs']:.4g}, "
          f"relative {e['relative']:.4g} (mean error / FP32 action std)")
    print(f"vs the dataset's actions (mean abs over {d['steps']} steps): FP32 {d['fp32']['mean_abs']:.4g}, "
          f"compiled {d['compiled']['mean_abs']:.4g}")
    print(f"graphs per chunk: FP32 {ms['fp32']:.2f} ms, compiled {ms['compiled']:.2f} ms")
    if args.out:
        write_json_atomic(args.out, {"command": ["qvla-eval", *args.argv], "model": str(args.model),
                                     "dataset": str(Path(args.lerobot_dataset).resolve()), **result})
    return 0


def _validate(args) -> None:
    if args.episodes < 1:
        raise QvlaInputError(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        raise QvlaInputError(f"--seed must be >= 0, got {args.seed}")
    if args.threads < 1:
        raise QvlaInputError(f"--threads must be >= 1, got {args.threads}")
    if args.max_steps is not None and args.max_steps < 1:
        raise QvlaInputError(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.execute is not None and args.execute < 1:
        raise QvlaInputError(f"--execute must be >= 1, got {args.execute}")
    if args.ray_shard < 1:
        raise QvlaInputError(f"--ray-shard must be >= 1, got {args.ray_shard}")
    if args.ray:
        fanout.import_ray()  # a missing install is the error to report, before any model is loaded
    inputs = io_contract.model_files(args.model) + io_contract.model_files(args.reference, "the reference model")
    if args.paired:
        inputs.append(("the --paired result", Path(args.paired).resolve()))
        args.paired_outcomes = _episode_outcomes(args.paired)
    io_contract.check_output_paths({"--out": args.out}, inputs, create_folders=False)


def _episode_outcomes(path: str) -> dict[tuple[str, int], bool]:
    """Success per (suite, seed) of a qvla-eval result file (bench eval files too)."""
    try:
        with open(path) as f:
            data = json.load(f)
        return episode_outcomes(data.get("episodes") or data.get("episode_records"))
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise QvlaInputError(f"--paired {path}: not a qvla-eval result with per-episode records "
                             f"({type(exc).__name__}: {exc})") from None


def _error_summary(errors: list[np.ndarray]) -> dict | None:
    if not errors:
        return None
    e = np.stack(errors)  # (steps, 4) or (chunks, H, 4)
    return {
        "mean_abs": float(e.mean()),
        "rms": float(np.sqrt(np.mean(e ** 2))),
        "max_abs": float(e.max()),
        "mean_abs_per_dim": e.reshape(-1, e.shape[-1]).mean(axis=0).tolist(),
        "count": int(e.shape[0]),
    }


def _rate(successes: int, episodes: int) -> dict:
    low, high = wilson_interval(successes, episodes)
    return {"episodes": episodes, "successes": successes,
            "success_rate": successes / episodes if episodes else 0.0, "ci95": [low, high]}


def run_shard(policy: OnnxPolicy, reference: OnnxPolicy | None, suite: str, indices, seed: int, execute: int,
              max_steps: int | None = None, on_episode=None) -> list[EpisodeResult]:
    """Episodes ``indices`` of ``suite`` (episode i: seed S+i, task i mod n_tasks) in one env."""
    n_tasks = len(suite_instructions(suite))
    env = make_env(suite, **({} if max_steps is None else {"max_episode_steps": max_steps}))
    results = []
    try:
        for i in indices:
            results.append(run_episode(env, seed + i, policy, execute, reference, stream=STREAMS.index(suite),
                                       task=i % n_tasks))
            if on_episode is not None:
                on_episode(suite, results[-1])
    finally:
        env.close()
    return results


def _run_everywhere(policy, reference, suites, episodes, seed, execute, max_steps, bar, ray, ray_shard, store=None):
    """{suite: (its EpisodeResults in episode order, seconds)}: in this process, or as Ray tasks;
    with a ``store`` (fanout.ShardStore) shard by shard, the finished ones read back."""
    wins: dict[str, list[int]] = {s: [0, 0] for s in suites}

    def tick(suite, results):
        for r in results:
            wins[suite][0] += r.success
            wins[suite][1] += 1
            bar.update(1)
        bar.set_postfix_str(f"{suite} {wins[suite][0]}/{wins[suite][1]}")

    if ray is None and store is None:
        out = {}
        for suite in suites:
            start = time.perf_counter()
            results = run_shard(policy, reference, suite, range(episodes), seed, execute, max_steps,
                                on_episode=lambda s, r: tick(s, [r]))
            out[suite] = (results, time.perf_counter() - start)  # rendering, physics, policy, reference
        return out
    shards = fanout.shards_of(suites, episodes, ray_shard)
    parts = [None if store is None else store.load(shard) for shard in shards]
    for shard, results in zip(shards, parts):
        if results is not None:
            tick(shard.suite, results)
    todo = [k for k, rs in enumerate(parts) if rs is None]

    def finished(k, results):
        parts[k] = results
        if store is not None:
            store.save(shards[k], results)
        tick(shards[k].suite, results)

    if ray is None:
        for k in todo:
            finished(k, run_shard(policy, reference, shards[k].suite, shards[k].indices, seed, execute, max_steps))
    elif todo:
        spec = fanout.PolicySpec(str(policy.path), policy.runtime, getattr(policy.backend, "precision", "f32"))
        index = {shards[k]: k for k in todo}
        fanout.run_on_ray(ray, spec, str(reference.path) if reference else None, list(index), seed, execute,
                          max_steps, on_shard=lambda shard, results: finished(index[shard], results))
    # each suite's seconds: its episodes' own wall times (the shards may have run apart)
    return {suite: ([r for shard, rs in zip(shards, parts) if shard.suite == suite for r in rs],
                    sum(r.seconds for shard, rs in zip(shards, parts) if shard.suite == suite for r in rs))
            for suite in suites}


def evaluate(policy: OnnxPolicy, suites, episodes: int, seed: int, reference: OnnxPolicy | None = None,
             max_steps: int | None = None, execute: int | None = None, progress: bool = True,
             ray: str | None = None, ray_shard: int = 10, store=None, step_errors: bool = False) -> dict:
    """Run the protocol; returns the result dict (without the command-line fields). ``ray``: run
    the episodes as Ray tasks on that cluster address ("local": a local instance); ``store``: a
    fanout.ShardStore to resume from; ``step_errors``: add "step_errors", every executed step's
    |a - a_ref| averaged over the action dims, in episode order (a numpy array, not JSON). The
    progress bar (``progress``) shows only when stderr is a terminal."""
    execute = EXECUTE if execute is None else execute
    uneven = [s for s in suites if episodes % len(suite_instructions(s))]
    if uneven:
        print(f"qvla-eval: warning: {episodes} episodes is not a multiple of the task count of "
              f"{', '.join(uneven)}; tasks get unequal episode counts", file=sys.stderr)
    bar = tqdm(total=len(suites) * episodes, desc="qvla-eval", unit="ep", disable=None if progress else True,
               file=sys.stderr)  # None: tqdm's own check, off unless stderr is a terminal
    per_suite, records, all_results = {}, [], []
    ran = _run_everywhere(policy, reference, suites, episodes, seed, execute, max_steps, bar, ray, ray_shard, store)
    for suite in suites:
        instructions = suite_instructions(suite)
        n_tasks = len(instructions)
        results, seconds = ran[suite]
        records += [{"suite": suite, "episode": i, "seed": seed + i, "task": i % n_tasks,
                     "success": r.success, "steps": r.steps} for i, r in enumerate(results)]
        tasks = {}
        for t, text in enumerate(instructions):
            rs = [r for j, r in enumerate(results) if j % n_tasks == t]
            tasks[str(t)] = {"instruction": text, **_rate(sum(r.success for r in rs), len(rs))}
        per_suite[suite] = {
            **_rate(sum(r.success for r in results), len(results)),
            "seeds": [seed, seed + episodes - 1],
            "mean_steps": float(np.mean([r.steps for r in results])),
            "tasks": tasks,
            "action_error": _error_summary([e for r in results for e in r.abs_errors]),
            "seconds": seconds,
            "seconds_per_episode": seconds / len(results),
        }
        all_results += results
    bar.close()
    lat = np.array([x for r in all_results for x in r.latencies]) * 1e3
    extra = {}
    if step_errors:
        per_step = [e.mean() for r in all_results for e in r.abs_errors]
        extra["step_errors"] = np.asarray(per_step, dtype=np.float64)
    ref_lat = np.array([x for r in all_results for x in r.reference_latencies]) * 1e3
    total = sum(r.success for r in all_results)
    return {
        "suites": per_suite,
        "overall": _rate(total, len(all_results)),
        "average_success_rate": float(np.mean([s["success_rate"] for s in per_suite.values()])),
        "action_error": _error_summary([e for r in all_results for e in r.abs_errors]),
        "chunk_action_error": _error_summary([e for r in all_results for e in r.chunk_abs_errors]),
        "latency_ms": {"mean_chunk": float(lat.mean()), "p50_chunk": float(np.median(lat)),
                       "p90_chunk": float(np.percentile(lat, 90)), "chunks": int(lat.size)},
        "reference_latency_ms": ({"mean_chunk": float(ref_lat.mean()), "p50_chunk": float(np.median(ref_lat)),
                                  "chunks": int(ref_lat.size)} if ref_lat.size else None),
        "chunk": policy.horizon,
        "execute": min(execute, policy.horizon),
        "episodes": records,
        **extra,
    }


def format_cell(value, spec: str) -> str:
    """``value`` formatted, or a dash where there is none (no reference, nothing paired): never nan."""
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


# what the in-loop time of a chunk call is, said under every table that shows it
IN_LOOP_NOTE = ("wall time in the simulator loop, sharing the cores with rendering, physics and any reference model; "
                "not the latency")


def summary_table(result: dict) -> str:
    """Success per suite with its 95% Wilson interval, the mean |a - a_ref| (with --reference) and, when
    ``result`` has a "paired" comparison (--paired), its b / c and exact McNemar p per suite; under the
    table the average rate and the in-loop time of a chunk call, said for what it is."""
    paired = result.get("paired")
    per_suite = (paired or {}).get("suites", {})
    head = f"{'suite':<8} {'success':>9} {'95% Wilson CI':>14} {'mean |a-a_ref|':>15}"
    lines = [head + (f"   paired vs {Path(paired['against']).name}: b / c, p" if paired else "")]

    def row(name, s, err, pair):
        line = (f"{name:<8} {s['successes']:>4}/{s['episodes']:<4} [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]"
                f" {format_cell((err or {}).get('mean_abs'), '.3g'):>15}")
        return line + (f"   {paired_cell(pair)}" if paired else "")

    for suite, s in result["suites"].items():
        lines.append(row(suite, s, s["action_error"], per_suite.get(suite)))
    lines.append(row("all", result["overall"], result.get("action_error"), paired))
    lines.append(f"average success rate over the suites {result['average_success_rate']:.3f}")
    if paired:
        lines.append(f"paired vs {paired['against']}: {paired['pairs']} episodes on the same seeds; b / c = episodes "
                     f"only it / only this model solved; exact McNemar p = {paired['mcnemar_p']:.3g} over all suites")
    lat = result["latency_ms"]
    lines.append(f"in-loop time per chunk call {format_cell(lat.get('mean_chunk'), '.2f')} ms (mean of {lat.get('chunks', 0)} "
                 f"calls): {IN_LOOP_NOTE} (measured apart: runtime/latency.py)")
    return "\n".join(lines)


def run(args) -> int:
    if args.lerobot_dataset is not None:
        return run_lerobot(args)
    _validate(args)
    policy = OnnxPolicy(args.model, threads=args.threads, runtime=args.runtime, ov_precision=args.ov_precision)
    reference = None
    if args.reference:
        # One thread: a pool of the reference's own would still be spinning when the policy runs next
        # and take its cores. A 1-thread session has no pool; only the reference's time grows
        # (measured by bench/thread_spinning.py: bench/results/thread_spinning.md).
        reference = OnnxPolicy(args.reference, threads=1)
        if reference.horizon != policy.horizon:
            raise QvlaInputError(f"reference horizon {reference.horizon} differs from the model's {policy.horizon}")
    model_sha, reference_sha = file_sha256(args.model), file_sha256(args.reference) if args.reference else None
    store = None
    if args.keep_shards:
        # everything that fixes an episode's outcome and errors; not --out, --paired or the progress bar
        store = fanout.ShardStore(args.keep_shards, {
            "model": model_sha, "reference": reference_sha,
            "seed": args.seed, "execute": args.execute, "max_steps": args.max_steps, "runtime": args.runtime,
            "ov_precision": args.ov_precision, "threads": 1 if args.ray else args.threads,
            "versions": [importlib.metadata.version(m) for m in ("onnxruntime", "mujoco", "numpy")]})
    result = evaluate(policy, suites_named(args.suite), args.episodes, args.seed, reference,
                      args.max_steps, args.execute, progress=show_progress(args), ray=args.ray,
                      ray_shard=args.ray_shard, store=store)
    payload = {
        "command": ["qvla-eval", *args.argv],
        "model": str(args.model),
        "model_sha256": model_sha,
        "reference": args.reference,
        "reference_sha256": reference_sha,
        "seed": args.seed,
        "episodes_per_suite": args.episodes,
        "max_steps": args.max_steps,
        "threads": 1 if args.ray else args.threads, "reference_threads": 1 if args.reference else None,
        "ray": {"address": args.ray, "shard": args.ray_shard} if args.ray else None,
        "runtime": policy.runtime,  # what ran the policy; runtime_info: its version and settings
        "runtime_info": policy.runtime_info(),  # for OpenVINO incl. the compiled model's INFERENCE_PRECISION_HINT
        "reference_runtime": "onnxruntime" if args.reference else None,
        "versions": {"onnxruntime": onnxruntime.__version__, "mujoco": importlib.metadata.version("mujoco"),
                     "numpy": np.__version__, "python": platform.python_version(),
                     **({"openvino": policy.runtime_info()["version"]} if policy.runtime == "openvino" else {})},
        **result,
    }
    if args.paired:
        outcomes = episode_outcomes(result["episodes"])
        paired = paired_outcomes(args.paired_outcomes, outcomes)
        if paired["pairs"] == 0:
            raise QvlaInputError(f"--paired {args.paired}: no episode on the same suite and seed as this run")
        payload["paired"] = {"against": args.paired, **paired, "suites": paired_by_suite(args.paired_outcomes, outcomes)}
    print(summary_table(payload))
    info = payload["runtime_info"]
    print(f"runtime {info['name']} {info['version']}" + (f" (CPU plugin, INFERENCE_PRECISION_HINT {info['inference_precision_hint']})"
                                                         if info["name"] == "openvino" else ""))
    if args.out:
        write_json_atomic(args.out, payload)
    return 0


def main(argv=None) -> int:
    """Exit status: 0; 2 bad input or usage (one line); 1 internal error (one line, --debug for the
    traceback); 143 / 130 on SIGTERM / SIGINT."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(build_parser(), argv)
    args.argv = argv
    return run_guarded("qvla-eval", lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
