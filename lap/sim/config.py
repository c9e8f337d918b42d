"""The `sim` section: robosuite demonstrations (the embedded default's data), demonstrator noise, and the
closed-loop trials of `lap sim eval`; embodiment and task names are checked against lap/sim's catalogue."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from lap.data.conventions import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.sections import FieldError, Section
from lap.sim.embodiments import EMBODIMENTS, GRIPPERS, HELD_OUT_ARMS, TRAINING_ARMS
from lap.sim.tasks import TASKS


def check_arms_and_tasks(section: Section, arm_fields: tuple[str, str], *, what: str) -> None:
    """The two embodiment lists of `section` (arm_fields) and its `tasks` name catalogue entries
    (lap/sim/embodiments.py, lap/sim/tasks.py), and no arm is in both lists (`what` names the two roles)."""
    for field in arm_fields:
        for name in getattr(section, field):
            if name not in EMBODIMENTS:
                raise FieldError(field, f"unknown embodiment {name!r}; known: {', '.join(EMBODIMENTS)}")
    for name in section.tasks:
        if name not in TASKS:
            raise FieldError("tasks", f"unknown task {name!r}; known: {', '.join(TASKS)}")
    both = set(getattr(section, arm_fields[0])) & set(getattr(section, arm_fields[1]))
    if both:
        raise FieldError(arm_fields[1], f"embodiments both {what}: {sorted(both)}")


class ClosedLoopConfig(Section):
    num_trials: int = Field(20, gt=0)
    """Seeded trials per (embodiment, task)."""
    actions_per_query: int = Field(4, gt=0)
    """Actions of each predicted chunk executed before the policy is queried again (reference: 8 of 16; fewer
    re-plan more often: docs/experiments.md, "Actions executed per query")."""
    time_limit_s: float | None = Field(None, gt=0)
    """Simulated seconds before a trial counts as failed. None: the task's own (lift 10, stack and pick_place 16)."""
    seed: int = Field(1000, ge=0)
    """Trial i starts from seed + i; apart from the demonstrations' seeds, equal for every policy."""
    num_videos: int = Field(2, ge=0)
    """Trials per (embodiment, task) saved as mp4 when a video directory is given."""
    render: bool = True
    """Render the cameras; false gives observations without images (for policies that do not look)."""
    execution: Literal["osc", "joint"] = "osc"
    """How the arm executes the targets: osc, robosuite's OSC_POSE controller on the end-effector targets; joint, its
    JOINT_POSITION controller on joint targets solved by inverse kinematics (lap.serve.ik, docs/sim.md)."""


class DemoNoiseConfig(Section):
    """Demonstrator noise of the training arms' recordings (DART, Laskey et al. 2017; lap/sim/noise.py draws it): the
    expert's targets are sent with a smooth random offset while the recorded action stays the expert's own
    target, so the data shows how to get back to the expert's path. 0 (the default) records the plain expert."""

    translation_m: float = Field(0.0, ge=0, le=0.05)
    """Stationary std of the position offset per axis, m."""
    rotation_deg: float = Field(0.0, ge=0, le=20)
    """Stationary std of the rotation offset per axis (a rotation vector in the gripper frame), degrees."""
    correlation_s: float = Field(0.5, gt=0)
    """Correlation time of the offsets (an Ornstein-Uhlenbeck process), s."""

    @property
    def enabled(self) -> bool:
        return self.translation_m > 0 or self.rotation_deg > 0


class VarietyConfig(Section):
    """Per-episode training variety of the training arms' demonstrations (lap/sim/variety.py draws it from each
    episode's seed, on a stream of its own): the gripper model, the wrist camera's pose, the arm's link colours and
    the mount's height.
    Every field at its "none" value (the default) records the catalogue's nominal robot, bit-identical to a
    recording without this section; held-out arms are always recorded nominal."""

    grippers: dict[str, tuple[str, ...]] = {}
    """Training arm -> robosuite gripper classes (lap/sim/embodiments.py GRIPPERS) drawn uniformly per episode, e.g.
    {panda: [PandaGripper, RethinkGripper]}. An arm not listed keeps its own gripper. A gripper that a held-out
    embodiment carries is refused: the held-out robots must stay unseen in their gripper."""
    camera_offset_m: float = Field(0.0, ge=0, le=0.03)
    """Largest offset of the wrist camera's position per axis (its parent body frame), m, drawn uniformly."""
    camera_tilt_deg: float = Field(0.0, ge=0, le=20)
    """Largest tilt of the wrist camera about its own x and y axes, degrees, each drawn uniformly."""
    link_colours: bool = False
    """Jitter the rgb of the arm's link geoms per episode (one draw per link body, +-0.25 per channel:
    lap/sim/env.py LINK_JITTER)."""
    mount_height_m: float = Field(0.0, ge=0, le=0.05)
    """Largest change of the robot's mount height (arm and mount together), m, drawn uniformly in [-m, m]."""

    @property
    def enabled(self) -> bool:
        moves = self.camera_offset_m > 0 or self.camera_tilt_deg > 0 or self.mount_height_m > 0
        return bool(self.grippers) or moves or self.link_colours


PHYSICS_HZ = 500
"""The simulator's physics rate (lap.sim.env.SimEnv: robosuite's 2 ms step): every control rate must divide it."""


def check_fps(fps: int, field: str) -> None:
    """FieldError on `field` unless `fps` is a positive divisor of PHYSICS_HZ."""
    if fps <= 0 or PHYSICS_HZ % fps:
        raise FieldError(field, f"fps must divide {PHYSICS_HZ} (the physics rate), got {fps}")


