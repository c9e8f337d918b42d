"""Closed-loop evaluation: run a chunk policy for N seeded trials on one (embodiment, task).

Each query the policy receives an `Observation` and returns a chunk [H, 7] (lap/sim/policies.py);
the first `actions_per_query` actions are turned into absolute targets relative to the pose at the
query (target_k = (p_t + dp_k, R_t R(euler_k)), gripper open when >= 0.5) and executed one per control
step, as the reference's DROID client does (8 of 16). A trial ends at the task's success check or at
the time limit. Trial i uses seed `cfg.seed + i`, so every policy meets the same initial states.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np

from lap.data.video import VideoEncoder
from lap.language_action.geometry import matrix_to_axis_angle
from lap.sim.config import ClosedLoopConfig
from lap.sim.embodiments import Embodiment
from lap.sim.env import Observation, SimEnv, chunk_targets, command_vector
from lap.sim.policies import Policy, ScriptedPolicy
from lap.sim.tasks import Task

logger = logging.getLogger(__name__)

VIDEO_SCALE = 4
"""Rollout videos repeat each pixel this many times (the observations are 64 px)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrialOutcome:
    seed: int
    success: bool
    steps: int  # control steps executed (until success or the time limit)
    seconds: float  # simulated seconds, steps / fps
    wall_seconds: float
    video: str | None = None  # mp4 of the rollout, if saved
    tracking: Tracking | None = None  # commanded vs achieved end-effector path, when recorded


