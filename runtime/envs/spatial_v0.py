"""qvla/TabletopSpatial-v0: pick one of two identical cubes, chosen by its position.

## Description
Two identical green cubes, a white plate and a brown bin stand on a table. The instruction says
which cube is meant only by where it is ("the left cube" / "the right cube", as seen from the
front camera) and where it must go (the plate or the bin). Both cubes look the same, so the
policy has to read the spatial word and compare the cubes' positions in the image.

| task | instruction |
|---|---|
| 0 | pick the left cube and put it on the plate |
| 1 | pick the right cube and put it on the plate |
| 2 | pick the left cube and put it in the bin |
| 3 | pick the right cube and put it in the bin |

## Action Space
`Box(-1, 1, (4,), float32)` = (dx, dy, dz, grip). The gripper's target moves by 0.025 m per step
per unit of dx/dy/dz (clipped to the workspace); grip > 0 closes the gripper and holds a cube that
is within 3 cm of the grasp point, grip <= 0 opens it and releases the cube (it drops straight
down).

## Observation Space
`Dict(image=Box(0, 255, (64, 64, 3), uint8), wrist=Box(0, 255, (64, 64, 3), uint8),
state=Box(-inf, inf, (8,), float32))`: the front camera, the wrist camera, and
state = [gripper x, y, z, vx, vy, vz, grip closed (0/1), holding a cube (0/1)].
Object positions are not observed. `info["instruction"]` holds the task's instruction.

## Rewards
Sparse: 1.0 on the step the task is solved, else 0.0.

## Starting State
From the reset seed, in this order: the xy positions of the plate, the bin and the two cubes
(uniform over the table, non-overlapping, the cubes at least 0.12 m apart in x), cube yaw in
[-0.4, 0.4] rad, and the gripper's start in a box above the front of the table. Then the task,
unless it is fixed by `task=` or `reset(options={"task": k})`: a seed gives the same scene
whatever the task.

## Success
The meant cube is released and at rest on the plate (centre within 7 cm of the plate centre,
resting height) or inside the bin's walls. `info["is_success"]`.

## Episode End
### Termination
On success.
### Truncation
After `max_episode_steps` steps (default 120) through gymnasium's TimeLimit.
"""

from __future__ import annotations

from .tabletop import Subgoal, Task, TabletopEnv, sample_layout


def _side(layout, side: str) -> str:
    left, right = sorted(("cube0", "cube1"), key=lambda n: layout[n][0])
    return left if side == "left" else right


def _task(side: str, target: str) -> Task:
    where = "on the plate" if target == "plate" else "in the bin"
    return Task(f"pick the {side} cube and put it {where}",
                lambda layout: (Subgoal(_side(layout, side), target),))


class TabletopSpatialEnv(TabletopEnv):
    suite = "spatial"
    cube_colours = {"cube0": "green", "cube1": "green"}
    use_plate = True
    use_bin = True
    tasks = (_task("left", "plate"), _task("right", "plate"), _task("left", "bin"), _task("right", "bin"))

    def sample_scene(self, rng):
        objects = {"cube0": "cube", "cube1": "cube", "plate": "plate", "bin": "bin"}
        return sample_layout(rng, objects, constraint=lambda l: abs(l["cube0"][0] - l["cube1"][0]) >= 0.12)
