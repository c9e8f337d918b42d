"""The oracle: recorded demonstrations replayed through the evaluation chain, to prove the chain itself.

A recorded simulator episode's ground-truth chunks, as the shards store them (normalized and clipped),
are answered the way the policy server answers a model's chunk (lap.serve.policy.chunk_response:
unnormalized with the shards' statistics, then the safety limits), wrapped as the same simulator chunk
policy the evaluation uses (lap.serve.sim.ServedChunkPolicy: the request layout, the chunk-to-target
conversion of lap.sim.env.chunk_targets) and run by the same trial loop (lap.sim.closed_loop.run_trial:
actions per query, the task's time limit, its success check), from each episode's own seed. An episode
recorded with demonstrator noise (lap/sim/noise.py) is replayed under the same noise, so the
replay passes through the recorded states.

If the chain is right, the oracle succeeds in (almost) every episode the scripted expert succeeded in
when it was recorded: a model that learns the chunks exactly can then succeed too. If the chain breaks
anywhere (a sign, a frame, which pose a chunk describes, the statistics), the oracle fails.

    result = run_oracle("outputs/shards", "data/sim", "panda", "lift", trials)   # an EvalResult

Legend: T steps of an episode, H chunk length, D 7.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lap.config import ClosedLoopConfig, SafetyConfig
from lap.data.shard_files import iter_rows, load_manifest
from lap.language_action import NormStats
from lap.serve.policy import chunk_response
from lap.serve.request import parse_request
from lap.serve.sim import ServedChunkPolicy
from lap.types import ACTION_DIM

logger = logging.getLogger(__name__)

SIDE_META = "meta/lap.json"
"""The simulator's side file of a dataset (lap/sim/recorder.py): embodiment, task, episode seeds."""
NORM_STATS = "stats/global.json"
"""The statistics the shards were normalized with (what a checkpoint trained on them carries)."""


def _side_meta(sim_dir: str | Path, embodiment: str, task: str) -> dict[str, Any]:
    meta_path = Path(sim_dir) / f"{embodiment}__{task}" / SIDE_META
    if not meta_path.is_file():
        raise ValueError(f"{meta_path}: missing (no recorded {embodiment}/{task} dataset under {sim_dir})")
    return json.loads(meta_path.read_text())


def recorded_episodes(sim_dir: str | Path, embodiment: str, task: str) -> list[tuple[str, int]]:
    """(episode id as the shards name it, the seed it was recorded from) of every episode of one block."""
    block = f"{embodiment}__{task}"
    meta_path = Path(sim_dir) / block / SIDE_META
    seeds = _side_meta(sim_dir, embodiment, task).get("episode_seeds")
    if not isinstance(seeds, list) or not seeds:
        raise ValueError(f"{meta_path}: episode_seeds: expected a non-empty list of the recorded seeds")
    return [(f"{block}:{i}", int(seed)) for i, seed in enumerate(seeds)]


