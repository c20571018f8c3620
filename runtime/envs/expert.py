"""Scripted expert for the tabletop suites: solves every task from the true physics state.

For the first sub-goal that does not hold yet it runs the phases
  approach (at APPROACH_Z above the cube) -> descend -> grasp -> lift to CARRY_Z -> carry ->
  descend to the release height -> release -> retreat while the cube settles,
choosing the phase from the state alone (gripper pose, held cube, object poses), so it is
deterministic given the state and recovers from perturbations (a dropped cube is re-grasped).
Motion is a saturated proportional step toward the phase's way-point: the displacement is scaled
by its largest component so the gripper moves in a straight line at <= MAX_DELTA per step.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from . import SUITES, make_env, suite_instructions
from .tabletop import BIN_INNER_HALF, CUBE_HALF, MAX_DELTA, PLATE_RADIUS, PLATE_TOP, Subgoal, TabletopEnv

APPROACH_Z = 0.12  # gripper height when travelling empty (cube tops are at 0.06)
CARRY_Z = 0.17  # gripper height when carrying: the held cube clears the bin walls and other cubes
# Tolerances are a fraction of the grasp radius (3 cm), loose enough that noisy execution
# (demonstrations add up to ~1 cm of noise per step) does not dither around a way-point forever.
DESCEND_TOL = 0.015  # horizontal error below which the gripper descends (correcting xy on the way)
ACT_TOL = 0.01  # horizontal error below which it grasps / releases
Z_TOL = 0.008  # height error below which it grasps / releases
FAR = 0.03  # when lower than the travel height and farther than this, rise vertically first
BIN_FLOOR_TOP = 0.008


def _release_pos(env: TabletopEnv, g: Subgoal) -> np.ndarray:
    """Where the held cube's centre should be when it is let go (a little above its rest pose)."""
    if g.target == "plate":
        return env.object_pos("plate")[:2].tolist() + [PLATE_TOP + CUBE_HALF + 0.01]
    if g.target == "bin":
        return env.object_pos("bin")[:2].tolist() + [BIN_FLOOR_TOP + CUBE_HALF + 0.02]
    q = env.object_pos(g.target)
    return [q[0], q[1], q[2] + 2 * CUBE_HALF + 0.01]


def _at_target_xy(env: TabletopEnv, g: Subgoal) -> bool:
    p = env.object_pos(g.obj)
    if g.target == "plate":
        return np.linalg.norm(p[:2] - env.object_pos("plate")[:2]) < PLATE_RADIUS - 0.01
    if g.target == "bin":
        return bool(np.all(np.abs(p[:2] - env.object_pos("bin")[:2]) < BIN_INNER_HALF))
    return np.linalg.norm(p[:2] - env.object_pos(g.target)[:2]) < 0.035


def _step_toward(pos: np.ndarray, target, grip: float) -> np.ndarray:
    delta = (np.asarray(target, dtype=np.float64) - pos) / MAX_DELTA
    peak = np.max(np.abs(delta))
    if peak > 1.0:
        delta /= peak
    return np.array([*delta, grip], dtype=np.float32)


def _travel(pos: np.ndarray, dest_xy, height: float, grip: float) -> np.ndarray:
    """Go to `height` above dest_xy; when low and still far away, rise vertically first."""
    far = np.linalg.norm(np.asarray(dest_xy) - pos[:2]) > FAR
    if far and pos[2] < height - 0.01:
        return _step_toward(pos, [pos[0], pos[1], height], grip)
    return _step_toward(pos, [dest_xy[0], dest_xy[1], height], grip)


