"""Asynchronous chunk execution with an injected inference delay (real-time chunking, docs/serving.md section 9).

`rollout` in lap/sim/closed_loop.py pauses physics while the policy thinks. Here a chunk queried at step t_q
arrives only at step t_q + d (d = delay_steps): meanwhile the robot keeps executing the chunk it has. Action k of
a chunk is the target of step t_q + k, so an arriving chunk is executed from index d. Modes:

    sync      today's rollout: physics paused during inference (d costs nothing), `interval` actions per query
    naive     async; switch to the new chunk on arrival
    ensemble  async; each step averages every arrived chunk's target for that step, ACT's temporal ensembling
              (weight exp(-m i), i = 0 the oldest chunk)
    rtc       async; the query carries the current chunk's unexecuted rest (the `rtc` request field), so the
              new chunk is sampled with its first d actions inpainted (lap/model/guidance.py)

Queries are issued every `interval` = max(actions_per_query, d) steps (at most one in flight). When the active
chunk runs out before the next arrives (d + interval > H) the chunk is late: the robot holds its last target;
held steps are counted (`late_steps`) and logged. Jerk is measured on the commanded positions at chunk
boundaries: the third difference |p_t - 3 p_{t-1} + 3 p_{t-2} - p_{t-3}| fps^3 (m/s^3) for the 3 steps t from the
switch on, averaged over a trial's switches.

Legend: H chunk horizon, K actions left in a chunk.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from lap.sim.env import Observation, SimEnv, chunk_targets

logger = logging.getLogger(__name__)

MODES = ("sync", "naive", "ensemble", "rtc")
ACT_ENSEMBLE_M = 0.01
"""ACT's temporal-ensembling rate m: weights exp(-m i) over the overlapping chunks, i = 0 the oldest."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class AsyncOutcome:
    seed: int
    mode: str
    delay_steps: int
    success: bool
    steps: int
    boundary_jerk: float  # mean |third difference| of commanded positions at chunk switches, m/s^3 (nan: none)
    num_boundaries: int
    late_steps: int  # steps the robot held its last target because the next chunk was late


@dataclasses.dataclass
class _Chunk:
    query_step: int
    arrival_step: int
    actions_H7: np.ndarray  # as the policy returned them (relative to the query's pose)
    state: np.ndarray  # the query's 10-D state
    pos_H3: np.ndarray
    rot_H33: np.ndarray
    open_H: np.ndarray


ChunkPolicy = Callable[[Observation, dict[str, Any] | None], np.ndarray]
"""(observation, rtc field or None) -> chunk [H, 7]; lap.serve.sim.ServedChunkPolicy.query is one."""


