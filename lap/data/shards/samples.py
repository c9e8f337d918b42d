"""Episode -> LASamples (one per step t and copy, plus motion-prediction VQA items); their row format is
lap/data/rows.py.

Legend: T steps in the episode, N sample rows, H action horizon, S state dim (10).

Per step t (reference sections 1-3):
- actions: the H x 7 chunk of cumulative deltas relative to the pose at t (last-value padding),
  normalized with the global q01/q99 statistics and clipped to [-1, 1];
- motion and target_text: the net motion over the window (window_seconds at the episode's fps, or
  window_steps), written in the drawn frame: the end-effector frame with probability ee_frame_prob
  (by default only for episodes with a wrist camera, as the reference), else the base frame;
- idle: the text has no motion clause (masks the CE loss only);
- prompt: the LAP prompt with the state tokens of the normalized 10-D state;
- images: the primary and wrist frames resized with padding to image_size, as JPEG bytes.
A VQA item (rate vqa_rate per robot row) shows the frames at t and t + 2.5 s (both primary, or both
wrist with probability vqa_wrist_prob), asks a templated question and answers with the motion between
them. Every draw is a hash of (seed, source, episode, t, copy, purpose): a sample is the same whichever
block, worker or run builds it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lap.data.config import DataConfig, ShardsConfig
from lap.data.rows import resize_and_encode
from lap.hashing import stable_u64
from lap.language_action import (
    NormStats,
    action_chunk,
    build_prompt,
    build_vqa_prompt,
    is_idle,
    motion_to_text,
    normalize,
    prediction_offset_steps,
    reference_convention,
    state10,
    state_tokens,
    vqa_question,
    window_motion,
    window_steps_for,
)
from lap.language_action.config import LanguageActionConfig
from lap.types import Episode, LASample

# Purposes of the per-row draws: each gets its own hash stream.
_FRAME, _INSTRUCTION, _VQA, _VQA_CAMERA, _VQA_QUESTION, _VQA_FRAME = range(1, 7)
_MIX_T, _MIX_COPY, _MIX_PURPOSE = (np.uint64(c) for c in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9))


# --------------------------------------------------------------------------------------------------
# Hash-based draws
# --------------------------------------------------------------------------------------------------


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on uint64 arrays (wrapping arithmetic): a bijection that scrambles all bits."""
    x = x ^ (x >> np.uint64(30))
    x = x * np.uint64(0xBF58476D1CE4E5B9)
    x = x ^ (x >> np.uint64(27))
    x = x * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def row_hash(base: int, t: np.ndarray, copy: np.ndarray, purpose: int | np.ndarray) -> np.ndarray:
    """[N] uint64: one independent-looking 64-bit value per (t, copy, purpose)."""
    t = np.asarray(t, dtype=np.uint64)
    copy = np.asarray(copy, dtype=np.uint64)
    purpose = np.asarray(purpose, dtype=np.uint64)
    return _mix64(np.uint64(base) + t * _MIX_T + copy * _MIX_COPY + purpose * _MIX_PURPOSE)


def row_unit(base: int, t: np.ndarray, copy: np.ndarray, purpose: int) -> np.ndarray:
    """[N] float64 uniform in [0, 1): the top 53 bits of row_hash."""
    return (row_hash(base, t, copy, purpose) >> np.uint64(11)).astype(np.float64) * 2.0**-53


def episode_base(seed: int, source: str, episode_id: str, what: str = "sample") -> int:
    return stable_u64(what, seed, source, episode_id)


class _FrameCache:
    """JPEG bytes of an episode's frames, encoded on first use (subsampled sources use few of them)."""

    def __init__(self, frames_THW3: np.ndarray, spec: SampleSpec) -> None:
        self.frames, self.spec, self._jpeg = frames_THW3, spec, {}

    def __getitem__(self, t: int) -> bytes:
        if t not in self._jpeg:
            self._jpeg[t] = resize_and_encode(self.frames[t], self.spec.image_size, self.spec.jpeg_quality)
        return self._jpeg[t]


