"""qvla tabletop task suites (gymnasium + MuJoCo), shaped like LIBERO's four suites.

Importing this package registers one gymnasium id per suite (string entry points, so MuJoCo is
only loaded when an env is made):

| suite | id | tasks | default step limit |
|---|---|---|---|
| spatial | qvla/TabletopSpatial-v0 | two identical cubes, picked by position | 120 |
| object | qvla/TabletopObject-v0 | one of four cubes, named by colour | 120 |
| goal | qvla/TabletopGoal-v0 | same scene, different goals | 120 |
| long | qvla/TabletopLong-v0 | two placements in sequence | 220 |

See tabletop.py for the shared scene, the action/observation spaces and the success predicate.

Meta-World's MT10 benchmark, ``qvla/MetaWorldMT10-v0`` (metaworld_mt10.py: ten tasks, 500 steps),
is registered too, by a string entry point: metaworld (the optional ``metaworld`` extra) is only
imported when that env is made. It is not in ``SUITES``, the suites every command loops over.
"""

from __future__ import annotations

import gymnasium as gym

from .tabletop import ACTION_DIM, IMAGE_SIZE, STATE_DIM

SUITES = ("spatial", "object", "goal", "long")

ENV_IDS = {
    "spatial": "qvla/TabletopSpatial-v0",
    "object": "qvla/TabletopObject-v0",
    "goal": "qvla/TabletopGoal-v0",
    "long": "qvla/TabletopLong-v0",
}
_ENTRY = {
    "spatial": "qvla_compiler.runtime.envs.spatial_v0:TabletopSpatialEnv",
    "object": "qvla_compiler.runtime.envs.object_v0:TabletopObjectEnv",
    "goal": "qvla_compiler.runtime.envs.goal_v0:TabletopGoalEnv",
    "long": "qvla_compiler.runtime.envs.long_v0:TabletopLongEnv",
}
MAX_EPISODE_STEPS = {"spatial": 120, "object": 120, "goal": 120, "long": 220}

for _suite, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_ENTRY[_suite], max_episode_steps=MAX_EPISODE_STEPS[_suite])

MT10_ENV_ID = "qvla/MetaWorldMT10-v0"
MT10_MAX_EPISODE_STEPS = 500  # Meta-World's max_path_length
if MT10_ENV_ID not in gym.registry:
    gym.register(id=MT10_ENV_ID, entry_point="qvla_compiler.runtime.envs.metaworld_mt10:MetaWorldMT10Env",
                 max_episode_steps=MT10_MAX_EPISODE_STEPS)


def _check_suite(suite: str) -> None:
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}")


def make_env(suite: str, task: int | None = None, **kwargs) -> gym.Env:
    """gymnasium.make the suite's env; ``task=None`` draws the task from the reset seed."""
    _check_suite(suite)
    return gym.make(ENV_IDS[suite], task=task, **kwargs)


def suite_env_class(suite: str):
    """The suite's env class (for its task list) without building a MuJoCo model."""
    _check_suite(suite)
    return gym.envs.registration.load_env_creator(_ENTRY[suite])


def suite_instructions(suite: str) -> list[str]:
    """One instruction per task of the suite; the index is the task id."""
    return [t.instruction for t in suite_env_class(suite).tasks]


__all__ = ["SUITES", "ENV_IDS", "MAX_EPISODE_STEPS", "MT10_ENV_ID", "MT10_MAX_EPISODE_STEPS",
           "STATE_DIM", "ACTION_DIM", "IMAGE_SIZE",
           "make_env", "suite_instructions", "suite_env_class"]