REACHED_MM = 1.0
"""A step's target counts as reached by the IK when its joint target's forward kinematics lie within this (mm; the
IK stops at 0.5 mm): what is left of the tracking error there is the controller's, not the target's feasibility
(a target past a joint limit, below the table, or more than a step's joint speed away is not reached)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tracking:
    """How closely the achieved end-effector path followed the commanded targets, over the executed steps: after
    step k the grip site's pose against target k (base frame). reached_*: the steps whose target the IK reached
    (execution "joint"; REACHED_MM)."""

    steps: int
    position_rms_mm: float
    position_max_mm: float
    rotation_rms_deg: float
    rotation_max_deg: float
    ik_position_max_mm: float | None = None  # largest IK residual of the joint targets (execution "joint")
    reached_steps: int | None = None
    reached_position_rms_mm: float | None = None
    reached_position_max_mm: float | None = None
    free_steps: int | None = None  # reached, and the robot touched nothing outside itself before or after the step
    free_position_rms_mm: float | None = None
    free_position_max_mm: float | None = None
    joint_path_rms_mm: float | None = None  # the achieved pose against the forward kinematics of the joint target
    joint_path_max_mm: float | None = None  # sent (execution "joint"): the controller's part, whatever the IK reached

    @classmethod
    def from_errors(
        cls,
        pos_err_m: list[float],
        rot_err_rad: list[float],
        ik_err_m: list[float],
        contact: list[bool] | None = None,
        joint_path_err_m: list[float] | None = None,
    ) -> Tracking:
        pos, rot = np.asarray(pos_err_m) * 1000.0, np.degrees(np.asarray(rot_err_rad))
        out = {}
        if ik_err_m:
            ik = np.asarray(ik_err_m) * 1000.0
            reached = pos[ik <= REACHED_MM]
            touched = np.asarray(contact if contact else [False] * len(pos), dtype=bool)
            touched[1:] |= touched[:-1]  # in contact at the step's start (the end of the one before) or its end
            free = pos[(ik <= REACHED_MM) & ~touched]
            out = {
                "ik_position_max_mm": float(ik.max()),
                "reached_steps": len(reached),
                "reached_position_rms_mm": _rms(reached),
                "reached_position_max_mm": float(reached.max()) if len(reached) else 0.0,
                "free_steps": len(free),
                "free_position_rms_mm": _rms(free),
                "free_position_max_mm": float(free.max()) if len(free) else 0.0,
            }
        if joint_path_err_m:
            path = np.asarray(joint_path_err_m) * 1000.0
            out |= {"joint_path_rms_mm": _rms(path), "joint_path_max_mm": float(path.max())}
        return cls(
            steps=len(pos),
            position_rms_mm=_rms(pos),
            position_max_mm=float(pos.max()) if len(pos) else 0.0,
            rotation_rms_deg=_rms(rot),
            rotation_max_deg=float(rot.max()) if len(rot) else 0.0,
            **out,
        )


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else 0.0


@dataclasses.dataclass
class TrackingLog:
    """Per executed step: position (m) and rotation (rad) error of the achieved pose against its target, and the
    IK residual of the step's joint target and the achieved position against that target's forward kinematics
    (execution "joint")."""

    position_m: list[float] = dataclasses.field(default_factory=list)
    rotation_rad: list[float] = dataclasses.field(default_factory=list)
    ik_position_m: list[float] = dataclasses.field(default_factory=list)
    contact: list[bool] = dataclasses.field(default_factory=list)
    joint_path_m: list[float] = dataclasses.field(default_factory=list)

    def record(
        self,
        env: SimEnv,
        pos: np.ndarray,
        rot: np.ndarray,
        ik_error_m: float | None = None,
        joint_target_pos: np.ndarray | None = None,
    ) -> None:
        ee_pos, ee_rot = env.ee_pose()  # reads the simulator state only
        self.position_m.append(float(np.linalg.norm(ee_pos - pos)))
        if joint_target_pos is not None:
            self.joint_path_m.append(float(np.linalg.norm(ee_pos - joint_target_pos)))
        self.rotation_rad.append(float(np.linalg.norm(matrix_to_axis_angle(rot.T @ ee_rot))))
        self.contact.append(env.robot_in_contact())
        if ik_error_m is not None:
            self.ik_position_m.append(float(ik_error_m))

    def summary(self) -> Tracking:
        return Tracking.from_errors(
            self.position_m, self.rotation_rad, self.ik_position_m, self.contact, self.joint_path_m
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalResult:
    embodiment: str
    task: str
    policy: str
    outcomes: tuple[TrialOutcome, ...]

    @property
    def num_successes(self) -> int:
        return sum(o.success for o in self.outcomes)

    @property
    def success_rate(self) -> float:
        return self.num_successes / len(self.outcomes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "embodiment": self.embodiment,
            "task": self.task,
            "policy": self.policy,
            "success_rate": self.success_rate,
            "trials": [_trial_dict(o) for o in self.outcomes],
        }


def _trial_dict(outcome: TrialOutcome) -> dict[str, Any]:
    d = dataclasses.asdict(outcome)
    if d["tracking"] is None:  # the osc default's records as before
        del d["tracking"]
    return d


def _check_chunk(chunk: Any, seed: int, step: int) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != 7 or chunk.shape[0] < 1:
        raise ValueError(f"trial seed {seed}, step {step}: policy returned shape {list(chunk.shape)}, expected [H, 7]")
    if not np.isfinite(chunk).all():
        raise ValueError(f"trial seed {seed}, step {step}: policy returned non-finite actions")
    return chunk


def _frame(obs: Observation) -> np.ndarray:
    return _pair(obs).repeat(VIDEO_SCALE, axis=0).repeat(VIDEO_SCALE, axis=1)


def write_mp4(path: str | Path, frames_NHW3: np.ndarray, fps: int) -> Path:
    """H.264 mp4 of uint8 RGB frames (PyAV)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _, height, width, _ = frames_NHW3.shape
    encoder = VideoEncoder(
        path, fps=fps, height=height, width=width, codec="libx264", crf=23, gop=12, pix_fmt="yuv420p"
    )
    encoder.write(frames_NHW3)
    encoder.close()
    return path


