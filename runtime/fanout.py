"""Episodes fanned out as Ray tasks (``qvla-eval --ray [ADDRESS]``; ``pip install -e .[ray]``).

An evaluation is a list of shards, each a run of consecutive episodes of one suite. Every episode
is fixed by (suite, seed, task) alone (runtime/evaluate.py's protocol: same seeds, same noise
streams), so a shard can run anywhere: one Ray task builds the policy (one ORT thread: a task is
one core) and the env, runs its episodes and returns their EpisodeResults. The caller puts the
results back in episode order and aggregates them exactly as the single-process loop does, so
the result is the same JSON up to the wall-clock fields (latencies, seconds).

``ADDRESS`` is a running cluster's (``ray start --head`` prints it); without one a local Ray
instance is started with a worker per core.

``ShardStore`` (``qvla-eval --keep-shards DIR``) keeps each finished shard's EpisodeResults on disk
under a key of everything that fixes its episodes, so a stopped 500-episode run, rerun with the
same command, runs only the shards it had not finished.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.runtime.policy import OnnxPolicy

LOCAL = "local"


@dataclass(frozen=True)
class PolicySpec:
    """What a worker needs to rebuild a policy: the file and how to run it."""

    path: str
    runtime: str = "onnxruntime"
    ov_precision: str = "f32"


@dataclass(frozen=True)
class Shard:
    suite: str
    indices: tuple[int, ...]  # episode i: seed S+i, task i mod n_tasks


def shards_of(suites, episodes: int, size: int) -> list[Shard]:
    """Every suite's episodes in runs of at most ``size``, suites in order."""
    return [Shard(s, tuple(range(start, min(start + size, episodes)))) for s in suites
            for start in range(0, episodes, size)]


def import_ray():
    try:
        import ray  # optional: the ray extra (qvla-eval --ray)
    except ImportError:
        raise QvlaInputError("--ray needs Ray: pip install -e '.[ray]'") from None
    return ray


def start(address: str | None, env_vars: dict[str, str] | None = None):
    """Connect to ``address`` (or start a local instance); returns the ray module. ``env_vars``
    reach every worker (e.g. a PYTHONPATH for modules outside the installed package)."""
    ray = import_ray()
    if not ray.is_initialized():
        # workers render offscreen like the driver; the env var must reach a cluster's nodes too
        env = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **(env_vars or {})}
        kwargs = {"address": address} if address and address != LOCAL else {"num_cpus": os.cpu_count()}
        ray.init(**kwargs, runtime_env={"env_vars": env}, include_dashboard=False, logging_level="ERROR",
                 log_to_driver=False)
    return ray


def _run_shard(spec: PolicySpec, reference: str | None, shard: Shard, seed: int, execute: int,
               max_steps: int | None):
    from qvla_compiler.runtime.evaluate import run_shard  # late: evaluate imports this module

    policy = OnnxPolicy(spec.path, threads=1, runtime=spec.runtime, ov_precision=spec.ov_precision)
    ref = OnnxPolicy(reference, threads=1) if reference else None
    return run_shard(policy, ref, shard.suite, shard.indices, seed, execute, max_steps)


def run_on_ray(address: str | None, spec: PolicySpec, reference: str | None, shards: list[Shard], seed: int,
               execute: int, max_steps: int | None, on_shard=None) -> list[list]:
    """Every shard's EpisodeResults, in the order of ``shards`` (``on_shard(shard, results)`` as
    each one finishes, for progress)."""
    ray = start(address)
    task = ray.remote(num_cpus=1)(_run_shard)
    pending = {task.remote(spec, reference, s, seed, execute, max_steps): k for k, s in enumerate(shards)}
    out: list[list | None] = [None] * len(shards)
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        k = pending.pop(done[0])
        out[k] = ray.get(done[0])
        if on_shard is not None:
            on_shard(shards[k], out[k])
    return out


class ShardStore:
    """Finished shards of one evaluation in a folder: ``<suite>.<first>-<last>.pkl`` each, holding
    the shard's EpisodeResults under ``key`` (the model and reference digests, seed, execute, max
    steps, runtime, threads, versions: whatever changes an episode). A file of another key is never
    read back; it is replaced when that shard is run again. The files are pickles this tool wrote:
    point --keep-shards only at a folder of your own."""

    def __init__(self, folder: str | os.PathLike, key: dict):
        self.folder = Path(folder)
        self.key = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()

    def path(self, shard: Shard) -> Path:
        return self.folder / f"{shard.suite}.{shard.indices[0]}-{shard.indices[-1]}.pkl"

    def load(self, shard: Shard) -> list | None:
        try:
            with open(self.path(shard), "rb") as f:
                saved = pickle.load(f)
        except Exception:  # noqa: BLE001 - a missing, truncated or foreign file is a shard to run again
            return None
        ok = isinstance(saved, dict) and saved.get("key") == self.key and len(saved.get("results", ())) == len(shard.indices)
        return saved["results"] if ok else None

    def save(self, shard: Shard, results: list) -> None:
        with atomic_path(self.path(shard)) as tmp:
            tmp.write_bytes(pickle.dumps({"key": self.key, "results": results}))