# --------------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class SampleSpec:
    """How samples are drawn from episodes (from the data, shards and language_action sections)."""

    horizon: int
    image_size: int
    jpeg_quality: int
    ee_frame_prob: float
    ee_frame_needs_wrist: bool
    use_paraphrases: bool
    vqa_rate: float  # VQA items per robot row: f / (1 - f) for a VQA share f of all rows
    vqa_wrist_prob: float
    seed: int
    lang: LanguageActionConfig

    @classmethod
    def from_config(cls, data: DataConfig, shards: ShardsConfig, lang: LanguageActionConfig) -> SampleSpec:
        return cls(
            horizon=data.action_horizon,
            image_size=shards.image_size,
            jpeg_quality=shards.jpeg_quality,
            ee_frame_prob=shards.ee_frame_prob,
            ee_frame_needs_wrist=shards.ee_frame_needs_wrist,
            use_paraphrases=shards.use_paraphrases,
            vqa_rate=shards.vqa_fraction / (1.0 - shards.vqa_fraction),
            vqa_wrist_prob=shards.vqa_wrist_prob,
            seed=shards.seed,
            lang=lang,
        )


def episode_state(ep: Episode) -> np.ndarray:
    """[T, 10] physical state: position, rot6d, and the measured gripper where the dataset has one."""
    gripper = ep.gripper_state if ep.gripper_state is not None else ep.gripper
    return state10(ep.ee_pos, ep.ee_rot, gripper)


def episode_chunks(ep: Episode, horizon: int, convention: str = "exact") -> np.ndarray:
    """[T, H, 7] physical flow-matching chunks (commanded gripper; commanded poses where the dataset has them).

    convention "reference": the measured poses, or the dataset's own per-step deltas where the reference
    chunks those (LIBERO: Episode.delta_actions, zero-padded)."""
    if convention == "reference":
        if ep.delta_actions is not None:
            return reference_convention.own_delta_chunk(ep.delta_actions, ep.gripper, horizon)
        return action_chunk(ep.ee_pos, ep.ee_rot, ep.gripper, horizon)
    return action_chunk(ep.ee_pos, ep.ee_rot, ep.gripper, horizon, ep.target_pos, ep.target_rot)


def _rows(copies_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step and copy index of every row: step t appears copies[t] times, as copies 0 .. copies[t] - 1."""
    t_N = np.repeat(np.arange(len(copies_T)), copies_T)
    first = np.repeat(np.cumsum(copies_T) - copies_T, copies_T)
    return t_N, np.arange(len(t_N)) - first


def _frames(ep: Episode, spec: SampleSpec, u_N: np.ndarray) -> np.ndarray:
    """[N] bool: row is written in the end-effector frame."""
    allowed = ep.has_wrist or not spec.ee_frame_needs_wrist
    return (u_N < spec.ee_frame_prob) & allowed


def _instructions(ep: Episode, spec: SampleSpec, u_N: np.ndarray) -> list[str]:
    choices = (ep.instruction, *ep.instructions) if spec.use_paraphrases else (ep.instruction,)
    return [choices[i] for i in np.minimum((u_N * len(choices)).astype(np.int64), len(choices) - 1)]


def episode_motions(ep: Episode, steps: int, frame: str, convention: str = "exact") -> np.ndarray:
    """[T, 7] language-action motions of every step over `steps`, in `frame`, by the convention's rules."""
    if convention == "reference":
        return reference_convention.window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, steps, frame, ep.dataset)
    return window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, steps, frame, alignment=ep.alignment)


def _motions(ep: Episode, steps: int, ee_N: np.ndarray, t_N: np.ndarray, convention: str) -> np.ndarray:
    motion = episode_motions(ep, steps, "base", convention)[t_N]
    if ee_N.any():
        ee = episode_motions(ep, steps, "end_effector", convention)
        motion[ee_N] = ee[t_N[ee_N]]
    return motion