def rollout(
    env: SimEnv,
    policy: Policy,
    *,
    seed: int,
    actions_per_query: int,
    max_steps: int,
    instruction: str | None = None,
    stop_on_success: bool = True,
    on_step: Callable[[Observation, np.ndarray], None] | None = None,
    done: Callable[[Observation], bool] | None = None,
    perturb: Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    tracking: TrackingLog | None = None,
) -> tuple[bool, int]:
    """Run `policy` from `env.reset(seed)`; returns (success at the end, steps executed).

    Stops after `max_steps`, at success (if `stop_on_success`) or when `done(obs)` holds at a query.
    Observations are made at queries only, unless `on_step` is given: then at every step, and
    on_step(observation before the step, the policy's command) is called for each step. With `perturb`,
    perturb(step, position, rotation) is the target actually sent (the demonstrator noise of
    lap.sim.recorder), while on_step still gets the policy's own command. With `tracking`, the achieved
    end-effector pose after each step is compared with the policy's target of that step (a read of the state: the
    physics and the random draws are those of a run without it).
    """
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset(seed)
    obs = env.reset(seed, instruction)
    success = False
    while obs.step < max_steps and not (success and stop_on_success) and not (done is not None and done(obs)):
        chunk = _check_chunk(policy(obs), seed, obs.step)[:actions_per_query]
        pos_H3, rot_H33, open_H = chunk_targets(obs, chunk)
        current = obs
        steps = min(len(chunk), max_steps - obs.step)
        joint_H = None
        if env.execution == "joint":
            sent = [perturb(obs.step + k, pos_H3[k], rot_H33[k]) for k in range(steps)] if perturb else None
            solution = env.solve_joints(
                np.stack([p for p, _ in sent]) if sent else pos_H3[:steps],
                np.stack([r for _, r in sent]) if sent else rot_H33[:steps],
            )
            joint_H = solution.joints_HJ
        for k in range(steps):
            if joint_H is not None:
                command = command_vector(pos_H3[k], rot_H33[k], bool(open_H[k]))
                env.step_joints(joint_H[k], bool(open_H[k]))
            elif perturb is None:
                command = env.step(pos_H3[k], rot_H33[k], bool(open_H[k]))
            else:
                command = command_vector(pos_H3[k], rot_H33[k], bool(open_H[k]))
                env.step(*perturb(obs.step + k, pos_H3[k], rot_H33[k]), bool(open_H[k]))
            if tracking is not None:
                ik_error = solution.position_error_m_H[k] if joint_H is not None else None
                joint_pos = env.arm.forward(joint_H[k])[0] if joint_H is not None else None
                tracking.record(env, pos_H3[k], rot_H33[k], ik_error, joint_pos)
            success = env.success()
            if on_step is not None:
                on_step(current, command)
                current = env.observe()
            if success and stop_on_success:
                break
        obs = current if on_step is not None else env.observe()
    return success, obs.step


def run_trial(
    env: SimEnv,
    policy: Policy,
    *,
    seed: int,
    actions_per_query: int,
    time_limit_s: float,
    video_path: Path | None = None,
    perturb: Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    track: bool = False,
) -> TrialOutcome:
    """One evaluation trial: until the task's success check or the time limit; optionally an mp4 of it.
    `perturb` as in rollout (the oracle replays a noisy demonstration under its own noise). `track`: record the
    end-effector tracking (TrialOutcome.tracking; always with execution "joint")."""
    start = time.perf_counter()
    frames: list[np.ndarray] = []
    on_step = (lambda obs, _command: frames.append(_frame(obs))) if video_path is not None else None
    max_steps = max(1, round(time_limit_s * env.fps))
    tracking = TrackingLog() if track or env.execution == "joint" else None
    success, steps = rollout(
        env, policy, seed=seed, actions_per_query=actions_per_query, max_steps=max_steps, on_step=on_step,
        perturb=perturb, tracking=tracking,
    )  # fmt: skip
    if video_path is not None:
        frames.append(_frame(env.observe()))
        write_mp4(video_path, np.stack(frames), env.fps)
    return TrialOutcome(
        seed=seed,
        success=success,
        steps=steps,
        seconds=steps / env.fps,
        wall_seconds=time.perf_counter() - start,
        video=str(video_path) if video_path is not None else None,
        tracking=tracking.summary() if tracking is not None else None,
    )


