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

Meta-World's MT10 benchmark is the optional suite ``mt10`` (``qvla/MetaWorldMT10-v0``,
metaworld_mt10.py: ten tasks, 500 steps), registered by a string entry point too: metaworld (the
optional ``metaworld`` extra) is only imported when that env is made or its tasks are listed. It is
not in ``SUITES``, the bundled policy's suites that "all" means; every command takes it by name.
"""

from __future__ import annotations

import gymnasium as gym

from qvla_compiler.core.errors import QvlaInputError

from .tabletop import ACTION_DIM, IMAGE_SIZE, STATE_DIM

SUITES = ("spatial", "object", "goal", "long")  # the bundled policy's suites: what "all" means
OPTIONAL_SUITES = ("mt10",)  # public benchmarks with an optional dependency, named explicitly
# a suite's index is its noise stream (runtime/policy.chunk_noise): fixed, new suites go last
STREAMS = (*SUITES, *OPTIONAL_SUITES)
SUITE_CHOICES = (*STREAMS, "all")  # the --suite choices of every command

MT10_ENV_ID = "qvla/MetaWorldMT10-v0"
MT10_MAX_EPISODE_STEPS = 500  # Meta-World's max_path_length
ENV_IDS = {
    "spatial": "qvla/TabletopSpatial-v0",
    "object": "qvla/TabletopObject-v0",
    "goal": "qvla/TabletopGoal-v0",
    "long": "qvla/TabletopLong-v0",
    "mt10": MT10_ENV_ID,
}
_ENTRY = {
    "spatial": "qvla_compiler.runtime.envs.spatial_v0:TabletopSpatialEnv",
    "object": "qvla_compiler.runtime.envs.object_v0:TabletopObjectEnv",
    "goal": "qvla_compiler.runtime.envs.goal_v0:TabletopGoalEnv",
    "long": "qvla_compiler.runtime.envs.long_v0:TabletopLongEnv",
    "mt10": "qvla_compiler.runtime.envs.metaworld_mt10:MetaWorldMT10Env",
}
MAX_EPISODE_STEPS = {"spatial": 120, "object": 120, "goal": 120, "long": 220, "mt10": MT10_MAX_EPISODE_STEPS}

for _suite, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_ENTRY[_suite], max_episode_steps=MAX_EPISODE_STEPS[_suite])


def suites_named(value: str) -> tuple[str, ...]:
    """The suites a --suite value names: "all" = the bundled suites, else the one suite."""
    if value == "all":
        return SUITES
    _check_suite(value)
    return (value,)


def _check_suite(suite: str) -> None:
    if suite not in STREAMS:
        raise ValueError(f"unknown suite {suite!r}; expected one of {', '.join(STREAMS)}")


def make_env(suite: str, task: int | None = None, **kwargs) -> gym.Env:
    """gymnasium.make the suite's env; ``task=None`` draws the task from the reset seed."""
    suite_env_class(suite)  # a missing optional dependency is reported as such, before gym wraps it
    return gym.make(ENV_IDS[suite], task=task, **kwargs)


def suite_env_class(suite: str):
    """The suite's env class (for its task list) without building a MuJoCo model."""
    _check_suite(suite)
    try:
        return gym.envs.registration.load_env_creator(_ENTRY[suite])
    except ImportError as exc:  # an optional suite without its dependency: the one line saying so
        raise QvlaInputError(f"suite {suite!r}: {exc}") from None


def suite_instructions(suite: str) -> list[str]:
    """One instruction per task of the suite; the index is the task id."""
    return [t.instruction for t in suite_env_class(suite).tasks]


__all__ = ["SUITES", "OPTIONAL_SUITES", "STREAMS", "SUITE_CHOICES", "ENV_IDS", "MAX_EPISODE_STEPS", "MT10_ENV_ID", "MT10_MAX_EPISODE_STEPS",
           "STATE_DIM", "ACTION_DIM", "IMAGE_SIZE",
           "make_env", "suites_named", "suite_instructions", "suite_env_class"]
