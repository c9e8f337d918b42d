"""A vision-language corpus the simulator renders and labels itself (the vlm_pretrain stage's data).

Each scene is the table with one to `max_objects` cubes of distinct colours, two sizes and positions on a
5 cm grid (so a position in numbers is a short exact answer), rendered by MuJoCo from one fixed camera
behind the table's near edge, with no robot at all. Every scene yields one question per question type it
supports; the answers are words or numbers the scene's own geometry decides.

Frame: the robot base frame of docs (x forward, away from the camera; y left). "left" is +y, "forward" +x.
Positions in numbers are metres in that frame, the table's centre at (0, 0).

Deterministic from a seed: scene i of a split draws from numpy's generator seeded (seed, split id, i).
The held-out split never repeats a training scene's layout (colours, sizes and positions).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence

import numpy as np

COLOURS = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.7, 0.15),
    "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.6, 0.15, 0.75),
    "white": (0.95, 0.95, 0.95),
}
"""Cube colours (RGB); a scene's cubes have distinct colours, so "the red cube" names one."""
SIZES = {"small": 0.025, "large": 0.045}
"""Cube half-sizes in metres."""
GRID = 0.05
"""Positions lie on this grid (metres), x and y in [-3, 3] grid steps."""
GRID_STEPS = 3
QUESTION_TYPES = ("count", "colour", "left", "forward", "size", "exists", "where_words", "where_numbers")
"""Question types, in the order each scene asks them."""
SPLITS = {"train": 0, "held_out": 1}


@dataclasses.dataclass(frozen=True)
class Cube:
    colour: str
    size: str
    x: float  # metres, base frame (forward)
    y: float  # metres, base frame (left)


@dataclasses.dataclass(frozen=True)
class Question:
    scene: int  # index of its scene in the split
    kind: str  # one of QUESTION_TYPES
    question: str
    answer: str


# -- scenes -------------------------------------------------------------------------------------------


def sample_scene(rng: np.random.Generator, max_objects: int) -> tuple[Cube, ...]:
    """One to max_objects cubes of distinct colours at distinct grid cells at least two cells apart."""
    num = int(rng.integers(1, max_objects + 1))
    colours = rng.choice(list(COLOURS), size=num, replace=False)
    cells: list[tuple[int, int]] = []
    while len(cells) < num:
        cell = (int(rng.integers(-GRID_STEPS, GRID_STEPS + 1)), int(rng.integers(-GRID_STEPS, GRID_STEPS + 1)))
        if all(max(abs(cell[0] - c[0]), abs(cell[1] - c[1])) >= 2 for c in cells):
            cells.append(cell)
    sizes = rng.choice(list(SIZES), size=num)
    return tuple(
        Cube(str(c), str(s), round(i * GRID, 2), round(j * GRID, 2))
        for c, s, (i, j) in zip(colours, sizes, cells, strict=True)
    )


def layout(scene: Sequence[Cube]) -> tuple[Cube, ...]:
    """The scene's order-free identity (what the held-out split must not repeat)."""
    return tuple(sorted(scene, key=lambda c: (c.colour, c.size, c.x, c.y)))


TRAIN_REFERENCE = 4096
"""The held-out split stays clear of the first this many training scenes of its seed (any train split up to it)."""


def make_scenes(split: str, num_scenes: int, *, seed: int, max_objects: int) -> list[tuple[Cube, ...]]:
    """The split's first num_scenes scenes; held_out skips every layout of the first TRAIN_REFERENCE train scenes."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if split == "train" and num_scenes > TRAIN_REFERENCE:
        raise ValueError(f"num_train_scenes must be <= {TRAIN_REFERENCE}, got {num_scenes}")
    avoid = set()
    if split == "held_out":
        avoid = {layout(_scene("train", seed, i, max_objects)) for i in range(TRAIN_REFERENCE)}
    scenes, i = [], 0
    while len(scenes) < num_scenes:
        scene = _scene(split, seed, i, max_objects)
        if layout(scene) not in avoid:
            scenes.append(scene)
        i += 1
    return scenes


def _scene(split: str, seed: int, index: int, max_objects: int) -> tuple[Cube, ...]:
    return sample_scene(np.random.default_rng((seed, SPLITS[split], index)), max_objects)


# -- questions ----------------------------------------------------------------------------------------


def where_words(cube: Cube) -> str:
    """Coarse position: front / back (x), left / right (y), centre on an axis within one grid step."""
    ns = "front" if cube.x > GRID + 1e-9 else "back" if cube.x < -GRID - 1e-9 else ""
    ew = "left" if cube.y > GRID + 1e-9 else "right" if cube.y < -GRID - 1e-9 else ""
    return " ".join(w for w in (ns, ew) if w) or "centre"


def where_numbers(cube: Cube) -> str:
    return f"x {cube.x:.2f} y {cube.y:.2f}"


def questions(scene: Sequence[Cube], index: int, rng: np.random.Generator) -> list[Question]:
    """One question of each type in QUESTION_TYPES about the scene (the cube a question names drawn by rng)."""
    cube = scene[int(rng.integers(len(scene)))]
    absent = [c for c in COLOURS if c not in {k.colour for k in scene}]
    probe = str(rng.choice([cube.colour, str(rng.choice(absent))])) if absent else cube.colour
    present = probe in {k.colour for k in scene}
    rows = [
        ("count", "how many cubes are on the table?", str(len(scene))),
        ("colour", f"what colour is the cube at {where_numbers(cube)}?", cube.colour),
        ("left", "which cube is furthest left?", max(scene, key=lambda c: (c.y, -c.x)).colour),
        ("forward", "which cube is furthest forward?", max(scene, key=lambda c: (c.x, c.y)).colour),
        ("size", f"how big is the {cube.colour} cube?", cube.size),
        ("exists", f"is there a {probe} cube?", "yes" if present else "no"),
        ("where_words", f"where is the {cube.colour} cube?", where_words(cube)),
        ("where_numbers", f"where is the {cube.colour} cube in numbers?", where_numbers(cube)),
    ]
    return [Question(index, kind, q, a) for kind, q, a in rows]


def make_questions(scenes: Sequence[Sequence[Cube]], *, seed: int, split: str) -> list[Question]:
    """Every scene's questions, deterministic from (seed, split, scene index)."""
    out: list[Question] = []
    for i, scene in enumerate(scenes):
        out.extend(questions(scene, i, np.random.default_rng((seed, SPLITS[split], i, 1))))
    return out