def evaluate(
    policy: Policy,
    embodiment: Embodiment,
    task: Task,
    cfg: ClosedLoopConfig,
    *,
    image_size: int,
    fps: int,
    policy_name: str = "policy",
    video_dir: str | Path | None = None,
    env: SimEnv | None = None,
    ik: Callable[[SimEnv], Any] | None = None,
) -> EvalResult:
    """`cfg.num_trials` seeded trials of `policy`; the first `cfg.num_videos` are saved as mp4 under video_dir.

    `env`: an open SimEnv of this (embodiment, task, image size, fps, rendering) to run them in, left open (a
    trial depends on its seed only: env.reset draws everything from it); None: one made and closed here, with `ik`
    the IK solver of cfg.execution "joint" (lap.serve.ik.sim_arm)."""
    if video_dir is not None and cfg.num_videos and not cfg.render:
        raise ValueError("closed_loop.num_videos > 0 needs closed_loop.render: true (videos show the camera images)")
    time_limit = cfg.time_limit_s if cfg.time_limit_s is not None else task.time_limit_s
    outcomes = []
    owned = env is None
    if env is None:
        env = SimEnv(
            embodiment, task, image_size=image_size, fps=fps, render=cfg.render, execution=cfg.execution, ik=ik
        )
    elif (env.embodiment.name, env.task.name, env.image_size, env.fps, env.render, env.execution) != (
        embodiment.name, task.name, image_size, fps, cfg.render, cfg.execution
    ):  # fmt: skip
        given = (f"{env.embodiment.name}/{env.task.name} at {env.image_size} px, {env.fps} fps, render={env.render}, "
                 f"execution={env.execution}")  # fmt: skip
        raise ValueError(f"evaluate: the env given is {given}, not the trials' {embodiment.name}/{task.name}")
    with env if owned else contextlib.nullcontext(env):
        for i in range(cfg.num_trials):
            seed = cfg.seed + i
            video = None
            if video_dir is not None and i < cfg.num_videos:
                video = Path(video_dir) / f"{embodiment.name}__{task.name}__{policy_name}__seed{seed}.mp4"
            outcome = run_trial(
                env,
                policy,
                seed=seed,
                actions_per_query=cfg.actions_per_query,
                time_limit_s=time_limit,
                video_path=video,
            )
            logger.debug(
                "%s/%s seed %d: success=%s in %d steps",
                embodiment.name,
                task.name,
                seed,
                outcome.success,
                outcome.steps,
            )
            outcomes.append(outcome)
    result = EvalResult(embodiment=embodiment.name, task=task.name, policy=policy_name, outcomes=tuple(outcomes))
    logger.info(
        "%s on %s/%s: %d/%d successes", policy_name, embodiment.name, task.name, result.num_successes, len(outcomes)
    )
    return result


def demo_video(
    embodiment: Embodiment, task: Task, out: str | Path, *, seed: int = 0, size: int = 256, fps: int = 10
) -> tuple[Path, bool]:
    """An mp4 of one scripted episode (external | wrist view, `size` px each); returns (path, success)."""
    frames: list[np.ndarray] = []
    expert = ScriptedPolicy()
    with SimEnv(embodiment, task, image_size=size, fps=fps) as env:
        success, _ = rollout(
            env,
            expert,
            seed=seed,
            actions_per_query=8,
            max_steps=round(task.time_limit_s * fps),
            stop_on_success=False,
            on_step=lambda obs, _c: frames.append(_pair(obs)),
            done=expert.finished,
        )
        frames.append(_pair(env.observe()))
    return write_mp4(out, np.stack(frames), fps), success


