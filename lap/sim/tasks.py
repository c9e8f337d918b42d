"""The tasks: names, instructions with paraphrases, time limits and object placement ranges.

Plain records without robosuite (the config validator reads the names); the MuJoCo scenes that
implement them are in lap/sim/scenes.py. Placement ranges are metres on the table top, relative to
its centre (world x points away from the robots, which stand at x ~ -0.56), yaw in radians.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True, kw_only=True)
class Placement:
    """Uniform placement of one object on the table: x, y ranges and a yaw range."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Task:
    name: str
    instructions: tuple[str, ...]  # [0] is the canonical one, the rest paraphrases
    time_limit_s: float  # closed-loop trials end unsuccessful after this much simulated time
    cube: Placement  # the red cube every task moves
    target: Placement | None  # the green cube (stack) or the bin (pick_place); None for lift
    spacing: float = 0.0  # least distance between the cube's and the target's centres, m (room for open fingers)

    @property
    def instruction(self) -> str:
        return self.instructions[0]


_QUARTER = (-0.785, 0.785)  # a cube looks the same after a quarter turn

LIFT = Task(
    name="lift",
    instructions=(
        "pick up the red cube",
        "lift the red cube",
        "pick the red block up off the table",
        "grab the red cube and raise it",
        "lift up the red block",
    ),
    time_limit_s=10.0,
    # +-6.5 cm x +-8 cm and +-20 degrees: wide enough that a blind expert (planning for the centre) seldom lifts
    # the cube, on the training arms and on the held-out arms' wider grippers alike, so the task needs vision on
    # every arm, yet a tiny CPU model learns it in minutes (docs/experiments.md "Does the task need vision?").
    cube=Placement(x=(-0.065, 0.065), y=(-0.08, 0.08), yaw=(-0.35, 0.35)),
    target=None,
)
STACK = Task(
    name="stack",
    instructions=(
        "stack the red cube on the green cube",
        "put the red block on top of the green block",
        "place the red cube onto the green one",
        "pick up the red cube and set it on the green cube",
        "stack the red block on the green block",
    ),
    time_limit_s=16.0,
    cube=Placement(x=(-0.08, 0.08), y=(-0.12, 0.12), yaw=_QUARTER),
    target=Placement(x=(-0.08, 0.08), y=(-0.12, 0.12), yaw=_QUARTER),
    spacing=0.1,
)
PICK_PLACE = Task(
    name="pick_place",
    instructions=(
        "put the red cube in the bin",
        "place the red block into the bin",
        "pick up the red cube and drop it in the bin",
        "move the red cube into the bin",
        "put the red block inside the box",
    ),
    time_limit_s=16.0,
    cube=Placement(x=(-0.08, 0.08), y=(-0.14, 0.14), yaw=_QUARTER),
    target=Placement(x=(-0.06, 0.06), y=(-0.14, 0.14), yaw=(0.0, 0.0)),
    spacing=0.15,
)

TASKS: dict[str, Task] = {t.name: t for t in (LIFT, STACK, PICK_PLACE)}
"""Every task by name."""


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
    return TASKS[name]
