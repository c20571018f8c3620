"""qvla/MetaWorldMT10-v0: the policy contract, seeded variations, Meta-World's success, the expert.

Everything but the first test needs the optional metaworld package and skips without it.
"""

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

from qvla_compiler.runtime import envs


def test_registered_without_importing_metaworld():
    code = ("import sys, gymnasium as gym, qvla_compiler.runtime.envs as e; "
            "assert e.MT10_ENV_ID in gym.registry and 'metaworld' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.fixture(scope="module")
def mt10():
    """The env module (building Meta-World's MT10 task list once, ~10 s, cached per process)."""
    pytest.importorskip("metaworld")
    from qvla_compiler.runtime.envs import metaworld_mt10
    metaworld_mt10.benchmark_variations(0)
    return metaworld_mt10


@pytest.fixture(scope="module")
def env(mt10):
    env = gym.make(envs.MT10_ENV_ID)
    yield env
    env.close()


def _rand_vec(task) -> np.ndarray:
    return pickle.loads(task.data)["rand_vec"]


def test_observation_contract(env, mt10):
    obs, info = env.reset(seed=12)  # task 2 (pick-place), variation 1
    assert set(obs) == {"image", "wrist", "state"} and env.observation_space.contains(obs)
    assert obs["image"].shape == obs["wrist"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (envs.STATE_DIM,) and obs["state"].dtype == np.float32
    assert env.action_space.shape == (envs.ACTION_DIM,)
    assert env.spec.max_episode_steps == env.unwrapped.metaworld_env.max_path_length == 500
    assert (info["task_id"], info["variation"], info["task_name"]) == (2, 1, "pick-place-v3")
    assert info["instruction"] == mt10.TASKS[2].instruction and not info["is_success"]
    instructions = [t.instruction for t in mt10.TASKS]
    assert len(set(instructions)) == 10 and all(len(t.split()) <= 20 for t in instructions)
    raw = env.unwrapped.metaworld_obs  # Meta-World's own vector: hand, gripper, objects, goal
    assert np.allclose(obs["state"][:3], raw[:3]) and np.isclose(obs["state"][7], raw[3])
    assert np.array_equal(obs["state"][3:7], np.zeros(4))  # at rest, grip command open
    # No object or goal state leaks: another variation moves puck and goal, not the state.
    other, _ = env.reset(seed=2)  # task 2, variation 0
    assert not np.allclose(raw[4:7], env.unwrapped.metaworld_obs[4:7])
    assert not np.allclose(raw[-3:], env.unwrapped.metaworld_obs[-3:])
    assert np.allclose(other["state"], obs["state"], atol=1e-6)
    assert not np.array_equal(other["image"], obs["image"])
    obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 1.0], np.float32))
    assert obs["state"][3] > 0 and obs["state"][6] == 1.0  # moving +x, grip closed


