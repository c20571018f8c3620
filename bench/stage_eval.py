"""Stage eval: the closed loop per config and suite, qvla-eval's protocol (eval/<config>/<suite>.json).

Per-step action error: for each executed step, |a - a_FP32| averaged over the 4 action dims, with
a_FP32 from the float model on the very same feeds (qvla-eval --reference); the mean over steps is
qvla-eval's `action_error.mean_abs` (checked), the 95th percentile is over the same steps.
Finished shards of 10 episodes are kept in BUILD/eval-shards/<config>.<suite>/ (runtime/fanout.py
ShardStore, keyed by the row's resume key): a stopped run, resumed, runs only the shards left.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime

from bench import stage_report
from bench.configs import Config
from bench.context import Bench, rel
from bench.resume import REPO, log, run_once, sha256, stage_key
from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.runtime import fanout
from qvla_compiler.runtime.evaluate import evaluate
from qvla_compiler.runtime.policy import OnnxPolicy


def eval_command(b: Bench, config: Config, suite: str) -> list[str]:
    a, ref = b.args, b.reference_of(config)
    command = ["qvla-eval", rel(b.model_path(config)), "--suite", suite, "--episodes", str(a.episodes),
               "--seed", str(a.seed), "--threads", str(a.threads)]
    command += ["--reference", rel(ref)] if ref else []
    return command + (["--max-steps", str(a.max_steps)] if a.max_steps else [])


def _evaluate(b: Bench, config: Config, suite: str, payload: dict, errors_path: Path) -> dict:
    """Run the closed loop; the result and (with a reference) the per-step errors join ``payload``."""
    model, ref, a = b.model_path(config), b.reference_of(config), b.args
    policy = OnnxPolicy(model, threads=a.threads)
    reference = OnnxPolicy(ref, threads=a.threads) if ref else None
    # finished shards of 10 episodes survive a stop (500 MT10 episodes are most of an hour per config)
    store = fanout.ShardStore(b.build / "eval-shards" / f"{config.name}.{suite}",
                              {"key": payload["key"], "versions": [importlib.metadata.version(m)
                                                                   for m in ("onnxruntime", "mujoco", "numpy")]})
    start = time.perf_counter()
    result = evaluate(policy, (suite,), a.episodes, a.seed, reference, a.max_steps, progress=False, store=store,
                      step_errors=True)
    err = result.pop("step_errors")
    payload.update({"seconds": round(time.perf_counter() - start, 1), "revision": b.revision,
                    "versions": {"onnxruntime": onnxruntime.__version__,
                                 "mujoco": importlib.metadata.version("mujoco")},
                    **result["suites"][suite], "latency_ms": result["latency_ms"], "episode_records": result["episodes"]})
    if ref:
        expected = result["action_error"]
        if err.size != expected["count"] or not np.isclose(err.mean(), expected["mean_abs"], rtol=1e-9, atol=1e-15):
            raise RuntimeError(f"per-step errors disagree with qvla-eval's: {err.mean()} vs {expected['mean_abs']}")
        with atomic_path(errors_path, suffix=".npy") as tmp:
            np.save(tmp, err.astype(np.float32))
        payload["per_step_error"] = {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)),
                                     "count": int(err.size), "file": rel(errors_path)}
    return payload


def eval_one(b: Bench, config: Config, suite: str) -> None:
    model, ref = b.model_path(config), b.reference_of(config)
    command = eval_command(b, config, suite)
    inputs = {"model": sha256(model)} | ({"reference": sha256(ref)} if ref else {})
    key = stage_key(command, inputs)
    errors_path = b.build / "eval" / f"{config.name}.{suite}.npy"

    def make() -> dict:
        return _evaluate(b, config, suite, {"stage": "eval", "config": config.name, "suite": suite, "key": key,
                                            "command": command, "inputs_sha256": inputs}, errors_path)

    s = run_once(b, b.out / "eval" / config.name / f"{suite}.json", key, make,
                 artifacts=[errors_path] if ref else [], message=" ".join(command))
    if s is not None:
        log(f"  {config.name} {suite}: {s['successes']}/{s['episodes']} in {s['seconds']:.0f} s")


def _evaluable(b: Bench, config: Config) -> bool:
    if not b.built(config):
        log(f"eval: {config.name} has no model (compile failed or not run); skipped")
        return False
    ref = b.reference_of(config)
    if ref is not None and not ref.exists():
        log(f"eval: reference {ref} of {config.name} is missing; skipped")
        return False
    return True


def eval_cost(config: Config) -> int:
    """Relative cost of a config's evaluation: its denoising steps, twice for a quantized config,
    which also runs its fp32 reference on every chunk."""
    return (config.steps or 4) * (1 if config.kind == "fp32" else 2)


def eval_lanes(configs: list[Config], jobs: int) -> list[list[Config]]:
    """Configs split over ``jobs`` processes, costliest first onto the least-loaded lane."""
    lanes: list[list[Config]] = [[] for _ in range(jobs)]
    load = [0] * jobs
    for c in sorted(configs, key=lambda c: -eval_cost(c)):
        i = load.index(min(load))
        lanes[i].append(c)
        load[i] += eval_cost(c)
    return [lane for lane in lanes if lane]


def _eval_in_workers(b: Bench, configs: list[Config]) -> None:
    """--jobs N: N worker processes of bench.run (one ORT thread each), each evaluating its lane;
    the results are the same files a single process writes (same keys, same seeds)."""
    a = b.args
    common = ["--benchmark", a.benchmark, "--checkpoint", str(Path(a.checkpoint).resolve()), "--episodes", str(a.episodes),
              "--suites", ",".join(a.suites), "--configs", ",".join(c.name for c in b.configs),
              "--out", str(Path(a.out).resolve()), "--build", str(Path(a.build).resolve()),
              "--seed", str(a.seed), "--threads", str(a.threads), "--stages", "eval", "--jobs", "1"]
    common += ["--max-steps", str(a.max_steps)] if a.max_steps else []
    common += ["--resume"] if a.resume else []
    procs = [subprocess.Popen([sys.executable, "-m", "bench.run", *common, "--lane", ",".join(c.name for c in lane)],
                              cwd=REPO) for lane in eval_lanes(configs, a.jobs)]
    try:
        codes = [p.wait() for p in procs]
    finally:
        for p in procs:  # SIGTERM first: a worker logs it and its files are written atomically
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    failed = next((c for c in codes if c != 0), 0)
    if failed:
        log(f"eval: a worker failed (exit {failed}); rerun with --resume to continue")
        raise SystemExit(1)


def _eval_on_ray(b: Bench, configs: list[Config]) -> None:
    """--ray: every (config, suite) evaluation a Ray task of one core, costliest first; each task
    writes its result files as eval_one does in this process (same keys, same seeds)."""
    ray = fanout.start(b.args.ray, {"PYTHONPATH": str(REPO)})  # workers import bench/ from this checkout
    task = ray.remote(num_cpus=1)(eval_one)
    refs = [task.remote(b, c, s) for c in sorted(configs, key=lambda c: -eval_cost(c)) for s in b.args.suites]
    try:
        ray.get(refs)
    except ray.exceptions.RayTaskError as exc:
        log(f"eval: a Ray task failed ({str(exc).splitlines()[0]}); rerun with --resume to continue")
        raise SystemExit(1) from None


def run(b: Bench) -> None:
    lane = set(b.args.lane.split(",")) if b.args.lane else None
    configs = [c for c in b.configs if (lane is None or c.name in lane) and _evaluable(b, c)]
    if b.args.ray:
        _eval_on_ray(b, configs)
    elif b.args.jobs > 1:
        _eval_in_workers(b, configs)
    for config in configs:
        if b.args.jobs == 1 and not b.args.ray:
            for suite in b.args.suites:
                eval_one(b, config, suite)
        stage_report.pool_one(b, config)
        if "report" in b.args.stages and b.args.jobs == 1 and not b.args.ray:  # a readable partial report per config
            stage_report.run(b)