def _plan(env: TabletopEnv) -> np.ndarray:
    pos = env.gripper_pos()
    goal = next((g for g in env.subgoals if not env.subgoal_holds(g)), None)
    if goal is None:  # solved: back off upward with the gripper open
        return _step_toward(pos, [pos[0], pos[1], APPROACH_Z], -1.0)
    if env.holding is not None and env.holding != goal.obj:
        return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
    if env.holding == goal.obj:
        offset = env.object_pos(goal.obj) - pos  # the held cube's centre relative to the gripper
        dest = np.asarray(_release_pos(env, goal)) - offset
        err = np.linalg.norm(dest[:2] - pos[:2])
        if err > DESCEND_TOL:
            return _travel(pos, dest[:2], CARRY_Z, 1.0)
        if err > ACT_TOL or pos[2] > dest[2] + Z_TOL:
            return _step_toward(pos, dest, 1.0)
        return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)  # release
    # Not holding the cube of the current sub-goal.
    if _at_target_xy(env, goal) and env.object_speed(goal.obj) > 0.02:
        return _step_toward(pos, [pos[0], pos[1], APPROACH_Z], -1.0)  # let it settle
    cube = env.object_pos(goal.obj)
    err = np.linalg.norm(cube[:2] - pos[:2])
    if err > DESCEND_TOL:
        return _travel(pos, cube[:2], APPROACH_Z, -1.0)
    if err > ACT_TOL or pos[2] > cube[2] + Z_TOL:
        return _step_toward(pos, cube, -1.0)
    return np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)  # grasp


def expert_action(env, rng: np.random.Generator | None = None, noise: float = 0.1) -> np.ndarray:
    """The expert's action (dx, dy, dz, grip) for the env's current state.

    ``env`` may be wrapped (its ``unwrapped`` is used). With ``rng``, Gaussian noise of std
    ``noise`` is added to the motion components (never to grip) for exploration in
    demonstrations; the result is clipped to the action space.
    """
    action = _plan(env.unwrapped)
    if rng is not None and noise > 0:
        action[:3] += rng.normal(0.0, noise, 3).astype(np.float32)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def run_expert(env, action_of, seed: int, task: int, rng: np.random.Generator | None = None, noise: float = 0.0,
               max_steps: int | None = None) -> tuple[bool, int]:
    """One episode of ``task`` from ``seed`` driven by ``action_of(env, rng, noise)`` (this module's
    ``expert_action`` or Meta-World's, metaworld_expert.py): (success, steps)."""
    env.reset(seed=seed, options={"task": task})  # reset renders the first frame
    steps, done, info = 0, False, {}
    while not done and (max_steps is None or steps < max_steps):
        _, _, terminated, truncated, info = env.step(action_of(env, rng, noise))
        steps += 1
        done = terminated or truncated
    return bool(info.get("is_success", False)), steps


def main(argv=None) -> int:
    """`python -m qvla_compiler.runtime.envs.expert`: expert success, episode length and timing."""
    p = argparse.ArgumentParser(prog="python -m qvla_compiler.runtime.envs.expert",
                                description="Roll out the scripted expert; print success, steps and wall time per episode.")
    p.add_argument("--suite", choices=(*SUITES, "all"), default="all")
    p.add_argument("--episodes", type=int, default=20, help="per suite, tasks cycled")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.0, help="std of exploration noise on the motion")
    args = p.parse_args(argv)
    print(f"{'suite':<8} {'success':>8} {'steps mean/max':>15} {'s/episode':>10} {'ms/step':>8}")
    for suite in SUITES if args.suite == "all" else (args.suite,):
        env = make_env(suite)
        n_tasks = len(suite_instructions(suite))
        wins, lengths, start = 0, [], time.perf_counter()
        for i in range(args.episodes):
            rng = np.random.default_rng(args.seed + i) if args.noise > 0 else None
            ok, steps = run_expert(env, expert_action, args.seed + i, i % n_tasks, rng, args.noise)
            wins += ok
            lengths.append(steps)
        elapsed = time.perf_counter() - start
        print(f"{suite:<8} {wins:>4}/{args.episodes:<3} {np.mean(lengths):>8.1f}/{max(lengths):<6} "
              f"{elapsed / args.episodes:>10.3f} {1e3 * elapsed / sum(lengths):>8.2f}")
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
