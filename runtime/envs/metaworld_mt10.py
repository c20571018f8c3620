"""qvla/MetaWorldMT10-v0: Meta-World's MT10 benchmark as one qvla suite, under the policy contract.

A public benchmark beside the bundled tabletop suites: the ten MT10 tasks of Meta-World 3.1.1
(`pip install --no-deps metaworld==3.1.1`, see *MuJoCo version* below), observed the way the
bundled policy observes the tabletop (runtime/contract.py): two 64x64 cameras, the robot's own
state, an instruction. This module imports metaworld; runtime/envs/__init__.py registers the id
with a string entry point, so the project imports without metaworld.

## Description
A Sawyer arm on a table, moved by a mocap weld on its hand, with a two-finger gripper. One episode
is one (task, variation): the task picks Meta-World's env and the instruction, the variation the
object and goal positions.

| task | Meta-World env | instruction |
|---|---|---|
| 0 | reach-v3 | reach the goal |
| 1 | push-v3 | push the puck to the goal |
| 2 | pick-place-v3 | pick up the puck and place it at the goal |
| 3 | door-open-v3 | open the door |
| 4 | drawer-open-v3 | open the drawer |
| 5 | drawer-close-v3 | close the drawer |
| 6 | button-press-topdown-v3 | press the button from the top |
| 7 | peg-insert-side-v3 | insert the peg into the hole from the side |
| 8 | window-open-v3 | open the window |
| 9 | window-close-v3 | close the window |

## Action Space
`Box(-1, 1, (4,), float32)` = (dx, dy, dz, grip), the bundled policy's action space, handed to
Meta-World unchanged after clipping to [-1, 1]: the mocap target of the hand moves by
0.01 m per unit of dx/dy/dz per step (Meta-World's `action_scale`, clipped to the task's mocap
box), and grip is the effort of the two finger actuators (> 0 closes, as in the tabletop suites).
One step is one Meta-World step: 5 physics steps of 2.5 ms (80 Hz).

## Observation Space
`Dict(image=Box(0, 255, (64, 64, 3), uint8), wrist=Box(0, 255, (64, 64, 3), uint8),
state=Box(-inf, inf, (8,), float32))`: `image` is the first camera of `cameras` (default
`corner`), `wrist` the second (default `gripperPOV`, on the hand), both flipped vertically
(Meta-World defines its cameras upside down). state = [hand x, y, z (world frame, m),
hand velocity (m/s, over the last step), grip command closed (0/1), gripper opening (finger
distance / 0.1 m, clipped to [0, 1])]. No object or goal position is observed: Meta-World's own
39-d vector, which carries them, is kept for the scripted expert only (`metaworld_obs`).
`info["instruction"]` holds the task's instruction.

## Rewards
Meta-World's own shaped reward (0 to 10, its v2 reward functions).

## Starting State
seed s -> task s mod 10 and variation floor(s / 10) mod 50, so seeds 0..499 are the 500
(task, variation) pairs, and qvla-eval's protocol (episode i: seed S+i, task i mod 10) gives each
task distinct variations. `task=` or `reset(options={"task": k})` fix the task,
`options={"variation": v}` the variation; without a seed both are drawn from the env's RNG.
Variation v is entry v of the task's list in `metaworld.MT10(seed=benchmark_seed).train_tasks`
(MT10 has no test list): Meta-World's own seeded object/goal positions, the same on every
machine. With `variations="sampled"` the positions are drawn instead from the task's random reset
space by the seed (Meta-World's `seeded_rand_vec`), almost surely never a benchmark variation:
for demonstrations that must not see the evaluation scenes. Meta-World's reset then moves the
hand to its start over 50 control steps.

## Success
Meta-World's `info["success"]` of the step (its task-specific test, e.g. pick-place's puck within
7 cm of the goal), as `info["is_success"]` (bool) and `info["success"]` (Meta-World's value).

## Episode End
### Termination
On success (the first step Meta-World reports it, as its `terminate_on_success` evaluation does).
### Truncation
After `max_episode_steps` steps, default 500 = Meta-World's `max_path_length`, through gymnasium's
TimeLimit; a shorter cap is a `gym.make(..., max_episode_steps=N)` argument.

## Arguments
`task` (None or 0-9), `render_mode` (None or "rgb_array"), `cameras` (two of Meta-World's camera
names: corner, corner2, corner3, corner4, topview, behindGripper, gripperPOV), `benchmark_seed`
(0), `variations` ("benchmark" or "sampled").

## Rendering
With `render_images = False` a step skips both renders and returns the previous frames (the
evaluation loop sets it for the steps whose observation no policy reads; rendering never touches
the physics).
Each task's model is rendered with `vis.quality.shadowsize = 0`, `vis.quality.offsamples = 0`
and `mat_reflectance[:] = 0`: shadows, multisampling and reflections carry nothing a 64x64 policy
needs and are most of a frame's cost on software EGL (`python -m
qvla_compiler.runtime.envs.metaworld_expert --render-fps` measures it; the figures:
docs/design-notes.md, *Meta-World MT10 and rendering*).

## MuJoCo version
metaworld 3.1.1 pins mujoco==3.3.0; it runs under the project's mujoco 4.x with one change, made
here at import: Meta-World's `reset_mocap_welds` writes its 11-value `eq_data` rows zero-padded to
the row length (field 11 = 0 keeps the pose as written, MuJoCo 3.3's meaning). Why:
docs/design-notes.md, *Meta-World MT10 and rendering*.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless chosen otherwise

import gymnasium as gym
import mujoco
import numpy as np

try:
    import metaworld
    from metaworld.env_dict import MT10_V3
    from metaworld.sawyer_xyz_env import SawyerMocapBase
except ImportError as exc:  # pragma: no cover - exercised only without the optional dependency
    raise ImportError(
        "qvla/MetaWorldMT10-v0 needs Meta-World: pip install -e '.[sim,metaworld]' && "
        "pip install --no-deps metaworld==3.1.1 (see pyproject.toml)"
    ) from exc

from .frames import ReusableFrames
from .tabletop import ACTION_DIM, IMAGE_SIZE, contract_spaces


@dataclass(frozen=True)
class MT10Task:
    env_name: str  # Meta-World's name, the key of metaworld.MT10().train_classes
    instruction: str


TASKS = (
    MT10Task("reach-v3", "reach the goal"),
    MT10Task("push-v3", "push the puck to the goal"),
    MT10Task("pick-place-v3", "pick up the puck and place it at the goal"),
    MT10Task("door-open-v3", "open the door"),
    MT10Task("drawer-open-v3", "open the drawer"),
    MT10Task("drawer-close-v3", "close the drawer"),
    MT10Task("button-press-topdown-v3", "press the button from the top"),
    MT10Task("peg-insert-side-v3", "insert the peg into the hole from the side"),
    MT10Task("window-open-v3", "open the window"),
    MT10Task("window-close-v3", "close the window"),
)
N_TASKS = len(TASKS)
N_VARIATIONS = 50  # Meta-World's _N_GOALS: seeded variations per task in a benchmark's task list
DEFAULT_CAMERAS = ("corner", "gripperPOV")
VARIATION_MODES = ("benchmark", "sampled")
GRIPPER_OPENING = 3  # index of the gripper opening in Meta-World's observation vector


# Meta-World's weld row in MuJoCo 3.3's 11-field layout: anchor (3), relative position (3),
# relative quaternion (4), torquescale.
_METAWORLD_WELD_ROW = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)


def _reset_mocap_welds(self) -> None:
    """Meta-World's reset_mocap_welds for any mjNEQDATA: its 11 values, zero-padded."""
    model = self.model
    if model.nmocap == 0:
        return
    row = np.zeros(model.eq_data.shape[1])
    row[:len(_METAWORLD_WELD_ROW)] = _METAWORLD_WELD_ROW
    for i in np.flatnonzero(model.eq_type == mujoco.mjtEq.mjEQ_WELD):
        model.eq_data[i] = row


SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


@functools.lru_cache(maxsize=4)
def benchmark_variations(benchmark_seed: int = 0) -> dict[str, tuple]:
    """Meta-World env name -> its N_VARIATIONS tasks of MT10(seed=benchmark_seed).train_tasks.

    Building the benchmark resets every task 50 times (~10 s); it is done once per process and seed.
    """
    benchmark = metaworld.MT10(seed=benchmark_seed)
    return {t.env_name: tuple(v for v in benchmark.train_tasks if v.env_name == t.env_name) for t in TASKS}


def apply_render_speedups(model: mujoco.MjModel) -> None:
    """Turn off what makes software rendering slow: shadows, multisampling, reflections."""
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.mat_reflectance[:] = 0.0


class MetaWorldMT10Env(ReusableFrames, gym.Env):
    """The ten MT10 tasks behind the tabletop suites' observation contract (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}
    suite = "mt10"
    tasks = TASKS

    def __init__(self, task: int | None = None, render_mode: str | None = None,
                 cameras: tuple[str, str] = DEFAULT_CAMERAS, benchmark_seed: int = 0,
                 variations: str = "benchmark"):
        if task is not None and not 0 <= int(task) < N_TASKS:
            raise ValueError(f"task must be in [0, {N_TASKS}) for suite 'mt10', got {task}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        if len(cameras) != 2:
            raise ValueError(f"cameras must name two cameras (image, wrist), got {cameras!r}")
        if variations not in VARIATION_MODES:
            raise ValueError(f"variations must be one of {VARIATION_MODES}, got {variations!r}")
        self.fixed_task = None if task is None else int(task)
        self.render_mode = render_mode
        self.cameras = tuple(cameras)
        self.benchmark_seed = int(benchmark_seed)
        self.variations = variations
        self.action_space, self.observation_space = contract_spaces()
        self._task_envs: dict[str, object] = {}  # Meta-World env per task, made on first use
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._env = None  # the current episode's Meta-World env
        self.task_id, self.variation, self.instruction = 0, None, ""
        self.metaworld_obs = None  # Meta-World's 39-d observation (object/goal poses): expert only
        self._grip_closed = False
        self._last_hand = np.zeros(3)
        self._forget_frames()  # render_images off: steps return the previous frames (## Rendering)

    # ----- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start the episode of ``seed`` (module docstring); options: "task", "variation"."""
        super().reset(seed=seed)
        self.task_id, self.variation = self._choose_episode(seed, options or {})
        task = TASKS[self.task_id]
        self.instruction = task.instruction
        self._env = self._task_env(task.env_name)
        self._set_variation(task.env_name)
        raw, _ = self._env.reset()
        self._grip_closed = False
        self._last_hand = raw[:3].copy()
        self._forget_frames()  # an episode starts from frames of its own scene
        return self._observe(raw), self._info(False, 0.0)

    def step(self, action):
        if self._env is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float32).reshape(ACTION_DIM), -1.0, 1.0)
        raw, reward, _, truncated, mw_info = self._env.step(a)
        self._grip_closed = bool(a[3] > 0.0)
        obs = self._observe(raw)
        success = bool(mw_info["success"])
        return obs, float(reward), success, bool(truncated), self._info(success, mw_info["success"])

    def render(self):
        return self._last_image() if self.render_mode == "rgb_array" else None

    def close(self):
        for renderer in self._renderers.values():
            renderer.close()
        for env in self._task_envs.values():
            env.close()
        self._renderers.clear()
        self._task_envs.clear()
        self._env = None

    @property
    def metaworld_env(self):
        """The current episode's Meta-World env (privileged: for the expert and tests)."""
        return self._env

    # ----- episode choice ----------------------------------------------------------------------
    def _choose_episode(self, seed: int | None, options: dict) -> tuple[int, int | None]:
        task = options.get("task", self.fixed_task)
        if task is None:
            task = seed % N_TASKS if seed is not None else int(self.np_random.integers(N_TASKS))
        if not 0 <= int(task) < N_TASKS:
            raise ValueError(f"task must be in [0, {N_TASKS}) for suite 'mt10', got {task}")
        if self.variations == "sampled":
            return int(task), None
        variation = options.get("variation")
        if variation is None and seed is not None:
            variation = (seed // N_TASKS) % N_VARIATIONS
        elif variation is None:
            variation = int(self.np_random.integers(N_VARIATIONS))
        if not 0 <= int(variation) < N_VARIATIONS:
            raise ValueError(f"variation must be in [0, {N_VARIATIONS}), got {variation}")
        return int(task), int(variation)

    def _set_variation(self, env_name: str) -> None:
        """Fix the Meta-World env's object/goal positions for the coming reset."""
        variations = benchmark_variations(self.benchmark_seed)[env_name]
        if self.variation is not None:
            self._env.set_task(variations[self.variation])
            return
        self._env.set_task(variations[0])  # the task's settings; positions drawn at reset:
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.np_random = np.random.default_rng(int(self.np_random.integers(2**63)))

    def _task_env(self, env_name: str):
        if env_name not in self._task_envs:
            env = MT10_V3[env_name]()
            known = {env.model.camera(i).name for i in range(env.model.ncam)}
            if not set(self.cameras) <= known:
                raise ValueError(f"unknown camera in {self.cameras}; {env_name} has {sorted(known)}")
            apply_render_speedups(env.model)
            self._task_envs[env_name] = env
        return self._task_envs[env_name]

    # ----- observation -------------------------------------------------------------------------
    def _render(self, camera: str) -> np.ndarray:
        name = TASKS[self.task_id].env_name
        if name not in self._renderers:
            self._renderers[name] = mujoco.Renderer(self._env.model, IMAGE_SIZE, IMAGE_SIZE)
        renderer = self._renderers[name]
        renderer.update_scene(self._env.data, camera=camera)
        return np.ascontiguousarray(renderer.render()[::-1])  # Meta-World's cameras are upside down

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        self.metaworld_obs = raw
        hand = raw[:3]
        velocity = (hand - self._last_hand) / self._env.dt
        self._last_hand = hand.copy()
        state = np.concatenate([hand, velocity, [float(self._grip_closed), raw[GRIPPER_OPENING]]])
        frames = self._frames(lambda: dict(zip(("image", "wrist"), (self._render(c) for c in self.cameras))))
        return {**frames, "state": state.astype(np.float32)}

    def _info(self, success: bool, metaworld_success) -> dict:
        return {"instruction": self.instruction, "task_id": self.task_id,
                "task_name": TASKS[self.task_id].env_name, "variation": self.variation,
                "is_success": success, "success": metaworld_success}
