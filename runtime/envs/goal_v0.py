"""qvla/TabletopGoal-v0: one scene, different goals.

## Description
A red cube, a blue cube, a white plate and a brown bin stand on a table. The scene distribution is
the same for every task; only the instruction says what to achieve: put the red cube on the
plate or into the bin, or stack one cube on the other.

| task | instruction |
|---|---|
| 0 | put the red cube on the plate |
| 1 | put the red cube in the bin |
| 2 | put the red cube on the blue cube |
| 3 | put the blue cube on the red cube |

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
(uniform over the table, non-overlapping), cube yaw in [-0.4, 0.4] rad, and the gripper's start in
a box above the front of the table. Then the task, unless it is fixed by `task=` or
`reset(options={"task": k})`: a seed gives the same scene whatever the task.

## Success
The moved cube is released and at rest: on the plate (centre within 7 cm of the plate centre),
inside the bin's walls, or on top of the other cube (centres within 3.5 cm horizontally, resting
height). `info["is_success"]`.

## Episode End
### Termination
On success.
### Truncation
After `max_episode_steps` steps (default 120) through gymnasium's TimeLimit.
"""

from __future__ import annotations

from .tabletop import Subgoal, Task, TabletopEnv

_RED, _BLUE = "cube0", "cube2"


def _task(instruction: str, obj: str, target: str) -> Task:
    return Task(instruction, lambda layout: (Subgoal(obj, target),))


class TabletopGoalEnv(TabletopEnv):
    suite = "goal"
    cube_colours = {_RED: "red", _BLUE: "blue"}
    use_plate = True
    use_bin = True
    tasks = (
        _task("put the red cube on the plate", _RED, "plate"),
        _task("put the red cube in the bin", _RED, "bin"),
        _task("put the red cube on the blue cube", _RED, _BLUE),
        _task("put the blue cube on the red cube", _BLUE, _RED),
    )