def load_chunks(shards_dir: str | Path, episode_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """Episode id -> float32 [T, H, D]: the normalized chunk of every step, from whichever split holds it.

    Raises ValueError when an episode, or a step of it, is not in the shards (a subsampled mixture)."""
    wanted = set(episode_ids)
    rows: dict[str, dict[int, np.ndarray]] = {e: {} for e in episode_ids}
    columns = ["episode_id", "t", "copy", "is_vqa", "actions"]
    for split in load_manifest(shards_dir)["splits"].values():
        for row in iter_rows(Path(shards_dir), split["files"], columns, 2**62):
            if row["episode_id"] in wanted and not row["is_vqa"] and row["copy"] == 0:
                rows[row["episode_id"]][int(row["t"])] = np.asarray(row["actions"], np.float32).reshape(-1, ACTION_DIM)
    chunks = {}
    for episode, steps in rows.items():
        if not steps:
            raise ValueError(f"{shards_dir}: episode {episode!r} is in none of the splits")
        missing = sorted(set(range(max(steps) + 1)) - set(steps))
        if missing:
            raise ValueError(f"{shards_dir}: episode {episode!r} lacks steps {missing[:5]} (a subsampled mixture?)")
        chunks[episode] = np.stack([steps[t] for t in range(len(steps))])
    return chunks


class RecordedChunks:
    """A policy in the server's sense (metadata, infer) whose "model" is a lookup of the recorded chunk.

    `episode` and `step` say which chunk answers the next request: the normalized chunk of that step (the
    last one past the episode's end), then the server's post-processing (chunk_response)."""

    def __init__(self, chunks: Mapping[str, np.ndarray], norm: NormStats, safety: SafetyConfig) -> None:
        self.chunks, self.norm, self.safety = dict(chunks), norm, safety
        self.episode: str | None = None
        self.step = 0

    @property
    def metadata(self) -> dict[str, Any]:
        horizon = next(iter(self.chunks.values())).shape[1]
        return {"server": "lap-oracle", "action_horizon": horizon, "action_dim": ACTION_DIM}

    def infer(self, request: dict[str, Any]) -> dict[str, Any]:
        if self.episode is None:
            raise ValueError("RecordedChunks: no episode selected (OraclePolicy.reset selects it by seed)")
        q = parse_request(request)
        chunks_THD = self.chunks[self.episode]
        return chunk_response(chunks_THD[min(self.step, len(chunks_THD) - 1)], q.state, self.norm, self.safety)


class OraclePolicy(ServedChunkPolicy):
    """The simulator chunk policy of the evaluation, answered by RecordedChunks: each trial seed replays the
    episode recorded from that seed."""

    def __init__(self, recorded: RecordedChunks, episodes: Sequence[tuple[str, int]], *, frame: str = "base") -> None:
        super().__init__(recorded.infer, frame=frame, name="oracle")
        self.recorded = recorded
        self.by_seed = {seed: episode for episode, seed in episodes}

    def reset(self, seed: int) -> None:
        super().reset(seed)
        if seed not in self.by_seed:
            raise ValueError(f"oracle: no recorded episode has seed {seed}")
        self.recorded.episode = self.by_seed[seed]

    def __call__(self, obs: Any) -> np.ndarray:
        self.recorded.step = obs.step
        return super().__call__(obs)


def run_oracle(
    shards_dir: str | Path,
    sim_dir: str | Path,
    embodiment: str,
    task: str,
    trials: ClosedLoopConfig,
    *,
    safety: SafetyConfig | None = None,
    image_size: int = 64,
    fps: int = 10,
    limit: int | None = None,
) -> Any:
    """Replay the first `limit` (all when None) recorded episodes of (embodiment, task) from their own seeds
    through the evaluation chain; returns the lap.sim.closed_loop.EvalResult (one outcome per episode).

    `trials` gives the actions per query, the time limit (None: the task's own) and rendering; its seed and
    trial count are replaced by the episodes' seeds."""
    from lap.sim.closed_loop import EvalResult, run_trial
    from lap.sim.config import DemoNoiseConfig
    from lap.sim.embodiments import get_embodiment
    from lap.sim.env import SimEnv
    from lap.sim.noise import perturbation
    from lap.sim.tasks import get_task

    episodes = recorded_episodes(sim_dir, embodiment, task)[:limit]
    recorded = RecordedChunks(
        load_chunks(shards_dir, [e for e, _ in episodes]),
        NormStats.load(Path(shards_dir) / NORM_STATS),
        safety or SafetyConfig(),
    )
    policy = OraclePolicy(recorded, episodes)
    spec = get_task(task)
    time_limit = trials.time_limit_s if trials.time_limit_s is not None else spec.time_limit_s
    # A demonstration recorded with demonstrator noise is replayed under the same noise: then the states are the
    # recorded ones, and its chunks (the expert's targets relative to those states) send the recorded commands.
    noise = DemoNoiseConfig(**(_side_meta(sim_dir, embodiment, task).get("demo_noise") or {}))
    outcomes = []
    with SimEnv(get_embodiment(embodiment), spec, image_size=image_size, fps=fps, render=True) as env:
        for episode, seed in episodes:
            perturb = perturbation(noise, seed, fps, round(time_limit * fps)) if noise.enabled else None
            outcome = run_trial(env, policy, seed=seed, actions_per_query=trials.actions_per_query,
                                time_limit_s=time_limit, perturb=perturb)  # fmt: skip
            logger.info("oracle %s seed %d: success=%s in %d steps", episode, seed, outcome.success, outcome.steps)
            outcomes.append(outcome)
    return EvalResult(embodiment=embodiment, task=task, policy="oracle", outcomes=tuple(outcomes))
