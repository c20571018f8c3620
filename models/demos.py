"""Demonstrations for the bundled policy: scripted-expert rollouts over all four suites (and,
with ``--suites mt10``, over Meta-World's MT10 with its own experts, metaworld_expert.py).

Every step records the observation (front + wrist image uint8, state), the instruction and the
expert's clean action for that state. Episodes use training seeds (>= 1_000_000, never used for
evaluation) and one of three execution modes, so the dataset also covers recovery states:
- ``clean``: the expert's action is executed;
- ``noisy``: Gaussian noise (std drawn per episode) is added to the executed motion;
- ``burst``: one or two short bursts of a random constant motion (sometimes with the gripper
  opened, which drops a held cube) interrupt the expert. Burst steps are recorded but marked
  untrainable; the expert's recovery afterwards is the interesting part.
Only successful episodes are kept. The label for step i is always the clean expert action, and
the training chunk for step i is labels[i : i + H] (padded at the episode end, see train.py).
MT10 episodes draw their object and goal positions from each task's random reset space
(``variations="sampled"``), never one of the benchmark's 50 evaluated variations.

    python -m qvla_compiler.models.demos -o data/demos --episodes-per-task 150
    python -m qvla_compiler.models.demos -o data/demos --episodes-per-task 30 \
        --policy runs/vla/policy.pt --seed-offset 5000 --tag _dagger1
    python -m qvla_compiler.models.demos -o data/mt10 --suites mt10 --episodes-per-task 100
"""

from __future__ import annotations

import argparse
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from qvla_compiler.core.atomic import save_npz_atomic
from qvla_compiler.runtime.envs import STREAMS, SUITES, make_env, suite_instructions
from qvla_compiler.runtime.envs.expert import expert_action as tabletop_expert_action

TRAIN_SEED_BASE = 1_000_000
MODES = ("clean", "noisy", "burst")
MODE_PROBS = (0.4, 0.3, 0.3)


def _burst_schedule(rng: np.random.Generator, horizon: int) -> dict[int, np.ndarray]:
    """step -> perturbing action for one or two bursts of 3-10 steps."""
    plan: dict[int, np.ndarray] = {}
    for _ in range(int(rng.integers(1, 3))):
        start = int(rng.integers(0, max(horizon, 2)))
        length = int(rng.integers(3, 11))
        direction = rng.normal(size=3)
        direction *= rng.uniform(0.4, 1.0) / (np.abs(direction).max() + 1e-9)
        drop = rng.random() < 0.25
        for k in range(start, start + length):
            plan[k] = np.array([*direction, -1.0 if drop else np.nan], dtype=np.float32)
    return plan


def rollout(env, expert_action, seed: int, mode: str, perturber=None,
            burst_window: int = 40, goal_positions=None) -> dict | None:
    """One episode; returns per-step arrays, or None if the task was not solved.

    ``perturber(obs, instruction) -> action`` optionally replaces the random bursts by another
    controller (e.g. a policy for DAgger-style takeover): it drives until a random switch step.
    ``goal_positions(env)``: the auxiliary target recorded per step (default: the tabletop's).
    """
    goal_positions = goal_positions or tabletop_goal_positions
    rng = np.random.default_rng(seed + 7)
    obs, info = env.reset(seed=seed)
    if hasattr(perturber, "reset"):
        perturber.reset()
    instruction = info["instruction"]
    noise_std = rng.uniform(0.1, 0.4) if mode == "noisy" else 0.0
    bursts = _burst_schedule(rng, burst_window) if mode == "burst" else {}
    switch = int(rng.integers(4, burst_window + 5)) if perturber is not None else 0
    rec = {k: [] for k in ("image", "wrist", "state", "action", "trainable", "goal_pos")}
    done = False
    t = 0
    while not done:
        label = expert_action(env)
        act = label.copy()
        trainable = True
        if t < switch:
            act = np.asarray(perturber(obs, instruction), dtype=np.float32)
            trainable = False
        elif t in bursts:
            b = bursts[t]
            act[:3] = b[:3]
            if not np.isnan(b[3]):
                act[3] = b[3]
            trainable = False
        elif noise_std > 0:
            act[:3] += rng.normal(0.0, noise_std, 3).astype(np.float32)
        rec["image"].append(obs["image"])
        rec["wrist"].append(obs["wrist"])
        rec["state"].append(obs["state"])
        rec["action"].append(label)
        rec["trainable"].append(trainable)
        rec["goal_pos"].append(goal_positions(env.unwrapped))
        obs, _, terminated, truncated, info = env.step(np.clip(act, -1.0, 1.0))
        done = terminated or truncated
        t += 1
    if not info["is_success"]:
        return None
    out = {k: np.asarray(v) for k, v in rec.items()}
    out["instruction"] = instruction
    out["task_id"] = int(info["task_id"])
    return out