def majority_answers(train: Sequence[Question]) -> dict[str, str]:
    """The most common training answer of each question type (ties: the alphabetically first)."""
    by_kind: dict[str, Counter] = {}
    for q in train:
        by_kind.setdefault(q.kind, Counter())[q.answer] += 1
    return {k: min(c.items(), key=lambda kv: (-kv[1], kv[0]))[0] for k, c in by_kind.items()}


def exact_match(questions_: Sequence[Question], predictions: Sequence[str]) -> dict[str, float]:
    """Exact-match accuracy (answers stripped) per question type and overall ("all")."""
    if len(questions_) != len(predictions):
        raise ValueError(f"{len(predictions)} predictions for {len(questions_)} questions")
    hits: dict[str, list[bool]] = {}
    for q, p in zip(questions_, predictions, strict=True):
        hits.setdefault(q.kind, []).append(p.strip() == q.answer)
    out = {k: float(np.mean(v)) for k, v in sorted(hits.items())}
    out["all"] = float(np.mean([h for v in hits.values() for h in v])) if hits else float("nan")
    return out


# -- rendering ----------------------------------------------------------------------------------------

_MJCF = """
<mujoco>
  <visual><global offwidth="{size}" offheight="{size}"/><quality shadowsize="0"/></visual>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="-0.6 0 1.0" dir="0.5 0 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.3 0.3 0.02" rgba="0.55 0.4 0.25 1"/>
    <geom name="floor" type="plane" pos="0 0 -0.6" size="2 2 0.1" rgba="0.3 0.3 0.32 1"/>
    {cubes}
    <camera name="front" pos="-0.55 0 0.55" xyaxes="0 -1 0 0.7 0 0.7" fovy="50"/>
  </worldbody>
</mujoco>
"""


class SceneRenderer:
    """One MuJoCo model with a slot per cube; each scene moves, sizes and colours the slots, then renders."""

    def __init__(self, image_size: int, max_objects: int) -> None:
        import mujoco

        cubes = "\n".join(
            f'<geom name="cube{i}" type="box" pos="0 0 -1" size="0.01 0.01 0.01" rgba="0 0 0 0"/>'
            for i in range(max_objects)
        )
        self._mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(_MJCF.format(size=image_size, cubes=cubes))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        self.slots = [self.model.geom(f"cube{i}").id for i in range(max_objects)]

    def render(self, scene: Sequence[Cube]) -> np.ndarray:
        """uint8 [H, W, 3]."""
        if len(scene) > len(self.slots):
            raise ValueError(f"{len(scene)} cubes, the renderer has {len(self.slots)} slots")
        for slot in self.slots:
            self.model.geom_rgba[slot] = 0.0
            self.model.geom_pos[slot] = (0.0, 0.0, -1.0)
        for slot, cube in zip(self.slots, scene, strict=False):
            half = SIZES[cube.size]
            self.model.geom_size[slot] = half
            self.model.geom_pos[slot] = (cube.x, cube.y, half)
            self.model.geom_rgba[slot] = (*COLOURS[cube.colour], 1.0)
        self._mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera="front")
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


def render_scenes(scenes: Sequence[Sequence[Cube]], *, image_size: int, max_objects: int) -> np.ndarray:
    """uint8 [N, H, W, 3]: every scene's image."""
    renderer = SceneRenderer(image_size, max_objects)
    try:
        return (
            np.stack([renderer.render(s) for s in scenes])
            if scenes
            else np.zeros((0, image_size, image_size, 3), np.uint8)
        )
    finally:
        renderer.close()
