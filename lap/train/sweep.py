"""Sweeps: a grid of pre-training runs as one MLflow parent run with one child run per trial.

A grid (sweep.grids.<name>) is the cartesian product of its axes; each point is a set of params
overrides (`pretrain.optim.lr: 1e-4`, or a mapping of keys set together) applied to params.yaml, and
becomes one pre-training job with run key <sweep key>-tNN. Executors:

- tune: Ray Tune, one function trial per point (`tune.with_resources`, the trial itself holding
  sweep.cpus_per_trial CPUs), each running the job's TorchTrainer. Under Train V2 this replaces
  `Tuner(TorchTrainer)`, which no longer works.
- local: the trials one after another in this process, each at world size 1 (no Ray).

Each trial is a child of the parent run (tag mlflow.parentRunId) and logs its own params and metric
series; the parent records the grid, every trial's final metric and the best trial. Rerunning a sweep
resumes its trials (their run keys are fixed by the configuration) and logs no metric twice.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import time
from pathlib import Path
from typing import Any

from lap import tracking
from lap.config import Params, SweepGridConfig, apply_overrides
from lap.files import atomic_write_json
from lap.train import driver
from lap.train.job import TrainJob, fingerprint

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Trial:
    index: int
    overrides: dict[str, Any]  # dotted params key -> value

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.overrides.items())


def expand(grid: SweepGridConfig) -> list[Trial]:
    """Every point of the grid, in axis order (the last axis varies fastest)."""
    trials = []
    for index, point in enumerate(itertools.product(*grid.axes.values())):
        overrides: dict[str, Any] = {}
        for key, value in zip(grid.axes, point, strict=True):
            overrides |= dict(value) if isinstance(value, dict) else {key: value}
        trials.append(Trial(index, overrides))
    return trials


def trial_params(params: Params, trial: Trial) -> Params:
    """params.yaml with the trial's overrides (a ConfigError names any key that does not exist)."""
    return apply_overrides(params, [f"{k}={json.dumps(v)}" for k, v in trial.overrides.items()])


def trial_job(params: Params, grid_name: str, trial: Trial, *, sweep_key: str, base: Path) -> TrainJob:
    cfg, grid = params.sweep, params.sweep.grids[grid_name]
    p = trial_params(params, trial)
    train = p.pretrain.model_copy(update={"num_steps": cfg.num_steps or p.pretrain.num_steps})
    if cfg.executor == "local":
        train = train.model_copy(update={"executor": "local"})
    tags = {"sweep": grid_name, "trial": str(trial.index), **{f"sweep.{k}": str(v) for k, v in trial.overrides.items()}}
    preset = p.model.preset if "model.preset" in trial.overrides else grid.preset
    return driver.pretrain_job(
        p, grid.method, preset, base_dir=base, run_key=f"{sweep_key}-t{trial.index:02d}", train=train,
        stage="sweep", tags=tags,
    )  # fmt: skip


def sweep_key(params: Params, grid_name: str) -> str:
    p = params
    return f"sweep-{grid_name}-{fingerprint(p.sweep, p.pretrain, p.model, p.loader, p.language_action)}"


def run_sweep(params: Params, grid_name: str, *, base: Path, out: Path) -> dict[str, Any]:
    """Run every trial of the grid under one parent run; returns (and writes to `out`) the summary."""
    cfg, grid = params.sweep, params.sweep.grids[grid_name]
    key = sweep_key(params, grid_name)
    trials = expand(grid)
    jobs = [trial_job(params, grid_name, t, sweep_key=key, base=base) for t in trials]
    parent = _parent_run(jobs[0], grid_name, grid, key, len(trials))
    trial_dir = out.parent / out.stem
    log.info("sweep %s: %d trials (%s executor), parent run %s", grid_name, len(trials), cfg.executor, parent)
    status = "FAILED"
    try:
        if cfg.executor == "tune":
            _run_tune(jobs, parent, trial_dir, cfg.metric, cfg.max_concurrent_trials, cfg.cpus_per_trial, key)
        else:
            for job in jobs:
                driver.run(job, trial_dir / f"{job.run_key}.json", parent_run_id=parent)
        summary = _summarize(trials, jobs, trial_dir, grid_name, key, parent, cfg.metric)
        _log_parent(jobs[0], parent, summary, cfg.metric)
        status = "FINISHED"
    finally:
        if parent is not None:
            tracking.set_terminated(jobs[0].tracking, parent, status, base_dir=base)
    atomic_write_json(out, summary)
    return summary


