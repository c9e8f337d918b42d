"""Demonstrator noise (DART, Laskey et al. 2017; the `sim.demo_noise` section): the target sent at each step is
the expert's plus a smooth random offset, while the recorded action stays the expert's own target. The episode
then visits states a little off the expert's path, labelled with the way back, so a policy learns to recover
from its own drift.

The offset is an Ornstein-Uhlenbeck process per axis: stationary std `translation_m` (position) and
`rotation_deg` (a rotation vector, applied in the gripper frame), correlation time `correlation_s`. The recorder
draws it for a demonstration, and the oracle replay (lap/eval/oracle.py) draws the same one again from the
episode's seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from lap.language_action.geometry import axis_angle_to_matrix
from lap.sim.config import DemoNoiseConfig

NOISE_STREAM = 4
"""Stream of an episode seed for its demonstrator noise (beside lap.sim.recorder's INSTRUCTION_STREAM)."""

Perturb = Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def perturbation(noise: DemoNoiseConfig, seed: int, fps: float, num_steps: int) -> Perturb:
    """perturb(step, pos, rot) for lap.sim.closed_loop.rollout, drawn from the episode seed."""
    rng = np.random.default_rng((seed, NOISE_STREAM))
    keep = math.exp(-1.0 / (fps * noise.correlation_s))
    white = rng.standard_normal((num_steps, 6)) * math.sqrt(1 - keep**2)
    offsets = np.zeros((num_steps, 6))
    offsets[0] = rng.standard_normal(6)
    for t in range(1, num_steps):
        offsets[t] = keep * offsets[t - 1] + white[t]
    offsets[:, :3] *= noise.translation_m
    offsets[:, 3:] *= math.radians(noise.rotation_deg)

    def perturb(step: int, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        offset = offsets[min(step, num_steps - 1)]
        return pos + offset[:3], rot @ axis_angle_to_matrix(offset[3:])

    return perturb