class RecordingConfig(Section):
    """One embodiment's own control rate and native action convention (docs/sim.md, "Rates and action
    conventions"): the heterogeneity of a real mixture, which the `sim` table entry standardizes away."""

    fps: int | None = Field(None, gt=0)
    """Its control and recording rate (Hz); must divide the 500 Hz physics. None: sim.fps."""
    action_convention: str = ACTION_CONVENTION
    """How its `action` column is written: one of lap/data/readers/variety.py ACTION_CONVENTIONS (delta or absolute
    targets, base or grip-site frame, gripper -1/+1 or 0/1)."""

    @model_validator(mode="after")
    def _known(self) -> RecordingConfig:
        if self.fps is not None:
            check_fps(self.fps, "fps")
        if self.action_convention not in ACTION_CONVENTIONS:
            known = ", ".join(ACTION_CONVENTIONS)
            raise FieldError("action_convention", f"unknown convention {self.action_convention!r}; known: {known}")
        return self


class SimConfig(Section):
    out_dir: str = "data/sim"
    """One LeRobot v3.0 dataset per (embodiment, task), <out_dir>/<embodiment>__<task>/, and manifest.json."""
    training_embodiments: tuple[str, ...] = TRAINING_ARMS
    """Arms whose demonstrations are training data (lap/sim/embodiments.py)."""
    held_out_embodiments: tuple[str, ...] = HELD_OUT_ARMS
    """Arms recorded as held out (meta/lap.json held_out: true): evaluation and fine-tuning data only."""
    tasks: tuple[str, ...] = ("lift",)
    """Tasks recorded on every arm (lap/sim/tasks.py; stack and pick_place besides)."""
    training_episodes: int = Field(65, ge=0)
    """Successful demonstrations per (training arm, task): 60 to train on, data.val_episodes (5) to validate."""
    held_out_episodes: int = Field(10, ge=0)
    """Successful demonstrations per (held-out arm, task): the eval shards and the fine-tuning data."""
    image_size: int = Field(64, ge=8)
    """Camera images are image_size x image_size (64: the CPU presets)."""
    fps: int = Field(10, gt=0)
    """Control and recording rate; must divide the 500 Hz physics rate."""
    seed: int = 0
    """Seed of every demonstration (placement, joint noise, expert style, instruction)."""
    max_failure_rate: float = Field(0.2, ge=0, lt=1)
    """Expert failures (discarded, counted in the manifest) a block may have, as a fraction of its attempts (rounded
    up to whole episodes); more fail the stage."""
    demo_noise: DemoNoiseConfig = DemoNoiseConfig()
    """Demonstrator noise on the training arms' recordings (held-out arms are recorded clean: they are the
    evaluation and fine-tuning data)."""
    variety: VarietyConfig = VarietyConfig()
    """Per-episode gripper, wrist camera, link colour and mount height variety of the training arms (off in the
    default; docs/sim.md, "Training variety")."""
    recording: dict[str, RecordingConfig] = {}
    """Embodiment -> its own recording rate and native action convention, e.g. {ur5e: {fps: 20, action_convention:
    ee_delta_ee}}; an embodiment not listed records at sim.fps in ee_absolute_base (the default: none listed)."""
    executor: Literal["ray", "local"] = "ray"
    """ray: one Ray task per (embodiment, task) block (the cluster when RAY_ADDRESS is set); local: this process."""
    num_cpus: int | None = Field(None, ge=1)
    """CPUs of the local Ray instance; None: every core. Ignored when RAY_ADDRESS is set."""
    progress: bool = True
    """Show a progress bar over blocks."""
    closed_loop: ClosedLoopConfig = ClosedLoopConfig()
    """`lap sim eval` and the closed-loop evaluation."""

    @model_validator(mode="after")
    def _known_names(self) -> SimConfig:
        check_arms_and_tasks(self, ("training_embodiments", "held_out_embodiments"), what="training and held out")
        if self.image_size % 2:
            raise FieldError("image_size", f"image_size must be even (video), got {self.image_size}")
        check_fps(self.fps, "fps")
        check_variety_grippers(self.variety, self.training_embodiments, self.held_out_embodiments)
        arms = (*self.training_embodiments, *self.held_out_embodiments)
        for arm in self.recording:
            if arm not in arms:
                raise FieldError(f"recording.{arm}", f"{arm!r} is not recorded; expected one of {', '.join(arms)}")
        return self

    def fps_of(self, embodiment: str) -> int:
        """The rate `embodiment` is recorded at: its sim.recording fps, else sim.fps."""
        own = self.recording.get(embodiment)
        return own.fps if own is not None and own.fps is not None else self.fps

    def convention_of(self, embodiment: str) -> str:
        """The native action convention `embodiment` is recorded in."""
        own = self.recording.get(embodiment)
        return own.action_convention if own is not None else ACTION_CONVENTION


def check_variety_grippers(variety: VarietyConfig, training: tuple[str, ...], held_out: tuple[str, ...]) -> None:
    """variety.grippers names training arms and catalogue grippers, none of them a held-out embodiment's."""
    held_out_grippers: dict[str, list[str]] = {}
    for name in held_out:
        held_out_grippers.setdefault(EMBODIMENTS[name].gripper.model, []).append(name)
    for arm, models in variety.grippers.items():
        field = f"variety.grippers.{arm}"
        if arm not in training:
            raise FieldError(field, f"{arm!r} is not a training embodiment; expected one of {', '.join(training)}")
        if not models:
            raise FieldError(field, "expected at least one gripper (leave the arm out to keep its own)")
        for model in models:
            if model not in GRIPPERS:
                raise FieldError(field, f"unknown gripper {model!r}; known: {', '.join(GRIPPERS)}")
            if model in held_out_grippers:
                raise FieldError(
                    field,
                    f"{model} is the gripper of held-out embodiments {held_out_grippers[model]}; training "
                    "grippers must differ from every held-out robot's",
                )