def episode_samples(
    ep: Episode, *, source: str, copies: np.ndarray, spec: SampleSpec, norm: NormStats
) -> list[LASample]:
    """The rows of one episode: step t `copies[t]` times (0 drops it), then VQA items drawn from those rows."""
    T = len(ep)
    copies = np.asarray(copies, dtype=np.int64)
    if copies.shape != (T,) or (copies < 0).any():
        raise ValueError(f"{source} episode {ep.episode_id}: copies must be [{T}] non-negative integers")
    if ep.image_primary is None or len(ep.image_primary) != T:
        raise ValueError(f"{source} episode {ep.episode_id}: samples need the primary images of all {T} steps")
    t_N, c_N = _rows(copies)
    if len(t_N) == 0:
        return []
    base = episode_base(spec.seed, source, ep.episode_id)
    ee_N = _frames(ep, spec, row_unit(base, t_N, c_N, _FRAME))
    convention = spec.lang.convention
    motion_N7 = _motions(ep, window_steps_for(ep.fps, spec.lang), ee_N, t_N, convention)
    texts = motion_to_text(motion_N7, spec.lang)
    idle_N = is_idle(motion_N7, spec.lang)
    state_T = episode_state(ep)
    state_n_T = normalize(state_T, norm["state"])
    chunk_n_THD = normalize(episode_chunks(ep, spec.horizon, convention), norm["actions"])
    tokens = state_tokens(state_n_T[t_N], spec.lang.state_bins)
    instructions = _instructions(ep, spec, row_unit(base, t_N, c_N, _INSTRUCTION))
    primary = _FrameCache(ep.image_primary, spec)
    wrist = _FrameCache(ep.image_wrist, spec) if ep.image_wrist is not None else None
    out = []
    for n, (t, c) in enumerate(zip(t_N.tolist(), c_N.tolist(), strict=True)):
        frame = "end_effector" if ee_N[n] else "base"
        out.append(
            LASample(
                dataset=source,
                embodiment=ep.embodiment,
                episode_id=ep.episode_id,
                t=t,
                fps=float(ep.fps),
                instruction=instructions[n],
                frame=frame,
                prompt=build_prompt(instructions[n], frame, tokens[n], convention=convention),
                target_text=texts[n],
                motion=motion_N7[n].astype(np.float32),
                actions=chunk_n_THD[t].astype(np.float32),
                state=state_n_T[t].astype(np.float32),
                raw_state=state_T[t].astype(np.float32),
                idle=bool(idle_N[n]),
                is_vqa=False,
                image_primary=primary[t],
                image_wrist=wrist[t] if wrist is not None else None,
                copy=c,
            )
        )
    if spec.vqa_rate > 0:
        ctx = _VqaContext(ep, spec, base, state_T, state_n_T, chunk_n_THD, primary, wrist)
        out.extend(_vqa_samples(ctx, source, t_N, c_N, tokens))
    return out


@dataclasses.dataclass(frozen=True)
class _VqaContext:
    ep: Episode
    spec: SampleSpec
    base: int
    state_T: np.ndarray
    state_n_T: np.ndarray
    chunk_n_THD: np.ndarray
    primary: _FrameCache
    wrist: _FrameCache | None


def _vqa_samples(ctx: _VqaContext, source: str, t_N: np.ndarray, c_N: np.ndarray, tokens: list[str]) -> list[LASample]:
    """Motion-prediction items for the rows whose VQA draw falls below vqa_rate (at most 1)."""
    ep, spec = ctx.ep, ctx.spec
    pick = np.flatnonzero(row_unit(ctx.base, t_N, c_N, _VQA) < spec.vqa_rate)
    if len(pick) == 0:
        return []
    t_K, c_K = t_N[pick], c_N[pick]
    offset = prediction_offset_steps(ep.fps)
    t2_K = np.minimum(t_K + offset, len(ep) - 1)
    ee_K = _frames(ep, spec, row_unit(ctx.base, t_K, c_K, _VQA_FRAME))
    motion_K7 = _motions(ep, offset, ee_K, t_K, spec.lang.convention)  # the motion of the 2.5 s between the frames
    answers = motion_to_text(motion_K7, spec.lang)
    use_wrist = (row_unit(ctx.base, t_K, c_K, _VQA_CAMERA) < spec.vqa_wrist_prob) & (ctx.wrist is not None)
    question_seeds = row_hash(ctx.base, t_K, c_K, _VQA_QUESTION)
    out = []
    for k in range(len(pick)):
        t, t2, frame = int(t_K[k]), int(t2_K[k]), "end_effector" if ee_K[k] else "base"
        camera = ctx.wrist if use_wrist[k] else ctx.primary
        question = vqa_question(np.random.default_rng(int(question_seeds[k])), frame)
        out.append(
            LASample(
                dataset=source,
                embodiment=ep.embodiment,
                episode_id=ep.episode_id,
                t=t,
                fps=float(ep.fps),
                instruction=ep.instruction,
                frame=frame,
                prompt=build_vqa_prompt(question, tokens[pick[k]]),
                target_text=answers[k],
                motion=motion_K7[k].astype(np.float32),
                actions=ctx.chunk_n_THD[t].astype(np.float32),
                state=ctx.state_n_T[t].astype(np.float32),
                raw_state=ctx.state_T[t].astype(np.float32),
                idle=False,
                is_vqa=True,
                image_primary=camera[t],
                image_wrist=None,
                image_primary_2=camera[t2],
                copy=int(c_K[k]),
            )
        )
    return out
