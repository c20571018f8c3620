"""qvla/TabletopObject-v0: put the cube of the named colour on the plate.

## Description
Four cubes (red, green, blue, yellow) and a white plate stand on a table at random places. The
instruction names the cube by colour; the policy has to find that cube among the four and place
it on the plate.

| task | instruction |
|---|---|
| 0 | put the red cube on the plate |
| 1 | put the green cube on the plate |
| 2 | put the blue cube on the plate |
| 3 | put the yellow cube on the plate |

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
From the reset seed, in this order: the xy positions of the plate and the four cubes (uniform over
the table, non-overlapping), cube yaw in [-0.4, 0.4] rad, and the gripper's start in a box above
the front of the table. Then the task, unless it is fixed by `task=` or `reset(options={"task":
k})`: a seed gives the same scene whatever the task.

## Success
The named cube is released and at rest on the plate (centre within 7 cm of the plate centre,
resting height). `info["is_success"]`.

## Episode End
### Termination
On success.
### Truncation
After `max_episode_steps` steps (default 120) through gymnasium's TimeLimit.
"""

from __future__ import annotations

from .tabletop import Subgoal, Task, TabletopEnv

_CUBES = {"red": "cube0", "green": "cube1", "blue": "cube2", "yellow": "cube3"}


def _task(colour: str) -> Task:
    cube = _CUBES[colour]
    return Task(f"put the {colour} cube on the plate", lambda layout: (Subgoal(cube, "plate"),))


class TabletopObjectEnv(TabletopEnv):
    suite = "object"
    cube_colours = {cube: colour for colour, cube in _CUBES.items()}
    use_plate = True
    use_bin = False
    tasks = tuple(_task(c) for c in _CUBES)