def _parent_run(job: TrainJob, grid_name: str, grid: SweepGridConfig, key: str, num_trials: int) -> str | None:
    if not job.tracking.enabled:
        return None
    tags = {"stage": "sweep", "grid": grid_name, "method": grid.method, "num_trials": str(num_trials)}
    return tracking.create_run(job.tracking, f"sweep-{grid_name}", tags, run_key=key, repo_dir=Path(job.base_dir))


def _run_tune(
    jobs: list[TrainJob], parent: str | None, trial_dir: Path, metric: str, concurrency: int, cpus: float, key: str
) -> None:
    from ray import tune

    from lap.train.launcher import ensure_ray

    ensure_ray()

    def trainable(config: dict[str, Any]) -> None:
        job = TrainJob.model_validate(config["job"])
        manifest = driver.run(job, trial_dir / f"{job.run_key}.json", parent_run_id=parent)
        tune.report({"score": manifest["metrics"].get(metric, float("nan")), "step": manifest["step"]})

    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": cpus}),
        param_space={"job": tune.grid_search([j.to_config() for j in jobs])},
        tune_config=tune.TuneConfig(max_concurrent_trials=concurrency),
        run_config=tune.RunConfig(name=key, storage_path=jobs[0].train.ray.storage_path),
    )
    results = tuner.fit()
    failed = [r for r in results if r.error is not None]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(jobs)} sweep trials failed; first error: {failed[0].error}")


def _summarize(
    trials: list[Trial], jobs: list[TrainJob], trial_dir: Path, grid: str, key: str, parent: str | None, metric: str
) -> dict[str, Any]:
    entries = []
    for trial, job in zip(trials, jobs, strict=True):
        manifest = json.loads((trial_dir / f"{job.run_key}.json").read_text())
        entries.append(
            {
                "index": trial.index,
                "overrides": trial.overrides,
                "run_key": job.run_key,
                "mlflow_run_id": manifest["mlflow_run_id"],
                "checkpoint": manifest["checkpoint"],
                "metric": manifest["metrics"].get(metric),
                "metrics": manifest["metrics"],
            }
        )
    scored = [e for e in entries if e["metric"] is not None]
    best = min(scored, key=lambda e: e["metric"]) if scored else None
    best_entry = None if best is None else {k: best[k] for k in ("index", "overrides", "run_key", "metric")}
    return {"grid": grid, "sweep_key": key, "mlflow_parent_run_id": parent, "metric": metric,
            "best": best_entry, "trials": entries}  # fmt: skip


def _log_parent(job: TrainJob, parent: str | None, summary: dict[str, Any], metric: str) -> None:
    if parent is None:
        return
    from mlflow.entities import Metric

    client = tracking.make_client(job.tracking, Path(job.base_dir))
    now_ms = int(time.time() * 1000)
    values = [(f"trials/{metric}", e["metric"], e["index"]) for e in summary["trials"] if e["metric"] is not None]
    if summary["best"] is not None:
        values.append((f"best/{metric}", summary["best"]["metric"], 0))
    fresh = tracking.unlogged(client, parent, [Metric(key, float(v), now_ms, step) for key, v, step in values])
    if fresh:  # a rerun of the sweep finds them all logged
        client.log_batch(parent, metrics=fresh)
    if summary["best"] is not None:
        client.set_tag(parent, "best_trial", str(summary["best"]["index"]))
        client.set_tag(parent, "best_run_key", summary["best"]["run_key"])
    client.log_dict(parent, summary, "sweep.json")
