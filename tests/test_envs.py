"""Tabletop suites: gymnasium API conformance, the scripted expert, and that language matters."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from qvla_compiler.runtime import envs
from qvla_compiler.runtime.envs import SUITES, make_env, suite_instructions
from qvla_compiler.runtime.envs.expert import expert_action


def _rollout(env, policy, seed, max_steps=None):
    obs, info = env.reset(seed=seed)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(env, obs))
        steps += 1
        if terminated or truncated or (max_steps and steps >= max_steps):
            return info["is_success"], steps


@pytest.mark.parametrize("suite", SUITES)
def test_env_checker(suite):
    env = make_env(suite, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # state Box is unbounded by contract
        check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("suite", SUITES)
def test_spaces_and_instruction(suite):
    env = make_env(suite)
    obs, info = env.reset(seed=0)
    assert env.observation_space["image"].shape == (64, 64, 3)
    assert obs["image"].dtype == np.uint8 and obs["wrist"].shape == (64, 64, 3)
    assert obs["state"].shape == (envs.STATE_DIM,) and obs["state"].dtype == np.float32
    assert env.action_space.shape == (envs.ACTION_DIM,)
    assert info["instruction"] == env.unwrapped.instruction
    instructions = suite_instructions(suite)
    assert len(instructions) >= 4 and len(set(instructions)) == len(instructions)
    assert info["instruction"] in instructions
    # the registered id goes through gymnasium.make too, with the contract's keyword arguments
    env2 = gym.make(envs.ENV_IDS[suite], task=1, max_episode_steps=7)
    _, info2 = env2.reset(seed=0)
    assert info2["instruction"] == instructions[1]
    assert _rollout(env2, lambda e, o: np.zeros(4, np.float32), 0) == (False, 7)
    with pytest.raises(ValueError, match="task"):
        make_env(suite, task=len(instructions))


def test_seed_determines_scene_and_task():
    env = make_env("object")
    a, info_a = env.reset(seed=5)
    b, info_b = env.reset(seed=5)
    assert np.array_equal(a["image"], b["image"]) and info_a["task_id"] == info_b["task_id"]
    c, _ = env.reset(seed=6)
    assert not np.array_equal(a["image"], c["image"])
    tasks = {env.reset(seed=s)[1]["task_id"] for s in range(30)}
    assert tasks == set(range(len(suite_instructions("object"))))
    # the scene does not depend on the task: only the instruction tells the tasks apart
    d, info_d = env.reset(seed=5, options={"task": (info_a["task_id"] + 1) % 4})
    assert np.array_equal(a["image"], d["image"]) and info_d["instruction"] != info_a["instruction"]
    with pytest.raises(ValueError, match="task"):
        env.reset(seed=5, options={"task": 4})


@pytest.mark.parametrize("suite", SUITES)
def test_expert_solves_and_idle_fails(suite):
    env = make_env(suite)
    results = [_rollout(env, lambda e, o: expert_action(e), seed) for seed in range(10)]
    assert sum(ok for ok, _ in results) >= 10 * 0.95
    lengths = [n for ok, n in results if ok]
    assert max(lengths) < envs.MAX_EPISODE_STEPS[suite]
    # exploration noise does not break it (the expert re-plans from the state each step)
    rng = np.random.default_rng(0)
    noisy = [_rollout(env, lambda e, o: expert_action(e, rng, noise=0.3), seed)[0] for seed in range(4)]
    assert sum(noisy) >= 3
    idle = [_rollout(env, lambda e, o: np.zeros(4, np.float32), seed, max_steps=40)[0] for seed in range(2)]
    assert not any(idle)


@pytest.mark.parametrize("suite", SUITES)
def test_instruction_is_needed(suite):
    """Solving another task of the suite in the same scene does not solve this one."""
    n_tasks = len(suite_instructions(suite))
    wrong = 0
    for seed in range(n_tasks):
        task = seed % n_tasks
        other = (task + 1) % n_tasks
        env = make_env(suite, task=task)
        env.reset(seed=seed)
        u = env.unwrapped
        true_goals = u.subgoals
        other_goals = tuple(u.tasks[other].subgoals(u.layout))
        for _ in range(envs.MAX_EPISODE_STEPS[suite]):
            u.subgoals = other_goals
            action = expert_action(u)
            u.subgoals = true_goals
            *_, terminated, truncated, info = env.step(action)
            if terminated or truncated or all(u.subgoal_holds(g) for g in other_goals):
                break
        wrong += not info["is_success"]
    assert wrong == n_tasks