def _project_rotation(m_33: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m_33)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def _ensemble(chunks: list[_Chunk], step: int, m: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """ACT's weighted average of every chunk's target for `step` (chunks oldest first)."""
    weights = np.exp(-m * np.arange(len(chunks)))
    weights /= weights.sum()
    idx = [step - c.query_step for c in chunks]
    pos = sum(w * c.pos_H3[k] for w, c, k in zip(weights, chunks, idx, strict=True))
    rot = _project_rotation(sum(w * c.rot_H33[k] for w, c, k in zip(weights, chunks, idx, strict=True)))
    gripper = sum(w * float(c.open_H[k]) for w, c, k in zip(weights, chunks, idx, strict=True))
    return pos, rot, gripper >= 0.5


def boundary_jerk(pos_T3: np.ndarray, boundaries: list[int], fps: float) -> float:
    """Mean |p_t - 3 p_{t-1} + 3 p_{t-2} - p_{t-3}| fps^3 over t in [b, b + 3) for each switch step b (nan: none)."""
    jerks = []
    for b in boundaries:
        for t in range(b, b + 3):
            if 3 <= t < len(pos_T3):
                j = pos_T3[t] - 3 * pos_T3[t - 1] + 3 * pos_T3[t - 2] - pos_T3[t - 3]
                jerks.append(float(np.linalg.norm(j)) * fps**3)
    return float(np.mean(jerks)) if jerks else float("nan")


def _rtc_field(chunk: _Chunk, step: int, delay: int) -> dict[str, Any]:
    rest_K7 = chunk.actions_H7[step - chunk.query_step :]
    return {
        "prev_actions": rest_K7.astype(np.float32),
        "prev_state": chunk.state.astype(np.float32),
        "delay_steps": min(delay, len(rest_K7)),
    }


def _arrive(pending: _Chunk | None, step: int, chunks: list[_Chunk], boundaries: list[int]) -> _Chunk | None:
    if pending is not None and pending.arrival_step == step:
        chunks.append(pending)
        boundaries.append(step)
        return None
    return pending


def _query(env: SimEnv, policy: ChunkPolicy, active: _Chunk | None, step: int, delay: int, mode: str) -> _Chunk:
    """The chunk queried at `step` (arriving at step + delay); rtc mode sends the active chunk's unexecuted rest."""
    obs = env.observe()
    rtc = None
    if mode == "rtc" and active is not None and step - active.query_step < len(active.actions_H7):
        rtc = _rtc_field(active, step, delay)
    actions = np.asarray(policy(obs, rtc), dtype=np.float64)
    pos, rot, open_ = chunk_targets(obs, actions)
    return _Chunk(step, step + delay, actions, np.asarray(obs.state, np.float64), pos, rot, open_)


def async_rollout(
    env: SimEnv,
    policy: ChunkPolicy,
    *,
    seed: int,
    mode: str,
    delay_steps: int,
    actions_per_query: int,
    max_steps: int,
    ensemble_m: float = ACT_ENSEMBLE_M,
    reset: Callable[[int], None] | None = None,
) -> AsyncOutcome:
    """One trial of `policy` from env.reset(seed) in `mode` with inference delay `delay_steps` (module docstring)."""
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if delay_steps < 0:
        raise ValueError(f"delay_steps must be >= 0, got {delay_steps}")
    delay = 0 if mode == "sync" else delay_steps
    interval = max(actions_per_query, delay, 1)
    if reset is not None:
        reset(seed)
    obs = env.reset(seed)
    chunks: list[_Chunk] = []  # arrived chunks, oldest first
    pending: _Chunk | None = None
    positions, boundaries = [], []
    late = 0
    last: tuple[np.ndarray, np.ndarray, bool] = (obs.ee_pos, obs.ee_rot, bool(obs.state[-1] >= 0.5))
    success, step, next_query = False, 0, 0
    while step < max_steps and not success:
        pending = _arrive(pending, step, chunks, boundaries)  # an arrival frees the slot for this step's query
        if step == next_query and pending is None:
            pending = _query(env, policy, chunks[-1] if chunks else None, step, delay, mode)
            next_query = step + interval
        pending = _arrive(pending, step, chunks, boundaries)  # d = 0: at once
        live = [c for c in chunks if step - c.query_step < len(c.actions_H7)]
        if not live:
            late += bool(chunks)  # before the first chunk the robot waits at its start pose: not late
            if chunks:
                logger.info("seed %d step %d: next chunk late, holding the last target", seed, step)
            target = last
        elif mode == "ensemble":
            target = _ensemble(live, step, ensemble_m)
        else:
            c, k = live[-1], step - live[-1].query_step
            target = (c.pos_H3[k], c.rot_H33[k], bool(c.open_H[k]))
        chunks = live or chunks[-1:]
        env.step(target[0], target[1], target[2])
        positions.append(np.asarray(target[0], np.float64))
        last = target
        success = env.success()
        step += 1
    jerk = boundary_jerk(np.stack(positions), boundaries[1:], env.fps)  # the first chunk starts from rest
    return AsyncOutcome(
        seed=seed, mode=mode, delay_steps=delay_steps, success=success, steps=step, boundary_jerk=jerk,
        num_boundaries=max(0, len(boundaries) - 1), late_steps=late,
    )  # fmt: skip
