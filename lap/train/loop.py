"""The training loop: the same function at world size 1 under plain `python` and on every Ray Train worker.

    train(job, runtime, session)
      assets      tokenizers, statistics and manifest of the shards
      build_run   model (+ fine-tuning init), DDP / FSDP2 wrapper, AdamW, schedule, EMA
      resume      the session's newest checkpoint: weights, optimizer, EMA, step, data position, RNG
      loop        train_step on this rank's micro-batches, then after_step: log, validate, checkpoint

MLflow: rank 0 reopens the run the driver created (job.run_id) on every attempt, so a restarted
worker group appends to the same run; params are logged once (a retry logs identical values), and so is
each metric step (the steps a restart repeats after its checkpoint are not logged again: Tracker.log_metrics).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import time
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from lap.model.vla import LapModel, build_model
from lap.model.weights import load_vlm_weights
from lap.tracking import Tracker
from lap.train import checkpoint, inputs, parallel, step, validation
from lap.train.checkpoint import TrainerState
from lap.train.job import TrainJob
from lap.train.metrics import Meter
from lap.train.optim import Ema, build_optimizer, build_scheduler
from lap.train.session import Session

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Run:
    """The trainable pieces of one run."""

    module: nn.Module  # the wrapped PolicyModule every call goes through
    model: LapModel  # the same weights, unwrapped
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    ema: Ema | None


def train(job: TrainJob, runtime: parallel.Runtime, session: Session) -> TrainerState:
    """Train until job.train.num_steps optimizer steps; returns the final state (with the last metrics)."""
    threads = parallel.set_threads(job.train.num_threads, runtime)
    assets = inputs.load_assets(job)
    run = build_run(job, assets, runtime)
    state = resume(session, run, runtime)
    batches = inputs.TrainBatches(job, assets, runtime, state.data_position)
    log.info(
        "%s %s: %d params, rank %d/%d (%s, %d threads), %d micro-batches/step, from step %d to %d",
        job.stage, job.method, run.model.num_parameters(), runtime.rank, runtime.world_size,
        parallel.strategy(job.train.parallel, runtime), threads, batches.accumulation, state.step, job.train.num_steps,
    )  # fmt: skip
    with Tracker(job.tracking, job.run_id, rank=runtime.rank, base_dir=Path(job.base_dir)) as tracker:
        _log_run(tracker, job, run, runtime, batches.accumulation)
        meter = Meter(run.model, runtime)
        bar = tqdm(total=job.train.num_steps, initial=state.step, unit="step", desc=f"{job.stage} {job.method}",
                   disable=not (runtime.is_main and sys.stderr.isatty()))  # logs carry progress elsewhere  # fmt: skip
        while state.step < job.train.num_steps:
            micro = batches.next_step()
            result = step.train_step(
                run.module, micro, run.optimizer, run.scheduler, run.ema, job.train.optim,
                step=state.step, seed=job.train.seed, runtime=runtime,
            )  # fmt: skip
            state.step, state.data_position = state.step + 1, batches.position
            _inject_fault(job, state.step, runtime)
            meter.add(result, batches.last_wait_s)
            after_step(job, run, state, meter, batches, tracker, session, assets, runtime)
            bar.update(1)
        bar.close()
    return state


def build_run(job: TrainJob, assets: inputs.Assets, runtime: parallel.Runtime) -> Run:
    """Same initial weights on every rank (seeded), then wrapped; the optimizer sees the wrapped parameters."""
    torch.manual_seed(job.train.seed)
    model = build_model(job.model, device="cpu", tokenizer=assets.tokenizer)
    if job.init_checkpoint:
        checkpoint.load_weights(model, Path(job.init_checkpoint))
        log.info("initialized from %s", job.init_checkpoint)
    elif job.train.vlm_weights:
        load_vlm_weights(model, job.train.vlm_weights)
    if job.lora is not None:
        from lap.train import lora  # peft is imported only by LoRA runs

        lora.apply_lora(model, job.lora)
        log.info(
            "LoRA %s: %d adapter parameters train, the rest is frozen", job.lora, lora.num_adapter_parameters(model)
        )
    module = parallel.wrap(model, job.train.parallel, runtime)
    optimizer = build_optimizer(module, job.train.optim)
    scheduler = build_scheduler(optimizer, job.train.optim, job.train.num_steps)
    ema = Ema(model.named_parameters(), job.train.resolved_ema, job.train.num_steps) if job.train.ema.enabled else None
    return Run(module, model, optimizer, scheduler, ema)


def resume(session: Session, run: Run, runtime: parallel.Runtime) -> TrainerState:
    with session.restore_dir() as directory:
        if directory is None:
            return TrainerState()
        return checkpoint.restore(
            directory, module=run.module, optimizer=run.optimizer, scheduler=run.scheduler, ema=run.ema, runtime=runtime
        )


def after_step(
    job: TrainJob,
    run: Run,
    state: TrainerState,
    meter: Meter,
    batches: inputs.TrainBatches,
    tracker: Tracker,
    session: Session,
    assets: inputs.Assets,
    runtime: parallel.Runtime,
) -> None:
    """Log every log_every steps, validate every val_every, checkpoint every checkpoint_every, all at the end."""
    cfg, final = job.train, state.step == job.train.num_steps
    if state.step % cfg.log_every == 0 or final:
        metrics = meter.flush() | {"data/epoch": state.epoch, "data/truncated_sequences": batches.num_truncated}
        state.metrics |= metrics
        tracker.log_metrics(metrics, state.step)
        if runtime.is_main:
            _log_line(state.step, cfg.num_steps, metrics)
    started = time.perf_counter()
    if cfg.val_every and (state.step % cfg.val_every == 0 or final):
        metrics = validation.validate(
            run.module,
            {s: _split_batches(job, assets, s, runtime) for s in inputs.validation_splits(job, assets.manifest)},
            num_batches=cfg.val_batches, sample_steps=cfg.val_sample_steps, seed=cfg.seed, runtime=runtime,
        )  # fmt: skip
        state.metrics |= metrics
        tracker.log_metrics(metrics, state.step)
        if runtime.is_main:
            log.info("step %d validation: %s", state.step, _fmt(metrics))
    if state.step % cfg.checkpoint_every == 0 or final:
        save_checkpoint(job, run, state, session, assets, runtime)
    meter.exclude(time.perf_counter() - started)


def save_checkpoint(
    job: TrainJob, run: Run, state: TrainerState, session: Session, assets: inputs.Assets, runtime: parallel.Runtime
) -> None:
    state.scheduler = run.scheduler.state_dict()
    state.strategy = parallel.strategy(job.train.parallel, runtime)
    with session.staging_dir(state.step) as directory:
        checkpoint.save(
            directory, module=run.module, optimizer=run.optimizer, ema=run.ema, state=state, job=job,
            tokenizer=assets.tokenizer, fast_tokenizer=assets.fast_tokenizer, norm_stats_path=assets.norm_stats_path,
            runtime=runtime,
        )  # fmt: skip
        session.publish(directory, state.step, state.metrics)


def _split_batches(job: TrainJob, assets: inputs.Assets, split: str, runtime: parallel.Runtime):  # noqa: ANN202
    return lambda: inputs.validation_loader(job, assets, split, runtime)


def _inject_fault(job: TrainJob, step_done: int, runtime: parallel.Runtime) -> None:
    """The recovery drill (train.fault): exit abruptly once, right after the chosen step."""
    fault = job.train.fault
    if fault.at_step != step_done or fault.rank != runtime.rank:
        return
    marker = Path(fault.marker) if fault.marker else job.run_dir / "fault_injected"
    if marker.exists():
        return
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(f"rank {runtime.rank} exited after step {step_done}\n")
    log.warning("fault injection: rank %d exits after step %d (marker %s)", runtime.rank, step_done, marker)
    logging.shutdown()
    os._exit(1)


def _log_run(tracker: Tracker, job: TrainJob, run: Run, runtime: parallel.Runtime, accumulation: int) -> None:
    # Every architecture key, not only those that differ from the preset, so the compare view lines runs up.
    full_model = job.model.model_copy(update={"preset": None}).model_dump(mode="json") | {"preset": job.model.preset}
    tracker.log_config(job.to_config() | {"model": full_model})
    tracker.set_tags(
        {
            "world_size": runtime.world_size,
            "strategy": parallel.strategy(job.train.parallel, runtime),
            "accumulation": accumulation,
            "num_parameters": run.model.num_parameters(),
            "device": runtime.device.type,
        }
    )


def _fmt(metrics: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in metrics.items())


def _log_line(step_done: int, num_steps: int, metrics: dict[str, float]) -> None:
    keys = ("train/loss", "train/flow_loss", "train/ce_loss", "train/lr", "perf/samples_per_s")
    log.info("step %d/%d: %s", step_done, num_steps, _fmt({k: metrics[k] for k in keys if k in metrics}))
