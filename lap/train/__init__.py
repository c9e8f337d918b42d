"""Training: the loop (runs with plain `python` at world size 1), the Ray Train launcher, checkpoints.

Modules: job (the resolved run description), inputs (shards -> batches), step (one optimizer step),
optim (AdamW, schedule, EMA), parallel (runtime, DDP / FSDP2, collectives), validation, metrics,
checkpoint (layout and `load_policy`), session (local or Ray checkpoint publication), loop, launcher
(local / Ray TorchTrainer), driver (MLflow run, fit, manifest), sweep. The fine-tuning shards are
lap/data/shards/finetune.py's.
docs/training.md describes them.
"""
