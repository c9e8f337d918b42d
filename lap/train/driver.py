"""The driver side of a training run, shared by the pretrain, finetune and sweep entry points.

    job = pretrain_job(params, method, preset)      # resolved config, absolute paths, run key
    manifest = run(job, out_path)                     # MLflow run -> fit -> checkpoint artifact -> status -> JSON

The driver creates the MLflow run (lap.tracking.create_run, keyed by the run key so a retried driver
reuses it), hands its id to the workers in the job, logs the final checkpoint's policy files as the
run's `checkpoint/` artifacts, sets the final status, and writes the stage's small JSON manifest.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lap import tracking
from lap.config import ModelConfig, Params, TrainConfig
from lap.files import atomic_write_json
from lap.model.config import derive
from lap.train import launcher
from lap.train.job import TrainJob, make_job, model_for_method

log = logging.getLogger(__name__)


def pretrain_model(params: Params, method: str, preset: str | None = None) -> ModelConfig:
    """The model section with `preset`, the method's variant and its pretrain.model_overrides."""
    model = params.model
    if preset is not None and preset != model.preset:
        model = derive(model, preset=preset)
    return model_for_method(model, method, params.pretrain.model_overrides.get(method))


def pretrain_job(
    params: Params,
    method: str,
    preset: str | None = None,
    *,
    base_dir: Path,
    run_key: str | None = None,
    train: TrainConfig | None = None,
    stage: str = "pretrain",
    tags: dict[str, str] | None = None,
) -> TrainJob:
    return make_job(
        params,
        train or params.pretrain,
        pretrain_model(params, method, preset),
        stage=stage,
        method=method,
        base_dir=base_dir,
        run_key=run_key,
        tags=tags,
    )


def start_tracking(job: TrainJob, *, parent_run_id: str | None = None) -> TrainJob:
    """Create (or, for the same run key, find) the job's MLflow run and put its id into the job."""
    if not job.tracking.enabled:
        return job
    dataset = _dataset(Path(job.train.shards_dir))
    preset = job.model.preset or "custom"
    tags = tracking.run_tags(method=job.method, preset=preset, stage=job.stage, dataset=dataset, **job.tags)
    run_id = tracking.create_run(
        job.tracking,
        tracking.run_name(job.method, preset, job.run_key.rsplit("-", 1)[-1]),
        tags,
        parent_run_id,
        run_key=job.run_key,
        repo_dir=Path(job.base_dir),
    )
    return job.model_copy(update={"run_id": run_id})


def run(
    job: TrainJob,
    out: Path | None = None,
    *,
    parent_run_id: str | None = None,
    callbacks: Sequence[Any] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train the job end to end (tracking included) and write its manifest JSON to `out`."""
    job = start_tracking(job, parent_run_id=parent_run_id)
    started, status = time.monotonic(), "FAILED"
    try:
        outcome = launcher.fit(job, callbacks=callbacks)
        if "://" in outcome.checkpoint:
            log.warning("checkpoint %s is remote: MLflow gets its URI as a tag, not the files", outcome.checkpoint)
        else:
            launcher.log_checkpoint(job, outcome.checkpoint)
        status = "FINISHED"
    finally:
        if job.run_id is not None:
            tracking.set_terminated(job.tracking, job.run_id, status, base_dir=Path(job.base_dir))
    manifest = {
        "stage": job.stage,
        "method": job.method,
        "preset": job.model.preset,
        "run_key": job.run_key,
        "mlflow_run_id": job.run_id,
        "tracking_uri": job.tracking.uri if job.tracking.enabled else None,
        "checkpoint": outcome.checkpoint,
        "step": outcome.step,
        "metrics": outcome.metrics,
        "num_parameters": _num_parameters(job),
        "vlm": job.vlm_origin,
        "seconds": round(time.monotonic() - started, 1),
        **(extra or {}),
    }
    if out is not None:
        atomic_write_json(out, manifest)
        atomic_write_json(metrics_path(out), training_metrics(manifest))
        log.info("%s %s: step %d, checkpoint %s -> %s", job.stage, job.method, outcome.step, outcome.checkpoint, out)
    return manifest


def metrics_path(manifest_path: Path) -> Path:
    """Where the numbers of a manifest go for DVC (`metrics:` in dvc.yaml, tracked in git): metrics/<name>."""
    return Path(manifest_path).parent / "metrics" / Path(manifest_path).name


def training_metrics(manifest: dict[str, Any]) -> dict[str, float | int]:
    """The manifest's numbers only (final step, size, seconds, final metrics), so `dvc exp show` compares them."""
    return {"step": manifest["step"], "num_parameters": manifest["num_parameters"], "seconds": manifest["seconds"]} | {
        k: v for k, v in manifest["metrics"].items() if isinstance(v, int | float)
    }


def _dataset(shards_dir: Path) -> str:
    from lap.data.shard_files import load_manifest

    manifest = load_manifest(shards_dir)
    if "finetune" in manifest:
        embodiment = manifest["finetune"]["embodiment"] or "all"  # None: every episode of a fine-tuning mixture
        return f"{manifest['params']['data']['mixture']}/{embodiment}"
    return str(manifest["params"]["data"]["mixture"])


def _num_parameters(job: TrainJob) -> int:
    from lap.model.vla import build_model

    return build_model(job.model, device="meta").num_parameters()
