"""qvla/TabletopLong-v0: two sub-goals in sequence.

## Description
A red, a green and a blue cube, a white plate and a brown bin stand on a table. Each instruction
asks for two placements, one after the other; the task is solved when both hold at the same time.
The same scene distribution serves every task, so the instruction decides which cubes go where.

| task | instruction |
|---|---|
| 0 | put the red cube on the plate and then put the blue cube in the bin |
| 1 | put the blue cube on the plate and then put the red cube in the bin |
| 2 | put the green cube in the bin and then put the red cube on the plate |
| 3 | put the red cube on the blue cube and then put the green cube on the plate |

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
From the reset seed, in this order: the xy positions of the plate, the bin and the three cubes
(uniform over the table, non-overlapping), cube yaw in [-0.4, 0.4] rad, and the gripper's start in
a box above the front of the table. Then the task, unless it is fixed by `task=` or
`reset(options={"task": k})`: a seed gives the same scene whatever the task.

## Success
Both placements hold at once, each cube released and at rest: on the plate (centre within 7 cm of
the plate centre), inside the bin's walls, or on top of the other cube. `info["is_success"]`.

## Episode End
### Termination
On success.
### Truncation
After `max_episode_steps` steps (default 220) through gymnasium's TimeLimit.
"""

from __future__ import annotations

from .tabletop import Subgoal, Task, TabletopEnv

_CUBE = {"red": "cube0", "green": "cube1", "blue": "cube2"}
_WHERE = {"plate": "on the plate", "bin": "in the bin"}


def _phrase(colour: str, target: str) -> str:
    where = _WHERE.get(target) or f"on the {target} cube"
    return f"put the {colour} cube {where}"


def _task(first: tuple[str, str], second: tuple[str, str]) -> Task:
    goals = tuple(Subgoal(_CUBE[c], _CUBE.get(t, t)) for c, t in (first, second))
    return Task(f"{_phrase(*first)} and then {_phrase(*second)}", lambda layout: goals)


class TabletopLongEnv(TabletopEnv):
    suite = "long"
    cube_colours = {cube: colour for colour, cube in _CUBE.items()}
    use_plate = True
    use_bin = True
    tasks = (
        _task(("red", "plate"), ("blue", "bin")),
        _task(("blue", "plate"), ("red", "bin")),
        _task(("green", "bin"), ("red", "plate")),
        _task(("red", "blue"), ("green", "plate")),
    )
