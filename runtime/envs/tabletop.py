"""Shared tabletop scene for the qvla task suites (MuJoCo + gymnasium).

The scene (assets/tabletop.xml) is a table with up to four cubes, a plate and a bin, and a
cartesian gripper. The gripper is a mocap body: an action (dx, dy, dz, grip) in [-1, 1] moves its
target by ``MAX_DELTA * (dx, dy, dz)`` metres per control step (linearly interpolated over the
``N_SUBSTEPS`` physics steps, clipped to the workspace box). Grasping is "magnetic": while
grip > 0 and no cube is held, the first cube whose centre is within ``GRASP_RADIUS``
horizontally and ``GRASP_HEIGHT`` vertically of the gripper's grasp point is welded to the gripper
(a weld equality constraint whose relative pose is the current one, so nothing jumps);
grip <= 0 releases it, and the cube drops straight down. This avoids finger contact physics,
which a 64x64 behaviour-cloned policy cannot control precisely.

A suite (one file per gymnasium id) subclasses ``TabletopEnv`` and supplies: which cubes it uses
and their colours, whether the plate/bin are on the table, the task list (instruction + sub-goals)
and a layout sampler. Success is a predicate on the physics state: every sub-goal of the task
holds at the same time (see ``subgoal_holds``).

Observation = front image, wrist image (64x64 RGB uint8) and proprioception
``state = [gripper xyz (3), gripper velocity (3), grip closed (1), holding (1)]`` (STATE_DIM = 8).
Object positions are not observed. With ``render_images = False`` a step skips the two renders
and returns the previous frames (the evaluation loop sets it for the steps whose observation no
policy reads: rendering is most of a step's cost and never touches the physics).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

# The GL backend is chosen when mujoco is first imported; default to headless EGL.
_MUJOCO_IMPORTED_FIRST = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .frames import ReusableFrames

ASSET = Path(__file__).parent / "assets" / "tabletop.xml"

IMAGE_SIZE = 64
STATE_DIM = 8
ACTION_DIM = 4

N_SUBSTEPS = 10  # physics steps (5 ms) per control step -> 20 Hz control
MAX_DELTA = 0.025  # metres the gripper moves per control step at |action| = 1
# A held cube stays over the table (0.36 x 0.24 half-extents) wherever the gripper goes.
WORKSPACE_LOW = np.array([-0.30, -0.20, 0.03])
WORKSPACE_HIGH = np.array([0.30, 0.20, 0.30])

CUBE_HALF = 0.03
PLATE_RADIUS = 0.08
PLATE_TOP = 0.016
BIN_INNER_HALF = 0.075
BIN_WALL_TOP = 0.07
GRASP_RADIUS = 0.03
GRASP_HEIGHT = 0.03

CUBE_NAMES = ("cube0", "cube1", "cube2", "cube3")
COLOURS = {
    "red": (0.85, 0.10, 0.10, 1.0),
    "green": (0.10, 0.70, 0.15, 1.0),
    "blue": (0.10, 0.25, 0.90, 1.0),
    "yellow": (0.95, 0.85, 0.10, 1.0),
}
# Footprint radii used by the layout sampler to keep objects apart.
FOOTPRINT = {"cube": 0.045, "plate": PLATE_RADIUS + 0.005, "bin": 0.095}
TABLE_REGION = (-0.25, 0.25, -0.14, 0.14)  # x_lo, x_hi, y_lo, y_hi of object centres


@dataclass(frozen=True)
class Subgoal:
    """Place cube ``obj`` at ``target``: "plate", "bin" or the name of another cube (stack)."""

    obj: str
    target: str


@dataclass(frozen=True)
class Task:
    """One task: the instruction and a function of the layout giving the sub-goals (in order)."""

    instruction: str
    subgoals: object  # callable(layout: dict[str, np.ndarray]) -> tuple[Subgoal, ...]


def sample_layout(rng: np.random.Generator, objects: dict[str, str], constraint=None,
                  region=TABLE_REGION, margin: float = 0.015, max_tries: int = 2000):
    """Sample non-overlapping xy centres for ``objects`` (name -> kind) inside ``region``.

    Rejection sampling over whole layouts; ``constraint(layout) -> bool`` adds suite rules
    (e.g. the two identical cubes differ clearly in x).
    """
    x_lo, x_hi, y_lo, y_hi = region
    names = list(objects)
    for _ in range(max_tries):
        layout: dict[str, np.ndarray] = {}
        for name in names:
            r = FOOTPRINT[objects[name]]
            for _ in range(50):
                p = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)])
                if all(np.linalg.norm(p - q) >= r + FOOTPRINT[objects[o]] + margin
                       for o, q in layout.items()):
                    layout[name] = p
                    break
            else:
                break
        if len(layout) == len(names) and (constraint is None or constraint(layout)):
            return layout
    raise RuntimeError("could not sample a collision-free layout")


def contract_spaces() -> tuple[spaces.Box, spaces.Dict]:
    """(action space, observation space) of the policy contract, shared by every qvla suite."""
    image = spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    observation = spaces.Dict({
        "image": image,
        "wrist": image,
        "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
    })
    return spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32), observation


class TabletopEnv(ReusableFrames, gym.Env):
    """Base class of the tabletop suites; subclasses set the class attributes below."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    suite: str = ""
    cube_colours: dict[str, str] = {}  # cube slot -> colour name, only the cubes in use
    use_plate: bool = True
    use_bin: bool = False
    tasks: tuple[Task, ...] = ()

    def __init__(self, task: int | None = None, render_mode: str | None = None):
        if task is not None and not 0 <= int(task) < len(self.tasks):
            raise ValueError(f"task must be in [0, {len(self.tasks)}) for suite {self.suite!r}, got {task}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.fixed_task = None if task is None else int(task)
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_path(str(ASSET))
        self.model.vis.quality.shadowsize = 0  # shadows: most of a software-rendered frame (docs/design-notes.md)
        self.data = mujoco.MjData(self.model)
        self._renderer = None

        m = self.model
        self._body = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
                      for n in ("gripper", "plate", "bin", *CUBE_NAMES)}
        self._qadr = {n: m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in CUBE_NAMES}
        self._vadr = {n: m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in CUBE_NAMES}
        self._weld = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "hold" + n[-1]) for n in CUBE_NAMES}
        self._fingers = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("finger_left", "finger_right")]
        self._mocap = m.body_mocapid[self._body["gripper"]]
        for name, colour in self.cube_colours.items():
            m.geom_rgba[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)] = COLOURS[colour]
        self.active_cubes = tuple(self.cube_colours)

        self.action_space, self.observation_space = contract_spaces()
        self.task_id = 0
        self.instruction = ""
        self.subgoals: tuple[Subgoal, ...] = ()
        self.layout: dict[str, np.ndarray] = {}
        self.holding: str | None = None
        self.grip_closed = False
        self._velocity = np.zeros(3)
        self._forget_frames()  # render_images off: steps return the previous frames (module docstring)

    # ----- suite hooks -------------------------------------------------------------------------
    def sample_scene(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """xy centre of every object on the table (cube slots, "plate", "bin")."""
        objects = {n: "cube" for n in self.active_cubes}
        if self.use_plate:
            objects["plate"] = "plate"
        if self.use_bin:
            objects["bin"] = "bin"
        return sample_layout(rng, objects)

    # ----- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to a scene drawn from ``seed``; ``options={"task": k}`` overrides the task."""
        super().reset(seed=seed)
        rng = self.np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        # The whole scene is drawn before the task, so a seed gives the same scene for every task.
        self.layout = self.sample_scene(rng)
        far = {"plate": (2.0, 2.0), "bin": (2.5, 2.0)}
        for name in ("plate", "bin"):
            m.body_pos[self._body[name], :2] = self.layout.get(name, far[name])
        for i, name in enumerate(CUBE_NAMES):
            xy = self.layout.get(name, (3.0 + 0.2 * i, 2.0))
            z = CUBE_HALF if name in self.layout else CUBE_HALF - 0.05  # parked ones rest on the floor
            yaw = rng.uniform(-0.4, 0.4) if name in self.layout else 0.0
            a = self._qadr[name]
            d.qpos[a:a + 3] = (xy[0], xy[1], z)
            d.qpos[a + 3:a + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        d.mocap_pos[self._mocap] = (rng.uniform(-0.1, 0.1), rng.uniform(-0.14, -0.06), rng.uniform(0.2, 0.25))
        task_id = (options or {}).get("task", self.fixed_task)
        if task_id is None:
            task_id = int(rng.integers(len(self.tasks)))
        elif not 0 <= int(task_id) < len(self.tasks):
            raise ValueError(f"task must be in [0, {len(self.tasks)}) for suite {self.suite!r}, got {task_id}")
        self.task_id = int(task_id)
        task = self.tasks[self.task_id]
        self.instruction = task.instruction
        self.subgoals = tuple(task.subgoals(self.layout))
        d.mocap_quat[self._mocap] = (1.0, 0.0, 0.0, 0.0)
        d.eq_active[:] = 0
        self.holding = None
        self.grip_closed = False
        self._velocity[:] = 0.0
        self._set_fingers()
        mujoco.mj_forward(m, d)
        self._forget_frames()  # an episode starts from frames of its own scene
        obs = self._observe()
        return obs, self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        m, d = self.model, self.data
        self.grip_closed = bool(a[3] > 0.0)
        if not self.grip_closed and self.holding is not None:
            # Released cubes drop straight down: they do not keep the gripper's momentum (a cube
            # let go while moving would otherwise be thrown, possibly off the table).
            d.eq_active[self._weld[self.holding]] = 0
            v = self._vadr[self.holding]
            d.qvel[v:v + 6] = 0.0
            self.holding = None
        start = d.mocap_pos[self._mocap].copy()
        goal = np.clip(start + MAX_DELTA * a[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        for k in range(N_SUBSTEPS):
            d.mocap_pos[self._mocap] = start + (k + 1) / N_SUBSTEPS * (goal - start)
            mujoco.mj_step(m, d)
        self._velocity = (goal - start) / (N_SUBSTEPS * m.opt.timestep)
        if self.grip_closed and self.holding is None:
            self._try_grasp()
        self._set_fingers()
        mujoco.mj_forward(m, d)  # refresh body poses after the finger/weld change for rendering
        obs = self._observe()
        info = self._info()
        success = info["is_success"]
        return obs, float(success), success, False, info

    def render(self):
        if self.render_mode == "rgb_array":
            image = self._last_image()
            return image if image is not None else self._render("front")
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ----- state queries (used by the success predicate and the scripted expert) -------------
    def gripper_pos(self) -> np.ndarray:
        return self.data.mocap_pos[self._mocap].copy()

    def object_pos(self, name: str) -> np.ndarray:
        """World position of a cube's centre, or of the plate/bin body origin (on the table)."""
        if name in self._qadr:
            a = self._qadr[name]
            return self.data.qpos[a:a + 3].copy()
        return self.data.xpos[self._body[name]].copy()

    def object_speed(self, name: str) -> float:
        v = self._vadr[name]
        return float(np.linalg.norm(self.data.qvel[v:v + 3]))

    def subgoal_holds(self, g: Subgoal) -> bool:
        """Cube g.obj released and resting on the plate / inside the bin / on top of cube g.target."""
        if self.holding == g.obj or self.object_speed(g.obj) > 0.1:
            return False
        p = self.object_pos(g.obj)
        if g.target == "plate":
            q = self.object_pos("plate")
            return (np.linalg.norm(p[:2] - q[:2]) < PLATE_RADIUS - 0.01
                    and abs(p[2] - (PLATE_TOP + CUBE_HALF)) < 0.015)
        if g.target == "bin":
            q = self.object_pos("bin")
            return bool(np.all(np.abs(p[:2] - q[:2]) < BIN_INNER_HALF) and p[2] < BIN_WALL_TOP)
        q = self.object_pos(g.target)
        return (np.linalg.norm(p[:2] - q[:2]) < 0.035 and abs(p[2] - q[2] - 2 * CUBE_HALF) < 0.015)

    def is_success(self) -> bool:
        return all(self.subgoal_holds(g) for g in self.subgoals)

    # ----- internals ---------------------------------------------------------------------------
    def _try_grasp(self):
        g = self.gripper_pos()
        for name in self.active_cubes:
            p = self.object_pos(name)
            if np.linalg.norm(p[:2] - g[:2]) < GRASP_RADIUS and abs(p[2] - g[2]) < GRASP_HEIGHT:
                eq = self._weld[name]
                # relpose = pose of the cube in the gripper frame (gripper orientation is identity).
                self.model.eq_data[eq, 0:3] = 0.0
                self.model.eq_data[eq, 3:6] = p - g
                self.model.eq_data[eq, 6:10] = self.data.qpos[self._qadr[name] + 3:self._qadr[name] + 7]
                self.data.eq_active[eq] = 1
                self.holding = name
                return

    def _set_fingers(self):
        # Visual cue only (the fingers do not collide): open, closed on a cube, or closed empty.
        x = 0.04 if not self.grip_closed else (CUBE_HALF + 0.006 if self.holding else 0.012)
        self.model.geom_pos[self._fingers[0], 0] = -x
        self.model.geom_pos[self._fingers[1], 0] = x

    def _render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
            except Exception as exc:
                first = " (mujoco was imported before qvla_compiler.runtime.envs)" if _MUJOCO_IMPORTED_FIRST else ""
                raise RuntimeError(
                    "cannot create MuJoCo's offscreen renderer; without a display, set MUJOCO_GL=egl in the "
                    f"environment before mujoco is first imported{first}"
                ) from exc
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def _observe(self) -> dict[str, np.ndarray]:
        state = np.concatenate([
            self.gripper_pos(), self._velocity,
            [float(self.grip_closed), float(self.holding is not None)],
        ]).astype(np.float32)
        return {**self._frames(lambda: {"image": self._render("front"), "wrist": self._render("wrist")}), "state": state}

    def _info(self) -> dict:
        return {"instruction": self.instruction, "task_id": self.task_id, "is_success": bool(self.is_success())}
