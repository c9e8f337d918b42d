"""The `sim` stage: record the embedded default dataset, scripted robosuite demonstrations.

Reads params.yaml `sim:` and writes one LeRobot v3.0 dataset per (embodiment, task) under
`<out_dir>/<embodiment>__<task>/` plus `<out_dir>/manifest.json` (episodes, steps, expert success
rate per embodiment, discarded failures) and, beside the output, `<out_dir>_metrics.json` (data/sim_metrics.json:
wall and CPU seconds, which differ on every run of the same recording). Each (embodiment, task) block is one Ray task: a
local Ray instance on this machine's cores, or the cluster when RAY_ADDRESS is set. Deterministic for
`sim.seed`: episode seeds depend only on (seed, embodiment, task, attempt).

    python -m pipelines.sim [--params params.yaml] [--set sim.training_episodes=4 ...] [--executor ray|local]
                            [--num-cpus N]
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from lap.config import Params, SimConfig
from lap.data.conventions import ACTION_CONVENTION
from lap.files import atomic_write_json, timings_path
from pipelines._stage import stage_main

logger = logging.getLogger("pipelines.sim")

MANIFEST = "manifest.json"
_TIMING_KEYS = ("seconds", "cpu_seconds")
"""What a block's row carries that differs on every run: written beside the output, not into its manifest."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class BlockJob:
    """One Ray task: record one (embodiment, task) dataset."""

    embodiment: str
    task: str
    held_out: bool
    num_episodes: int
    root: str
    image_size: int
    fps: int
    seed: int
    max_failure_rate: float
    noise: dict[str, float] | None = None  # sim.demo_noise's fields (training arms only)
    variety: dict[str, Any] | None = None  # sim.variety's fields (training arms only)
    action_convention: str = ACTION_CONVENTION  # sim.recording's (lap/sim/conventions.py)


def list_jobs(cfg: SimConfig) -> list[BlockJob]:
    """Every (embodiment, task) block with episodes to record, the largest first (they finish last)."""
    roles = [(e, False, cfg.training_episodes) for e in cfg.training_embodiments]
    roles += [(e, True, cfg.held_out_episodes) for e in cfg.held_out_embodiments]
    jobs = [
        BlockJob(
            embodiment=emb,
            task=task,
            held_out=held_out,
            num_episodes=n,
            root=str(Path(cfg.out_dir) / f"{emb}__{task}"),
            image_size=cfg.image_size,
            fps=cfg.fps_of(emb),
            seed=cfg.seed,
            max_failure_rate=cfg.max_failure_rate,
            noise=None if held_out else cfg.demo_noise.model_dump(),
            variety=None if held_out else cfg.variety.model_dump(mode="json"),
            action_convention=cfg.convention_of(emb),
        )
        for emb, held_out, n in roles
        for task in cfg.tasks
        if n > 0
    ]
    return sorted(jobs, key=lambda j: -j.num_episodes * (1.0 if j.task == "lift" else 1.8))  # lift is shortest


def record_job(job: BlockJob) -> dict[str, Any]:
    """Run one block (in a Ray worker or in this process); returns its manifest row."""
    # robosuite reads MUJOCO_GL at import: headless rendering on cluster workers too.
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from lap.sim import import_robosuite_quietly

    import_robosuite_quietly()
    from lap.sim.config import DemoNoiseConfig, VarietyConfig
    from lap.sim.embodiments import get_embodiment
    from lap.sim.recorder import record_block
    from lap.sim.tasks import get_task

    stats = record_block(
        get_embodiment(job.embodiment),
        get_task(job.task),
        job.root,
        num_episodes=job.num_episodes,
        held_out=job.held_out,
        image_size=job.image_size,
        fps=job.fps,
        seed=job.seed,
        max_failure_rate=job.max_failure_rate,
        noise=DemoNoiseConfig(**job.noise) if job.noise else None,
        variety=VarietyConfig(**job.variety) if job.variety else None,
        action_convention=job.action_convention,
    )
    return {**dataclasses.asdict(stats), "expert_success_rate": stats.expert_success_rate}


def _clear(out_dir: Path) -> None:
    """Remove a previous run's output; refuse to touch a directory this stage did not write."""
    if not out_dir.exists():
        return
    if any(out_dir.iterdir()) and not (out_dir / MANIFEST).is_file():
        raise ValueError(f"{out_dir}: exists, is not empty and has no {MANIFEST}; not overwriting it")
    shutil.rmtree(out_dir)


def summarize(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per-embodiment totals and the expert's success rate over all its attempts."""
    out: dict[str, dict[str, Any]] = defaultdict(lambda: {"episodes": 0, "steps": 0, "attempts": 0, "failures": 0})
    for row in rows:
        emb = out[row["embodiment"]]
        emb["held_out"] = row["held_out"]
        for key in ("episodes", "steps", "attempts", "failures"):
            emb[key] += row[key]
    for emb in out.values():
        emb["expert_success_rate"] = (emb["attempts"] - emb["failures"]) / emb["attempts"]
    return dict(out)


def run(params: Params) -> dict[str, Any]:
    """Record every block of the `sim` section and write the manifest; returns it."""
    from lap.tasks import run_tasks

    cfg = params.sim
    os.environ.setdefault("MUJOCO_GL", "egl")  # inherited by the local Ray workers
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    start = time.perf_counter()
    out_dir = Path(cfg.out_dir)
    jobs = list_jobs(cfg)
    if not jobs:
        raise ValueError("sim: nothing to record (no embodiments, no tasks, or zero episodes each)")
    _clear(out_dir)
    out_dir.mkdir(parents=True)
    logger.info("recording %d blocks (%d episodes) into %s", len(jobs), sum(j.num_episodes for j in jobs), out_dir)
    rows = run_tasks(
        record_job, jobs, executor=cfg.executor, num_cpus=cfg.num_cpus, desc="sim blocks", progress=cfg.progress
    )
    rows = sorted(rows, key=lambda r: (r["held_out"], r["embodiment"], r["task"]))
    timing = {
        "seconds": round(time.perf_counter() - start, 2),
        "cpu_seconds": round(sum(r["cpu_seconds"] for r in rows), 2),  # of the blocks, summed over workers
        "blocks": [{k: r[k] for k in ("embodiment", "task", *_TIMING_KEYS)} for r in rows],
    }
    rows = [{k: v for k, v in r.items() if k not in _TIMING_KEYS} for r in rows]
    manifest = {
        "stage": "sim",
        "out_dir": str(out_dir),
        "config": cfg.model_dump(mode="json"),
        "episodes": sum(r["episodes"] for r in rows),
        "steps": sum(r["steps"] for r in rows),
        "attempts": sum(r["attempts"] for r in rows),
        "discarded_failures": sum(r["failures"] for r in rows),
        "embodiments": summarize(rows),
        "blocks": rows,
    }
    atomic_write_json(out_dir / MANIFEST, manifest)
    atomic_write_json(timings_path(out_dir), timing)  # beside the output: the same recording keeps its hash
    logger.info(
        "sim: %d episodes, %d steps, %d discarded expert failures in %.0f s",
        manifest["episodes"],
        manifest["steps"],
        manifest["discarded_failures"],
        timing["seconds"],
    )
    return manifest | {k: timing[k] for k in ("seconds", "cpu_seconds")}


main = stage_main("sim", __doc__, run, logger, num_cpus=True)

if __name__ == "__main__":
    sys.exit(main())