def _pair(obs: Observation) -> np.ndarray:
    return np.concatenate([obs.image_primary, obs.image_wrist], axis=1)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def format_results(results: list[EvalResult]) -> str:
    """A plain-text table: one row per (embodiment, task), success rate with its 95% Wilson interval."""
    lines = [f"{'policy':<10} {'embodiment':<13} {'task':<11} {'success':>9} {'rate':>6} {'95% CI':>13} {'steps':>6}"]
    for r in results:
        lo, hi = wilson_interval(r.num_successes, len(r.outcomes))
        steps = np.mean([o.steps for o in r.outcomes])
        lines.append(
            f"{r.policy:<10} {r.embodiment:<13} {r.task:<11} {r.num_successes:>4}/{len(r.outcomes):<4} "
            f"{r.success_rate:>6.0%} {f'[{lo:.0%}, {hi:.0%}]':>13} {steps:>6.0f}"
        )
    return "\n".join(lines)


def tracking_summary(outcomes: Sequence[TrialOutcome]) -> dict[str, Any] | None:
    """Tracking over every executed step of the outcomes that recorded it: position RMS and max (mm), rotation
    RMS and max (deg), the largest IK residual (mm), and the position RMS and max over the steps whose target the
    IK reached (REACHED_MM) and over those of them without contact (free); None when none recorded it."""
    tracked = [o.tracking for o in outcomes if o.tracking is not None and o.tracking.steps]
    if not tracked:
        return None
    steps = attrgetter("steps")
    out = {"trials": len(tracked), "steps": sum(t.steps for t in tracked)}
    out |= _pool(tracked, "position", "mm", steps) | _pool(tracked, "rotation", "deg", steps)
    reached = [t for t in tracked if t.reached_steps is not None]
    if reached:
        out |= {"ik_position_max_mm": max(t.ik_position_max_mm for t in reached)}
        for which in ("reached", "free"):
            count = attrgetter(f"{which}_steps")
            out |= {f"{which}_steps": sum(count(t) for t in reached)} | _pool(reached, f"{which}_position", "mm", count)
    paths = [t for t in tracked if t.joint_path_rms_mm is not None]
    if paths:
        out |= _pool(paths, "joint_path", "mm", steps)
    return out


def _pool(tracked: list[Tracking], field: str, unit: str, count: Callable[[Tracking], int]) -> dict[str, float]:
    """{field_rms_unit: the RMS pooled over the steps count(t) of each, field_max_unit: the largest max}."""
    rms, top = attrgetter(f"{field}_rms_{unit}"), attrgetter(f"{field}_max_{unit}")
    return {
        f"{field}_rms_{unit}": _pooled_rms([(rms(t), count(t)) for t in tracked]),
        f"{field}_max_{unit}": max(top(t) for t in tracked),
    }


def _pooled_rms(rms_and_counts: list[tuple[float, int]]) -> float:
    total = sum(n for _, n in rms_and_counts)
    return float(np.sqrt(sum(r * r * n for r, n in rms_and_counts) / total)) if total else 0.0


def format_tracking(results: list[EvalResult]) -> str:
    """One row per (embodiment, task): the end-effector tracking over all executed steps (base frame), and over the
    steps whose target the IK reached."""
    lines = [f"{'embodiment':<13} {'task':<11} {'steps':>6} {'rms mm':>7} {'max mm':>7} {'max deg':>8} "
             f"{'reached':>8} {'rms mm':>7} {'max mm':>7}"]  # fmt: skip
    for r in results:
        t = tracking_summary(r.outcomes)
        if t is not None:
            lines.append(
                f"{r.embodiment:<13} {r.task:<11} {t['steps']:>6} {t['position_rms_mm']:>7.2f} "
                f"{t['position_max_mm']:>7.2f} {t['rotation_max_deg']:>8.3f} {t.get('reached_steps', 0):>8} "
                f"{t.get('reached_position_rms_mm', 0.0):>7.2f} {t.get('reached_position_max_mm', 0.0):>7.2f}"
            )
    return "\n".join(lines)
