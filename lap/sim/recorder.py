"""Record scripted demonstrations: one LeRobot v3.0 dataset per (embodiment, task).

Schema (standardized by the `sim` entry of lap/data/table.py), per frame t:

    observation.images.primary        video [H, W, 3]  external camera
    observation.images.wrist          video [H, W, 3]  wrist camera, upright
    observation.state.ee_pos          float64 [3]      grip site, robot base frame, m
    observation.state.ee_quat         float64 [4]      its orientation, xyzw, base frame
    observation.state.gripper         float32 [1]      finger opening, 1 = open, 0 = closed
    observation.state.joint_position  float32 [J]      arm joints, rad
    action                            float32 [7]      the command sent at t: absolute OSC target
                                                       [x, y, z, axis-angle] in the base frame and the
                                                       gripper command (-1 open, +1 close); or that command
                                                       in the arm's sim.recording action convention
                                                       (lap/sim/conventions.py)

plus the instruction (LeRobot task), fps and robot_type = embodiment name in info.json, the side
file meta/lap.json (embodiment, task, alignment A, held_out, cameras, seeds, the sim.variety section), and per
episode in meta/episodes/ the lap/* columns of its training variety (gripper, wrist camera offset and tilt, link
colours, fps, action convention; lap/data/readers/variety.py, nominal values when variety is off). Episodes whose expert
fails the task's success check are discarded and counted. Legend: T frames, J arm joints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import robosuite

from lap.data.readers.lerobot import FeatureSpec
from lap.data.readers.variety import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.data.writers.lerobot import LeRobotWriter
from lap.language_action.geometry import matrix_to_quat
from lap.sim.closed_loop import rollout
from lap.sim.config import DemoNoiseConfig, VarietyConfig
from lap.sim.conventions import check_convention, native_action
from lap.sim.embodiments import Embodiment, alignment_rule
from lap.sim.env import Observation, SimEnv
from lap.sim.noise import perturbation
from lap.sim.policies import ScriptedPolicy
from lap.sim.tasks import Task
from lap.sim.variety import EpisodeVariety, draw_variety, episode_columns, nominal, with_gripper

logger = logging.getLogger(__name__)

SIDE_META = "meta/lap.json"
INSTRUCTION_STREAM = 3
"""Stream of an episode seed for its instruction paraphrase (env.py 0-1, policies.py 2, noise.py 4)."""
EXPERT_HORIZON, EXPERT_ACTIONS_PER_QUERY = 16, 8
"""The expert is queried like a model would be: 16-step chunks, 8 executed (the reference's DROID client)."""
ACTION_DOC = (
    "the expert's absolute OSC target at this step: [x, y, z] (m) and axis-angle (rad) of the grip site in the "
    "robot base frame, then robosuite's gripper command (-1 open, +1 close); the target sent, or with demo_noise "
    "the expert's target while a perturbed one was sent"
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class BlockStats:
    """What recording one (embodiment, task) dataset did; a row of the sim manifest."""

    embodiment: str
    task: str
    held_out: bool
    path: str
    episodes: int
    steps: int
    attempts: int
    failures: int  # expert episodes that failed the success check, discarded
    seconds: float  # wall clock
    cpu_seconds: float  # this process, every thread (the software renderer's included)

    @property
    def expert_success_rate(self) -> float:
        return (self.attempts - self.failures) / self.attempts if self.attempts else float("nan")


def features(image_size: int, num_joints: int) -> dict[str, FeatureSpec]:
    image = FeatureSpec(dtype="video", shape=(image_size, image_size, 3))
    return {
        "observation.images.primary": image,
        "observation.images.wrist": image,
        "observation.state.ee_pos": FeatureSpec(dtype="float64", shape=(3,), names=("x", "y", "z")),
        "observation.state.ee_quat": FeatureSpec(dtype="float64", shape=(4,), names=("qx", "qy", "qz", "qw")),
        "observation.state.gripper": FeatureSpec(dtype="float32", shape=(1,), names=("opening",)),
        "observation.state.joint_position": FeatureSpec(dtype="float32", shape=(num_joints,)),
        "action": FeatureSpec(dtype="float32", shape=(7,), names=("x", "y", "z", "ax", "ay", "az", "gripper")),
    }


def episode_seed(seed: int, embodiment: str, task: str, attempt: int) -> int:
    """Stable (not Python's salted hash) seed of one attempt, < 2**31."""
    text = f"{seed}/{embodiment}/{task}/{attempt}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little") % 2**31


def record_episode(
    env: SimEnv,
    seed: int,
    *,
    time_limit_s: float | None = None,
    noise: DemoNoiseConfig | None = None,
    action_convention: str = ACTION_CONVENTION,
) -> tuple[dict[str, np.ndarray], str, bool]:
    """One scripted episode from `seed`: (frames for LeRobotWriter.add_episode, instruction, success).

    The expert runs through the closed-loop env (16-step chunks, 8 executed per query) until its plan is
    done; success is the task's check at the end. Every step is recorded with the command it sent, written in
    `action_convention` (lap/sim/conventions.py; the default stores the command as sent).
    """
    check_convention(action_convention)
    if not env.render:
        raise ValueError("record_episode: the env must render (SimEnv(..., render=True)): episodes carry images")
    instructions = env.task.instructions
    instruction = instructions[np.random.default_rng((seed, INSTRUCTION_STREAM)).integers(len(instructions))]
    spec = features(env.image_size, env.embodiment.num_joints)
    columns: dict[str, list] = {key: [] for key in spec}

    def keep(obs: Observation, command: np.ndarray) -> None:
        columns["observation.images.primary"].append(obs.image_primary)
        columns["observation.images.wrist"].append(obs.image_wrist)
        columns["observation.state.ee_pos"].append(obs.ee_pos)
        columns["observation.state.ee_quat"].append(matrix_to_quat(obs.ee_rot))
        columns["observation.state.gripper"].append([obs.gripper])
        columns["observation.state.joint_position"].append(obs.joints)
        columns["action"].append(native_action(action_convention, command, obs.ee_pos, obs.ee_rot))

    expert = ScriptedPolicy(horizon=EXPERT_HORIZON)
    limit = time_limit_s if time_limit_s is not None else env.task.time_limit_s
    max_steps = round(limit * env.fps)
    perturb = perturbation(noise, seed, env.fps, max_steps) if noise is not None and noise.enabled else None
    success, _ = rollout(
        env,
        expert,
        seed=seed,
        actions_per_query=EXPERT_ACTIONS_PER_QUERY,
        max_steps=max_steps,
        instruction=instruction,
        stop_on_success=False,
        on_step=keep,
        done=expert.finished,
        perturb=perturb,
    )
    frames = {key: np.asarray(values, dtype=_numpy_dtype(spec[key])) for key, values in columns.items()}
    return frames, instruction, success


def _numpy_dtype(spec: FeatureSpec) -> str:
    return "uint8" if spec.is_video else spec.dtype


def side_meta(
    env: SimEnv,
    *,
    held_out: bool,
    seed: int,
    episode_seeds: list[int],
    noise: DemoNoiseConfig | None = None,
    variety: VarietyConfig | None = None,
    embodiment: Embodiment | None = None,
    action_convention: str = ACTION_CONVENTION,
) -> dict[str, Any]:
    """The block's meta/lap.json; `embodiment`: the catalogue's (nominal) one when the env carries a drawn gripper."""
    e = embodiment or env.embodiment
    return {
        "embodiment": e.name,
        "task": env.task.name,
        "alignment": [list(row) for row in e.alignment],
        "held_out": held_out,
        "source": "robosuite",
        "cameras": {"primary": env.camera_info(e.primary_camera), "wrist": env.camera_info(e.wrist_camera)},
        "seed": seed,
        "episode_seeds": episode_seeds,
        "arm": e.arm,
        "gripper": e.gripper.model,
        "instructions": list(env.task.instructions),
        "action": ACTION_DOC if action_convention == ACTION_CONVENTION else ACTION_CONVENTIONS[action_convention],
        "demo_noise": (noise or DemoNoiseConfig()).model_dump(),
        "variety": (variety or VarietyConfig()).model_dump(mode="json"),
        "action_convention": action_convention,
        "fps": env.fps,
        "versions": {"robosuite": robosuite.__version__, "mujoco": mujoco.__version__},
    }


class _GripperEnvs:
    """The block's one rendering env, rebuilt when an episode draws another gripper (only one env renders at a
    time: SimEnv.close), with the episode's camera pose and link colours applied."""

    def __init__(self, embodiment: Embodiment, task: Task, *, image_size: int, fps: int) -> None:
        self.embodiment, self.task, self.image_size, self.fps = embodiment, task, image_size, fps
        self.env: SimEnv | None = None

    def get(self, draw: EpisodeVariety) -> SimEnv:
        if self.env is None or self.env.embodiment.gripper.model != draw.gripper:
            self.close()
            carried = with_gripper(self.embodiment, draw.gripper)
            self.env = SimEnv(carried, self.task, image_size=self.image_size, fps=self.fps, render=True)
            if carried is not self.embodiment:
                self._check_alignment()
        self.env.apply_variety(draw.camera_offset_m, draw.camera_tilt_deg, draw.link_colour_seed, draw.mount_height_m)
        return self.env

    def _check_alignment(self) -> None:
        """A drawn gripper must leave the grip site's frame as the catalogue's (the block has one alignment A)."""
        rot = self.env.reset(0).ee_rot
        if not np.array_equal(alignment_rule(rot), self.embodiment.alignment_matrix):
            raise ValueError(
                f"{self.embodiment.name} with {self.env.embodiment.gripper.model}: the grip site's frame gives "
                f"alignment {alignment_rule(rot).tolist()}, not the embodiment's {list(self.embodiment.alignment)}; "
                "leave this gripper out of sim.variety.grippers"
            )

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def record_block(
    embodiment: Embodiment,
    task: Task,
    root: str | Path,
    *,
    num_episodes: int,
    held_out: bool,
    image_size: int = 64,
    fps: int = 10,
    seed: int = 0,
    max_failure_rate: float = 0.2,
    noise: DemoNoiseConfig | None = None,
    variety: VarietyConfig | None = None,
    action_convention: str = ACTION_CONVENTION,
) -> BlockStats:
    """Record `num_episodes` successful demonstrations into a new dataset at `root` (replaced if present);
    `variety` draws each episode's gripper, wrist camera pose and link colours (None or off: the nominal robot);
    the `action` column is written in `action_convention` (sim.recording; lap/sim/conventions.py).

    Failed expert episodes are discarded; more than ceil(max_failure_rate * num_episodes / (1 - max_failure_rate))
    of them (a failure rate of max_failure_rate, rounded up to whole episodes) raise ValueError.
    """
    if num_episodes < 1:
        raise ValueError(f"{embodiment.name}/{task.name}: num_episodes must be >= 1, got {num_episodes}")
    check_convention(action_convention)
    start, start_cpu = time.perf_counter(), time.process_time()
    root = Path(root)
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    max_failures = math.ceil(num_episodes * max_failure_rate / (1.0 - max_failure_rate) - 1e-9)
    envs = _GripperEnvs(embodiment, task, image_size=image_size, fps=fps)
    writer = LeRobotWriter(
        partial, fps=fps, robot_type=embodiment.name, features=features(image_size, embodiment.num_joints)
    )
    seeds, attempts, steps = [], 0, 0
    try:
        while len(seeds) < num_episodes:
            if attempts - len(seeds) > max_failures:
                raise ValueError(
                    f"{embodiment.name}/{task.name}: the scripted expert failed {attempts - len(seeds)} of {attempts} "
                    f"attempts; max_failure_rate={max_failure_rate} allows {max_failures} for {num_episodes} episodes"
                )
            ep_seed = episode_seed(seed, embodiment.name, task.name, attempts)
            attempts += 1
            draw = draw_variety(variety, embodiment, ep_seed)
            env = envs.get(draw)
            frames, instruction, success = record_episode(
                env, ep_seed, noise=noise, action_convention=action_convention
            )
            if not success:
                logger.info("%s/%s: expert failed seed %d, discarded", embodiment.name, task.name, ep_seed)
                continue
            writer.add_episode(
                frames, task=instruction, meta=episode_columns(draw, env.link_rgba_mean(), fps, action_convention)
            )
            seeds.append(ep_seed)
            steps += len(frames["action"])
        writer.finalize()
        env = envs.get(nominal(embodiment))  # the catalogue's cameras
        recording = {"noise": noise, "variety": variety, "action_convention": action_convention}
        meta = side_meta(env, held_out=held_out, seed=seed, episode_seeds=seeds, embodiment=embodiment, **recording)
    except BaseException:
        writer.abort()
        raise
    finally:
        envs.close()
    (partial / SIDE_META).write_text(json.dumps(meta, indent=1) + "\n")
    shutil.rmtree(root, ignore_errors=True)
    partial.rename(root)
    return BlockStats(
        embodiment=embodiment.name,
        task=task.name,
        held_out=held_out,
        path=str(root),
        episodes=len(seeds),
        steps=steps,
        attempts=attempts,
        failures=attempts - len(seeds),
        seconds=time.perf_counter() - start,
        cpu_seconds=time.process_time() - start_cpu,
    )
