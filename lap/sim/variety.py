"""Per-episode training variety (the `sim.variety` section): which gripper the arm carries, where the wrist camera
sits and how it is tilted, the colours of the arm's links and the height of its mount, drawn from the episode seed.

The draws come from a stream of their own, np.random.default_rng((seed, VARIETY_STREAM)), so turning variety on
or off changes no other draw of an episode (placement, joint noise, expert style, instruction, demo noise), and
with variety off an episode is recorded exactly as without this module. `SimEnv.apply_variety` puts a draw into
the compiled model; `episode_columns` is what the recorder writes per episode into meta/episodes/
(lap/data/readers/variety.py reads it back).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from lap.data.readers.variety import ACTION_CONVENTION, COLUMNS
from lap.sim.config import VarietyConfig
from lap.sim.embodiments import GRIPPERS, Embodiment

VARIETY_STREAM = 5
"""Stream of an episode seed for its variety (env.py 0-1, policies.py 2, recorder.py 3, noise.py 4)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeVariety:
    """One episode's draw; the nominal robot is (its own gripper, zero offset, zero tilt, no link seed)."""

    gripper: str  # robosuite gripper class (lap/sim/embodiments.py GRIPPERS)
    camera_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # wrist camera position offset, parent body frame
    camera_tilt_deg: tuple[float, float] = (0.0, 0.0)  # turns about the wrist camera's own x, then y axis
    link_colour_seed: int | None = None  # seed of the link rgb jitter; None: the model's own colours
    mount_height_m: float = 0.0  # change of the robot's (arm and mount) height, m


def nominal(embodiment: Embodiment) -> EpisodeVariety:
    return EpisodeVariety(gripper=embodiment.gripper.model)


def draw_variety(cfg: VarietyConfig | None, embodiment: Embodiment, seed: int) -> EpisodeVariety:
    """The variety of the episode with `seed`; nominal when `cfg` is None or off."""
    if cfg is None or not cfg.enabled:
        return nominal(embodiment)
    rng = np.random.default_rng((seed, VARIETY_STREAM))
    choices = cfg.grippers.get(embodiment.name)
    gripper = choices[int(rng.integers(len(choices)))] if choices else embodiment.gripper.model
    offset = rng.uniform(-cfg.camera_offset_m, cfg.camera_offset_m, 3) if cfg.camera_offset_m > 0 else np.zeros(3)
    tilt = rng.uniform(-cfg.camera_tilt_deg, cfg.camera_tilt_deg, 2) if cfg.camera_tilt_deg > 0 else np.zeros(2)
    link_seed = int(rng.integers(2**31)) if cfg.link_colours else None
    mount = float(rng.uniform(-cfg.mount_height_m, cfg.mount_height_m)) if cfg.mount_height_m > 0 else 0.0
    return EpisodeVariety(
        gripper=gripper,
        camera_offset_m=tuple(float(v) for v in offset),
        camera_tilt_deg=tuple(float(v) for v in tilt),
        link_colour_seed=link_seed,
        mount_height_m=mount,
    )


def with_gripper(embodiment: Embodiment, model: str) -> Embodiment:
    """`embodiment` carrying the catalogue gripper `model` (itself when that is its own)."""
    if model == embodiment.gripper.model:
        return embodiment
    if model not in GRIPPERS:
        raise ValueError(f"{embodiment.name}: unknown gripper {model!r}; known: {', '.join(GRIPPERS)}")
    return dataclasses.replace(embodiment, gripper=GRIPPERS[model])


def episode_columns(
    draw: EpisodeVariety, link_rgba_mean: np.ndarray, fps: int, action_convention: str = ACTION_CONVENTION
) -> dict[str, Any]:
    """The meta/episodes/ columns of one episode (lap/data/readers/variety.py COLUMNS)."""
    values = {
        "gripper": draw.gripper,
        "wrist_camera_offset_m": list(draw.camera_offset_m),
        "wrist_camera_tilt_deg": list(draw.camera_tilt_deg),
        "link_colour_seed": draw.link_colour_seed,
        "link_rgba_mean": [float(v) for v in link_rgba_mean],
        "mount_height_m": draw.mount_height_m,
        "fps": int(fps),
        "action_convention": action_convention,
    }
    return {COLUMNS[key]: value for key, value in values.items()}