def test_gymnasium_checker(mt10):
    from gymnasium.utils.env_checker import check_env
    env = gym.make(envs.MT10_ENV_ID, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # state Box is unbounded by contract
        check_env(env.unwrapped)
    env.close()


def test_seed_gives_task_variation_and_same_first_observation(env, mt10):
    first, info = env.reset(seed=23)
    assert (info["task_id"], info["variation"]) == (3, 2)
    variations = mt10.benchmark_variations(0)["door-open-v3"]
    assert np.array_equal(env.unwrapped.metaworld_env._last_rand_vec, _rand_vec(variations[2]))
    for _ in range(5):
        env.step(env.action_space.sample())
    env.reset(seed=57)
    again, _ = env.reset(seed=23)
    fresh_env = gym.make(envs.MT10_ENV_ID)
    fresh, _ = fresh_env.reset(seed=23)
    fresh_env.close()
    for obs in (again, fresh):
        assert all(np.array_equal(first[k], obs[k]) for k in first)
    _, info = env.reset(seed=499)
    assert (info["task_id"], info["variation"]) == (9, 49)
    _, info = env.reset(seed=23, options={"task": 0, "variation": 7})
    assert (info["task_id"], info["variation"], info["task_name"]) == (0, 7, "reach-v3")
    with pytest.raises(ValueError, match="variation"):
        env.reset(seed=0, options={"variation": 50})
    with pytest.raises(ValueError, match="task"):
        env.reset(seed=0, options={"task": 10})


def test_sampled_variations_are_seeded_and_off_the_benchmark_list(mt10):
    env = gym.make(envs.MT10_ENV_ID, variations="sampled")
    vectors = []
    for seed in (4, 4, 14):
        _, info = env.reset(seed=seed)
        assert info["task_name"] == "drawer-open-v3" and info["variation"] is None
        vectors.append(env.unwrapped.metaworld_env._last_rand_vec.copy())
    env.close()
    assert np.array_equal(vectors[0], vectors[1]) and not np.array_equal(vectors[0], vectors[2])
    benchmark = [_rand_vec(t) for t in mt10.benchmark_variations(0)["drawer-open-v3"]]
    assert not any(np.allclose(vectors[0], b) for b in benchmark)


@pytest.mark.parametrize("task_id", range(10))
def test_expert_solves_each_task(env, mt10, task_id):
    from qvla_compiler.runtime.envs.metaworld_expert import run_expert
    for variation in range(3):  # stop at the first seeded variation solved within 200 steps
        solved, steps = run_expert(env, 10 * variation + task_id, task_id, max_steps=200)
        if solved:
            break
    assert solved and steps < 200


def test_success_is_metaworlds_own(env, mt10):
    """The same actions on a bare Meta-World env report success on the same step."""
    from qvla_compiler.runtime.envs.metaworld_expert import expert_action
    obs, info = env.reset(seed=1)  # push-v3, variation 0
    actions, flags = [], []
    while not info["is_success"] and len(actions) < 200:
        actions.append(expert_action(env))
        obs, _, terminated, _, info = env.step(actions[-1])
        assert terminated == info["is_success"] == bool(info["success"])
        flags.append(info["is_success"])
    assert flags[-1] and not any(flags[:-1])
    bare = mt10.MT10_V3["push-v3"]()
    bare.set_task(mt10.benchmark_variations(0)["push-v3"][0])
    bare.reset()
    bare_flags = [bool(bare.step(a)[4]["success"]) for a in actions]
    bare.close()
    assert bare_flags == flags


def test_without_metaworld_the_mt10_suite_is_one_line_naming_the_install(monkeypatch):
    from qvla_compiler.core.errors import QvlaInputError

    monkeypatch.setitem(sys.modules, "metaworld", None)  # import metaworld -> ImportError
    monkeypatch.delitem(sys.modules, "qvla_compiler.runtime.envs.metaworld_mt10", raising=False)
    with pytest.raises(QvlaInputError, match=r"suite 'mt10'.*pip install"):
        envs.suite_instructions("mt10")
    assert envs.suites_named("all") == envs.SUITES and envs.suites_named("mt10") == ("mt10",)


def test_mt10_demonstrations_record_the_expert_and_metaworld_goals(mt10):
    from qvla_compiler.models.demos import collect_suite

    data = collect_suite("mt10", 1, tasks=[0, 5])
    assert list(data["instructions"]) == ["reach the goal", "close the drawer"]
    assert set(data["suite"]) == {envs.STREAMS.index("mt10")} and set(data["task"]) == {0, 5}
    assert data["image"].shape[1:] == (64, 64, 3) and data["state"].shape[1] == 8 and data["goal_pos"].shape[1] == 6
    first = data["episode"] == 0  # reach: the goal (goal_pos[3:]) stays put over the episode
    assert np.ptp(data["goal_pos"][first, 3:], axis=0).max() < 1e-6 and np.isfinite(data["goal_pos"]).all()


def test_qvla_eval_and_calib_run_the_mt10_suite(mt10, tmp_path):
    from qvla_compiler.models import export as vla_export
    from qvla_compiler.models.train import vocabulary_for
    from qvla_compiler.runtime import calibrate, evaluate
    from test_model import random_model, tiny_config

    vocab = vocabulary_for([t.instruction for t in mt10.TASKS])
    vla_export.export_onnx(random_model(tiny_config(vocab_size=len(vocab), vocab=vocab)), tmp_path / "p.onnx")
    out = tmp_path / "eval.json"
    assert evaluate.main([str(tmp_path / "p.onnx"), "--suite", "mt10", "--episodes", "10", "--max-steps", "8",
                          "--threads", "1", "--no-progress", "--out", str(out)]) == 0
    import json

    result = json.loads(out.read_text())
    assert set(result["suites"]) == {"mt10"} and len(result["suites"]["mt10"]["tasks"]) == 10
    assert [r["task"] for r in result["episodes"]] == list(range(10))
    assert calibrate.main([str(tmp_path / "p.onnx"), "-o", str(tmp_path / "buf.npz"), "--suite", "mt10",
                           "--per-task", "1", "--samples", "12", "--max-steps", "8", "--no-progress"]) == 0
    with np.load(tmp_path / "buf.npz") as buf:
        assert buf["tokens"].shape[0] == 12 and 1 not in buf["tokens"]  # the policy's own words, no <unk>