def tabletop_goal_positions(env) -> np.ndarray:
    """(6,) float32: the current sub-goal's cube centre and its destination (plate, bin or cube).

    Privileged information (not in the observation), recorded only as an auxiliary training target.
    """
    goal = next((g for g in env.subgoals if not env.subgoal_holds(g)), env.subgoals[-1])
    return np.concatenate([env.object_pos(goal.obj), env.object_pos(goal.target)]).astype(np.float32)


def suite_expert(suite: str):
    """(expert_action(env), goal_positions(env), env kwargs) of a suite's scripted expert."""
    if suite == "mt10":
        # optional: metaworld (the metaworld extra)
        from qvla_compiler.runtime.envs.metaworld_expert import expert_action, goal_positions

        return expert_action, goal_positions, {"variations": "sampled"}
    return tabletop_expert_action, tabletop_goal_positions, {}


def collect_suite(suite: str, episodes_per_task: int, seed_offset: int = 0,
                  policy_checkpoint: str | None = None, tasks=None) -> dict[str, np.ndarray]:
    """Roll out the expert over every task of ``suite`` (or those in ``tasks``); returns
    concatenated step arrays. Without a policy an episode depends only on (suite, task, attempt),
    so collecting the tasks apart and merging them (``merge``) gives the same data.

    With ``policy_checkpoint`` every episode starts under that policy and the expert takes over
    at a random step (DAgger-lite: the expert's recovery from the policy's own states).
    """
    expert_action, goal_positions, env_kwargs = suite_expert(suite)

    perturber = None
    if policy_checkpoint:
        # optional: torch only for --policy; the expert rollouts (and their worker processes) run without it
        import torch

        from .rollout import TorchPolicy
        from .vla import load_checkpoint
        torch.set_num_threads(1)
        perturber = TorchPolicy(load_checkpoint(policy_checkpoint), seed=seed_offset)

    suite_idx = STREAMS.index(suite)
    n_tasks = len(suite_instructions(suite))
    steps: dict[str, list] = {k: [] for k in ("image", "wrist", "state", "action", "trainable",
                                              "goal_pos", "episode", "step", "task", "suite")}
    instructions: list[str] = []
    failed = 0
    episode = 0
    for task in range(n_tasks) if tasks is None else tasks:
        env = make_env(suite, task=task, **env_kwargs)
        i = 0
        attempts = 0
        while i < episodes_per_task and attempts < 3 * episodes_per_task:
            seed = TRAIN_SEED_BASE + seed_offset + suite_idx * 100_000 + task * 10_000 + attempts
            mode_rng = np.random.default_rng(seed)
            mode = MODES[int(mode_rng.choice(len(MODES), p=MODE_PROBS))] if perturber is None else "clean"
            attempts += 1
            ep = rollout(env, expert_action, seed, mode, perturber=perturber,
                         burst_window={"long": 70, "mt10": 100}.get(suite, 35), goal_positions=goal_positions)
            if ep is None:
                failed += 1
                continue
            n = len(ep["action"])
            for k in ("image", "wrist", "state", "action", "trainable", "goal_pos"):
                steps[k].append(ep[k])
            steps["episode"].append(np.full(n, episode, np.int32))
            steps["step"].append(np.arange(n, dtype=np.int32))
            steps["task"].append(np.full(n, task, np.int16))
            steps["suite"].append(np.full(n, suite_idx, np.int16))
            instructions.append(ep["instruction"])
            episode += 1
            i += 1
        env.close()
    out = {k: np.concatenate(v) for k, v in steps.items()}
    out["instructions"] = np.asarray(instructions)  # per episode
    out["failed"] = np.asarray(failed)
    return out


def merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One suite's data from parts collected apart (in task order), episodes renumbered."""
    out, offset = {}, 0
    episodes = []
    for part in parts:
        episodes.append(part["episode"] + offset)
        offset += len(part["instructions"])
    for k in parts[0]:
        if k == "episode":
            out[k] = np.concatenate(episodes)
        elif k == "failed":
            out[k] = np.asarray(sum(int(p[k]) for p in parts))
        else:
            out[k] = np.concatenate([p[k] for p in parts])
    return out


def _part_path(out_dir, suite: str, tag: str, task: int) -> Path:
    """Where one (suite, task) job keeps its data until the suite's file is written: a run killed
    part-way keeps the tasks it finished, and the same command collects only the others."""
    return Path(out_dir) / "parts" / f"{suite}{tag}.task{task}.npz"


def _job(args):
    suite, task, n, offset, policy, part = args
    t0 = time.time()
    data = collect_suite(suite, n, offset, policy, tasks=[task])
    save_npz_atomic(part, data)
    return suite, task, time.time() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Collect scripted-expert demonstrations (one npz per suite).")
    p.add_argument("-o", "--out", default="data/demos", help="output folder (default: %(default)s)")
    p.add_argument("--episodes-per-task", type=int, default=150,
                   help="successful episodes kept per task (default: %(default)s)")
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(STREAMS),
                   help="mt10 = Meta-World's MT10 (the metaworld extra) (default: the four tabletop suites)")
    p.add_argument("--seed-offset", type=int, default=0, help="added to the training seeds, >= 0 (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="processes, one (suite, task) job each (default: %(default)s)")
    p.add_argument("--policy", default=None,
                   help="checkpoint that drives each episode until the expert takes over, DAgger-lite (default: none)")
    p.add_argument("--tag", default="", help="suffix of the output file names, <suite><tag>.npz (default: none)")
    args = p.parse_args(argv)
    if args.seed_offset < 0:
        p.error("--seed-offset must be >= 0 (training seeds start at 1_000_000)")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    # one job per (suite, task): MT10's ten tasks spread over the workers too
    n_tasks = {s: len(suite_instructions(s)) for s in args.suites}
    part = {(s, t): _part_path(args.out, s, args.tag, t) for s in args.suites for t in range(n_tasks[s])}
    jobs = [(s, t, args.episodes_per_task, args.seed_offset, args.policy, part[s, t]) for (s, t) in part
            if not part[s, t].exists()]
    if len(jobs) < len(part):
        print(f"{len(part) - len(jobs)} of {len(part)} (suite, task) parts already collected; "
              f"delete {Path(args.out) / 'parts'} to redo them", flush=True)
    with Pool(max(1, min(args.workers, len(jobs)))) as pool:
        for suite, task, dt in pool.imap_unordered(_job, jobs):
            print(f"{suite} task {task}: {dt:.0f} s", flush=True)
    for s in args.suites:
        files = [part[s, t] for t in range(n_tasks[s])]
        merged = merge([dict(np.load(f)) for f in files])
        save_npz_atomic(Path(args.out) / f"{s}{args.tag}.npz", merged)
        for f in files:
            f.unlink()
        if not any(files[0].parent.iterdir()):
            files[0].parent.rmdir()
        print(f"{s}: {len(merged['instructions'])} episodes, {len(merged['action'])} steps, "
              f"{int(merged['failed'])} failed", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
