"""Running a TrainJob: in this process (`local`) or as a Ray Train V2 TorchTrainer (`ray`).

Ray: ScalingConfig from train.ray (fractional CPUs per worker so that Ray Data keeps a budget),
RunConfig(name=run_key, storage_path) so that rerunning the same job resumes from its newest
checkpoint (V2's job-level restore), FailureConfig(max_failures) for worker-group restarts, and
CheckpointConfig(num_to_keep). Each worker runs `train_loop_per_worker`, which is lap.train.loop.train
with the Ray runtime and session. The final metrics are read from the final checkpoint's
trainer_state.json, not from Result.metrics (V2 keeps only metrics reported with a checkpoint).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lap.logs import setup_logging
from lap.tasks import start_ray
from lap.train import loop, parallel
from lap.train.checkpoint import TRAINER_STATE, TrainerState, policy_files
from lap.train.job import TrainJob
from lap.train.session import LocalSession, RaySession, complete_checkpoints

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Outcome:
    """A finished run: its final checkpoint (a local path or a storage URI) and trainer state."""

    checkpoint: str
    step: int
    metrics: dict[str, float]


def fit(job: TrainJob, *, callbacks: Sequence[Any] = ()) -> Outcome:
    """Train the job to its last step (resuming from its newest checkpoint, if any)."""
    if job.train.executor == "local":
        return fit_local(job)
    return fit_ray(job, callbacks=callbacks)


def fit_local(job: TrainJob) -> Outcome:
    """The loop in this process: world size 1, or one rank of a torchrun launch."""
    runtime = parallel.local_runtime(job.train.parallel)
    session = LocalSession(job.run_dir, job.train.ray.num_to_keep, runtime)
    state = loop.train(job, runtime, session)
    final = complete_checkpoints(job.run_dir)[-1]
    return Outcome(str(final), state.step, TrainerState.read(final).metrics)


# -- Ray Train -----------------------------------------------------------------------------------------


def train_loop_per_worker(config: dict[str, Any]) -> None:
    """The Ray Train worker entry point."""
    setup_logging()
    job = TrainJob.model_validate(config)
    run_dir = job.run_dir if "://" not in job.train.ray.storage_path else None
    loop.train(job, ray_runtime(job), RaySession(run_dir))


def ray_runtime(job: TrainJob) -> parallel.Runtime:
    import ray.train
    import ray.train.torch

    ctx = ray.train.get_context()
    device = ray.train.torch.get_device()
    cpus = None if job.train.ray.use_gpu else job.train.ray.cpus_per_worker
    return parallel.Runtime(ctx.get_world_rank(), ctx.get_world_size(), ctx.get_local_rank(), device, cpus)


def make_trainer(job: TrainJob, *, callbacks: Sequence[Any] = ()) -> Any:
    """The TorchTrainer of a job (not started)."""
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    cfg = job.train.ray
    resources = {"CPU": cfg.cpus_per_worker} | ({"GPU": 1} if cfg.use_gpu else {})
    return TorchTrainer(
        train_loop_per_worker,
        train_loop_config=job.to_config(),
        scaling_config=ScalingConfig(num_workers=cfg.num_workers, use_gpu=cfg.use_gpu, resources_per_worker=resources),
        run_config=RunConfig(
            name=job.run_key,
            storage_path=cfg.storage_path,
            failure_config=FailureConfig(max_failures=cfg.max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=cfg.num_to_keep),
            callbacks=list(callbacks),
        ),
    )


def ensure_ray() -> None:
    """Connect to $RAY_ADDRESS (set inside `ray job submit`), else start a local instance (retried when a loaded
    machine times out its start-up; lap.tasks.start_ray)."""
    import ray

    if not ray.is_initialized():
        start_ray(logging_level=logging.WARNING)


def fit_ray(job: TrainJob, *, callbacks: Sequence[Any] = ()) -> Outcome:
    ensure_ray()
    result = make_trainer(job, callbacks=callbacks).fit()
    if result.error is not None:
        raise RuntimeError(f"training run {job.run_key} failed: {result.error}") from result.error
    if result.checkpoint is None:
        raise RuntimeError(f"training run {job.run_key} finished without a checkpoint under {job.run_dir}")
    ckpt = result.checkpoint
    with ckpt.filesystem.open_input_stream(f"{ckpt.path}/{TRAINER_STATE}") as f:
        state = json.loads(f.read())
    uri = f"{job.train.ray.storage_path.rstrip('/')}/{job.run_key}/{Path(ckpt.path).name}"
    return Outcome(uri, int(state["step"]), dict(state["metrics"]))


# -- MLflow: the final checkpoint as run artifacts ---------------------------------------------------------


def log_checkpoint(job: TrainJob, checkpoint_dir: str | Path, artifact_path: str = "checkpoint") -> str | None:
    """Upload the policy files of a local checkpoint to the job's run (they reload with load_policy)."""
    from lap.tracking import make_client

    if job.run_id is None or not job.tracking.enabled or not job.train.log_checkpoint:
        return None
    client = make_client(job.tracking, Path(job.base_dir))
    for path in policy_files(Path(checkpoint_dir)):
        if path.is_dir():
            client.log_artifacts(job.run_id, str(path), f"{artifact_path}/{path.name}")
        else:
            client.log_artifact(job.run_id, str(path), artifact_path)
    client.set_tag(job.run_id, "checkpoint_uri", str(checkpoint_dir))
    log.info("logged checkpoint %s to MLflow run %s as %s/", checkpoint_dir, job.run_id, artifact_path)
    return artifact_path
