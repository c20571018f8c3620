"""Scripted expert for qvla/MetaWorldMT10-v0: Meta-World's own per-task policies.

``metaworld.policies.ENV_POLICY_MAP`` has a hand-written policy for every task; each is a
stateless function of Meta-World's 39-d observation (hand, gripper, object and goal poses), which
the env keeps as privileged ``metaworld_obs``. Their actions are Meta-World's 4-d actions, which
are the env's action space unchanged (metaworld_mt10.py), so the expert only clips them to
[-1, 1] (the policies' proportional gains exceed it far from a way-point). Being closed-loop on
the true state, the expert recovers from perturbations by itself, which is what demonstrations
with noise or bursts (models/demos.py) need: ``expert_action(env, rng, noise)`` adds Gaussian
noise to the motion, never to the grip, as the tabletop expert does.

    python -m qvla_compiler.runtime.envs.metaworld_expert --episodes 5   # success, length, steps/s
    python -m qvla_compiler.runtime.envs.metaworld_expert --render-fps   # 64x64 frames/s
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
import warnings

import gymnasium as gym
import mujoco
import numpy as np
from metaworld.env_dict import MT10_V3
from metaworld.policies import ENV_POLICY_MAP

from qvla_compiler.core.atomic import write_json_atomic

from . import MT10_ENV_ID
from .expert import run_expert as _run_expert
from .metaworld_mt10 import TASKS, apply_render_speedups, benchmark_variations
from .tabletop import IMAGE_SIZE


@functools.lru_cache(maxsize=None)
def task_policy(env_name: str):
    """Meta-World's scripted policy for ``env_name`` (one instance: they keep no state)."""
    return ENV_POLICY_MAP[env_name]()


def expert_action(env, rng: np.random.Generator | None = None, noise: float = 0.1) -> np.ndarray:
    """The expert's action (dx, dy, dz, grip) for the env's current state.

    ``env`` may be wrapped (its ``unwrapped`` is used). With ``rng``, Gaussian noise of std
    ``noise`` is added to the motion components (never to grip); the result is clipped to the
    action space.
    """
    mt10 = env.unwrapped
    with warnings.catch_warnings():  # "Constant(s) may be too high": the clip below is the answer
        warnings.simplefilter("ignore", UserWarning)
        action = task_policy(TASKS[mt10.task_id].env_name).get_action(mt10.metaworld_obs)
    action = np.asarray(action, dtype=np.float32).copy()
    if rng is not None and noise > 0:
        action[:3] += rng.normal(0.0, noise, 3).astype(np.float32)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def run_expert(env, seed: int, task: int, max_steps: int | None = None) -> tuple[bool, int]:
    """One expert episode of ``task`` from ``seed``: (success, steps)."""
    return _run_expert(env, expert_action, seed, task, max_steps=max_steps)


def goal_positions(env) -> np.ndarray:
    """(6,) float32: the task's object position and its goal, from Meta-World's privileged
    39-d observation (hand 0:3, gripper 3, object 4:7, ..., goal 36:39); an auxiliary training
    target only (models/demos.py), never observed by the policy."""
    obs = env.unwrapped.metaworld_obs
    return np.concatenate([obs[4:7], obs[36:39]]).astype(np.float32)


def render_fps(env_name: str = "pick-place-v3", frames: int = 200, speedups: bool = True) -> float:
    """64x64 frames per second of one camera (corner) of a reset Meta-World env."""
    env = MT10_V3[env_name]()
    if speedups:
        apply_render_speedups(env.model)
    env.set_task(benchmark_variations()[env_name][0])
    env.reset()
    renderer = mujoco.Renderer(env.model, IMAGE_SIZE, IMAGE_SIZE)
    renderer.update_scene(env.data, camera="corner")
    renderer.render()  # the first frame creates the GL context
    start = time.perf_counter()
    for _ in range(frames):
        renderer.update_scene(env.data, camera="corner")
        renderer.render()
    fps = frames / (time.perf_counter() - start)
    renderer.close()
    env.close()
    return fps


def main(argv=None) -> int:
    """Print the expert's success and episode length per task, and the env's steps/s."""
    p = argparse.ArgumentParser(prog="python -m qvla_compiler.runtime.envs.metaworld_expert",
                                description="Roll out Meta-World's scripted experts in qvla/MetaWorldMT10-v0.")
    p.add_argument("--episodes", type=int, default=5, help="per task: seeds 10*v + task, v = 0..N-1 (variation v)")
    p.add_argument("--max-steps", type=int, default=None, help="step cap per episode (default: the env's 500)")
    p.add_argument("--render-fps", action="store_true", help="only measure 64x64 render fps with/without speedups")
    p.add_argument("--out", default=None, help="also write the per-task results (and the mujoco version) as JSON")
    args = p.parse_args(argv)
    if args.render_fps:
        for speedups in (False, True):
            print(f"render 64x64 corner, speedups {'on ' if speedups else 'off'}: "
                  f"{render_fps(speedups=speedups, frames=100 if speedups else 30):.0f} fps")
        return 0
    benchmark_variations()  # Meta-World's task list, built once (~10 s), outside the timing
    env = gym.make(MT10_ENV_ID)
    print(f"{'task':<24} {'success':>8} {'steps mean/max':>15} {'steps/s':>8}  (steps/s: resets included)")
    rows = []
    for task_id, task in enumerate(TASKS):
        wins, lengths, start = 0, [], time.perf_counter()
        for v in range(args.episodes):
            ok, steps = run_expert(env, 10 * v + task_id, task_id, args.max_steps)
            wins += ok
            lengths.append(steps)
        rate = sum(lengths) / (time.perf_counter() - start)  # resets included
        print(f"{task.env_name:<24} {wins:>4}/{args.episodes:<3} {np.mean(lengths):>8.1f}/{max(lengths):<6} "
              f"{rate:>8.0f}")
        rows.append({"task": task.env_name, "successes": wins, "episodes": args.episodes, "steps": lengths})
    env.close()
    if args.out:
        write_json_atomic(args.out, {"command": ["python", "-m", "qvla_compiler.runtime.envs.metaworld_expert",
                                                 *(sys.argv[1:] if argv is None else argv)],
                                     "mujoco": mujoco.__version__, "tasks": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
