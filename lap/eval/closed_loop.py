"""Closed-loop zero-shot evaluation of a checkpoint in the simulator: success rates with intervals.

The checkpoint acts as the policy server runs it (lap.serve.policy.LapPolicy: observations through the
training data path, the flow from noise, unnormalization with the checkpoint's statistics, the safety
limits), wrapped as the simulator's chunk policy (lap.serve.sim.ServedChunkPolicy: the flow noise of
each query is seeded by (trial seed, query index)). Trial i of every (embodiment, task) starts from seed
`trials.seed + i` for every method, so all methods meet the same initial states and the same noise.

Each (embodiment, task) gets k/n with the Clopper-Pearson and the UMAU interval (lap.eval.intervals);
the UMAU draw U is a hash of (seed, method, embodiment, task), fixed before any trial runs. Seen and
unseen totals pool the trials of their tasks (an interval for the success probability averaged over
them, exact when the tasks share one).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lap.config import ClosedLoopEvalConfig, LanguageActionConfig, ServeConfig
from lap.eval.intervals import SuccessEstimate, estimate_success, randomization
from lap.eval.offline import EvalPolicy

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskSuccess:
    embodiment: str
    task: str
    seen: bool
    estimate: SuccessEstimate
    trials: tuple[dict[str, Any], ...]  # seed, success, steps, seconds (simulated), wall_seconds (the trial's own)
    videos: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "embodiment": self.embodiment,
            "task": self.task,
            "seen": self.seen,
            "estimate": self.estimate.to_dict(),
            "trials": list(self.trials),
            "videos": list(self.videos),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskSuccess:
        return cls(
            embodiment=d["embodiment"],
            task=d["task"],
            seen=bool(d["seen"]),
            estimate=SuccessEstimate.from_dict(d["estimate"]),
            trials=tuple(d["trials"]),
            videos=tuple(d["videos"]),
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class ClosedLoopResult:
    method: str
    tasks: tuple[TaskSuccess, ...]
    seen: SuccessEstimate | None  # trials of the seen embodiments pooled
    unseen: SuccessEstimate | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "tasks": [t.to_dict() for t in self.tasks],
            "seen": None if self.seen is None else self.seen.to_dict(),
            "unseen": None if self.unseen is None else self.unseen.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClosedLoopResult:
        pooled = {k: None if d[k] is None else SuccessEstimate.from_dict(d[k]) for k in ("seen", "unseen")}
        return cls(method=d["method"], tasks=tuple(TaskSuccess.from_dict(t) for t in d["tasks"]), **pooled)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PolicySource:
    """What a closed-loop worker loads: a lap checkpoint directory, or a built-in simulator policy by name
    (lap.sim.policies.make_policy: "scripted", "blind", "random"). Picklable, so trials can run as Ray tasks."""

    checkpoint: str | None = None
    use_ema: bool = True
    builtin: str | None = None

    def __post_init__(self) -> None:
        if (self.checkpoint is None) == (self.builtin is None):
            raise ValueError("PolicySource: give a checkpoint or a built-in policy name, not both or neither")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrialBlock:
    """Consecutive trials of one policy on one (embodiment, task): the unit a worker runs."""

    method: str
    source: PolicySource | None  # None: the in-process policy given to run_blocks
    embodiment: str
    task: str
    seen: bool
    first_seed: int
    num_trials: int
    num_videos: int  # the first trials of the block saved as mp4 under video_dir
    video_dir: str | None
    cfg: ClosedLoopEvalConfig


def chunk_policy(policy: EvalPolicy, cfg: ClosedLoopEvalConfig, lang: LanguageActionConfig | None, name: str) -> Any:
    """The checkpoint as a simulator chunk policy, through the serving path (no network). A loaded checkpoint
    (lap.train.checkpoint.LoadedPolicy, lang None) brings its own language_action settings and chunk format
    (LapPolicy.from_loaded); an in-process model without a config needs `lang`."""
    from lap.serve.policy import LapPolicy
    from lap.serve.sim import ServedChunkPolicy

    serve = ServeConfig(
        device="cpu" if next(policy.model.parameters()).device.type == "cpu" else "cuda",
        num_steps=cfg.flow_steps,
        rtc_beta=cfg.rtc_beta,
        default_frame=cfg.frame,
        jpeg_quality=cfg.jpeg_quality,
        safety=cfg.safety,
        warmup=False,
    )
    if lang is None:
        served = LapPolicy.from_loaded(policy, serve, info={"method": name})
    else:
        info = {"method": name}
        served = LapPolicy(policy.model, policy.tokenizer, policy.norm_stats, cfg=serve, lang=lang, info=info)
    return ServedChunkPolicy(served.infer, frame=cfg.frame, name=name)


@functools.lru_cache(maxsize=8)
def _loaded(checkpoint: str, use_ema: bool) -> Any:
    from lap.train.checkpoint import load_policy

    return load_policy(checkpoint, use_ema=use_ema, device="cpu")


def _sim_policy(block: TrialBlock, policy: EvalPolicy | None, lang: LanguageActionConfig | None) -> Any:
    from lap.sim.policies import make_policy

    if block.source is None:
        if policy is None or lang is None:
            raise ValueError(f"{block.method}: an in-process block needs the policy and its language_action settings")
        return chunk_policy(policy, block.cfg, lang, block.method)
    if block.source.builtin is not None:
        return make_policy(block.source.builtin)
    loaded = _loaded(block.source.checkpoint, block.source.use_ema)
    loaded.model.eval()
    return chunk_policy(loaded, block.cfg, None, block.method)


class _EnvCache:
    """The last SimEnv a worker process ran trials in, kept open for its next block of the same (embodiment, task,
    image size, fps, rendering): building one costs ~4 s (robosuite's model compilation), a 10-trial block ~50 s.
    Another key closes it first (one rendering env per process)."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.env: Any = None

    def get(
        self, embodiment: Any, task: Any, *, image_size: int, fps: int, render: bool, execution: str = "osc"
    ) -> Any:
        from lap.sim.env import SimEnv

        key = (embodiment.name, task.name, image_size, fps, render, execution)
        if key != self.key:
            self.close()
            ik = None
            if execution == "joint":
                from lap.serve.ik import sim_arm as ik
            self.env = SimEnv(
                embodiment, task, image_size=image_size, fps=fps, render=render, execution=execution, ik=ik
            )
            self.key = key
        return self.env

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
        self.env, self.key = None, None


_ENVS = _EnvCache()


def run_block(block: TrialBlock, policy: EvalPolicy | None = None, lang: LanguageActionConfig | None = None) -> list:
    """The block's trials (lap.sim.closed_loop.TrialOutcome each), in seed order.

    A block with a PolicySource runs in an env kept open for the process's next block (_EnvCache: a Ray worker
    keeps it; run_blocks closes it after in-process blocks); an in-process policy's block gets an env of its own."""
    import torch

    from lap.sim.closed_loop import evaluate
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.tasks import TASKS

    if block.source is not None:
        torch.set_num_threads(1)  # one trial stream per core: the tiny models' matmuls gain nothing from more
    trials = block.cfg.trials.model_copy(
        update={"seed": block.first_seed, "num_trials": block.num_trials, "num_videos": block.num_videos}
    )
    embodiment, task = EMBODIMENTS[block.embodiment], TASKS[block.task]
    size, fps = block.cfg.image_size, block.cfg.fps_of(block.embodiment)
    env = None
    if block.source is not None:
        env = _ENVS.get(embodiment, task, image_size=size, fps=fps, render=trials.render, execution=trials.execution)
    out = evaluate(
        _sim_policy(block, policy, lang), embodiment, task, trials, image_size=size, fps=fps,
        policy_name=block.method, video_dir=block.video_dir if block.num_videos else None, env=env,
    )  # fmt: skip
    return list(out.outcomes)


def plan_blocks(
    method: str,
    source: PolicySource | None,
    cfg: ClosedLoopEvalConfig,
    *,
    embodiments: Sequence[tuple[str, bool]] | None = None,
    num_trials: int | None = None,
    video_dir: str | Path | None = None,
) -> list[TrialBlock]:
    """The blocks of one policy's evaluation: every (embodiment, task) pair's trials, seeds trials.seed + i,
    split into runs of at most cfg.trials_per_task. num_trials overrides the per-pair counts (seen: cfg.seen_trials
    or trials.num_trials; unseen: trials.num_trials)."""
    from lap.sim.embodiments import EMBODIMENTS

    pairs = embodiments or [(e, True) for e in cfg.seen_embodiments] + [(e, False) for e in cfg.unseen_embodiments]
    blocks = []
    for name, seen in pairs:
        if name not in EMBODIMENTS:
            raise ValueError(f"closed loop: unknown embodiment {name!r}; known: {', '.join(EMBODIMENTS)}")
        n = num_trials or (cfg.seen_trials if seen and cfg.seen_trials else cfg.trials.num_trials)
        for task in cfg.tasks:
            for first in range(0, n, cfg.trials_per_task):
                count = min(cfg.trials_per_task, n - first)
                blocks.append(TrialBlock(
                    method=method, source=source, embodiment=name, task=task, seen=seen,
                    first_seed=cfg.trials.seed + first, num_trials=count,
                    num_videos=max(0, min(cfg.trials.num_videos - first, count)),
                    video_dir=None if video_dir is None else str(video_dir), cfg=cfg,
                ))  # fmt: skip
    return blocks


def run_blocks(
    blocks: Sequence[TrialBlock],
    *,
    executor: str = "local",
    num_cpus: int | None = None,
    policy: EvalPolicy | None = None,
    lang: LanguageActionConfig | None = None,
    progress: bool = False,
) -> list[list]:
    """Each block's outcomes: as Ray tasks (one core each, blocks with a PolicySource only) or in this process."""
    from lap.tasks import run_tasks

    if executor == "ray" and any(b.source is None for b in blocks):
        raise ValueError("closed loop: Ray workers load policies from a PolicySource; in-process policies run locally")
    fn = functools.partial(run_block, policy=policy, lang=lang) if executor == "local" else run_block
    try:
        return run_tasks(fn, list(blocks), executor=executor, num_cpus=num_cpus, desc="closed-loop trials",
                         progress=progress)  # fmt: skip
    finally:
        if executor == "local":
            _ENVS.close()  # this process may render with another env next (a Ray worker keeps its env)


def pooled_estimate(tasks: Sequence[TaskSuccess], *, seed: int, method: str, which: str, confidence: float) -> Any:
    """k/n over the given tasks' trials together (None when there are none)."""
    if not tasks:
        return None
    k, n = sum(t.estimate.successes for t in tasks), sum(t.estimate.trials for t in tasks)
    return estimate_success(k, n, u=randomization(seed, method, which, str(n)), confidence=confidence)


def summarize(
    blocks: Sequence[TrialBlock], outcomes: Sequence[Sequence[Any]], *, confidence: float = 0.95
) -> ClosedLoopResult:
    """One policy's blocks and their outcomes -> per (embodiment, task) k/n with intervals, seen and unseen pooled."""
    method, seed = blocks[0].method, blocks[0].cfg.trials.seed
    grouped: dict[tuple[str, str, bool], list[Any]] = {}
    for block, outs in zip(blocks, outcomes, strict=True):
        grouped.setdefault((block.embodiment, block.task, block.seen), []).extend(outs)
    results = []
    for (name, task, seen), outs in grouped.items():
        outs = sorted(outs, key=lambda o: o.seed)
        n, k = len(outs), sum(o.success for o in outs)
        u = randomization(seed, method, name, task, str(n))
        estimate = estimate_success(k, n, u=u, confidence=confidence)
        results.append(TaskSuccess(
            embodiment=name, task=task, seen=seen, estimate=estimate,
            trials=tuple({"seed": o.seed, "success": bool(o.success), "steps": int(o.steps),
                          "seconds": float(o.seconds), "wall_seconds": round(float(o.wall_seconds), 3)}
                         for o in outs),
            videos=tuple(o.video for o in outs if o.video),
        ))  # fmt: skip
        logger.info(
            "%s on %s/%s: %d/%d, 95%% CP [%.2f, %.2f]", method, name, task, k, n, estimate.cp_low, estimate.cp_high
        )
    return ClosedLoopResult(
        method=method,
        tasks=tuple(results),
        seen=pooled_estimate([t for t in results if t.seen], seed=seed, method=method, which="seen",
                             confidence=confidence),
        unseen=pooled_estimate([t for t in results if not t.seen], seed=seed, method=method, which="unseen",
                               confidence=confidence),
    )  # fmt: skip


def run_closed_loop(
    policy: EvalPolicy | PolicySource,
    cfg: ClosedLoopEvalConfig,
    lang: LanguageActionConfig | None,
    *,
    method: str,
    confidence: float = 0.95,
    embodiments: Sequence[tuple[str, bool]] | None = None,
    num_trials: int | None = None,
    video_dir: str | Path | None = None,
) -> ClosedLoopResult:
    """One policy's closed-loop evaluation: a loaded checkpoint (run in this process) or a PolicySource (run as
    cfg.executor says). embodiments: (name, seen) pairs; default the config's seen then unseen embodiments."""
    source = policy if isinstance(policy, PolicySource) else None
    blocks = plan_blocks(method, source, cfg, embodiments=embodiments, num_trials=num_trials, video_dir=video_dir)
    executor = cfg.executor if source is not None else "local"
    outcomes = run_blocks(blocks, executor=executor, num_cpus=cfg.num_cpus,
                          policy=None if source else policy, lang=lang)  # fmt: skip
    return summarize(blocks, outcomes, confidence=confidence)
