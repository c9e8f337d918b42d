"""One registered checkpoint through the retrain's fixed evaluation, with lap.eval's own metrics.

The challenger and the champion are evaluated in the same retrain, one after the other, with the
same configuration: the same offline rows and flow-noise seeds (lap.eval.offline), the same
closed-loop embodiments, tasks and trial seeds (lap.eval.closed_loop), and the same name for the
closed-loop randomization, so their numbers compare trial by trial.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from lap.config import LanguageActionConfig, RetrainEvalConfig
from lap.eval.closed_loop import ClosedLoopResult

log = logging.getLogger(__name__)

EVAL_NAME = "retrain"
"""The method name both models are evaluated under (it seeds the UMAU randomization: one draw for both)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Evaluation:
    """What the gate compares for one model version."""

    version: str
    method: str
    step: int
    offline: dict[str, Any]  # lap.eval.offline.OfflineResult.to_dict(): seen, unseen, groups, skipped_vqa_rows
    closed_loop: ClosedLoopResult | None
    weights: dict[str, Any] | None = None  # which weights were evaluated (lap.train.checkpoint.weights_info)

    def offline_value(self, key: str) -> float | None:
        """`seen/action_mse` -> the pooled value (None when the model has no such metric)."""
        which, _, name = key.partition("/")
        return self.offline[which].get(name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "method": self.method,
            "step": self.step,
            "offline": self.offline,
            "closed_loop": None if self.closed_loop is None else self.closed_loop.to_dict(),
            "weights": self.weights,
        }

    def metrics(self) -> dict[str, float]:
        """Flat MLflow metrics, the evaluate stage's keys (offline/seen/action_mse, closed_loop/seen/success_rate)."""
        from lap.eval.runs import flat_metrics

        return flat_metrics(self.to_dict())


def evaluate_checkpoint(ckpt_dir: Path, version: str, cfg: RetrainEvalConfig, *, confidence: float) -> Evaluation:
    """Load a checkpoint directory (lap.train.checkpoint) and run the offline and closed-loop evaluation."""
    import torch

    from lap.eval.closed_loop import PolicySource, run_closed_loop
    from lap.eval.offline import evaluate_offline
    from lap.serve.policy import resolve_device
    from lap.train.checkpoint import load_policy

    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    policy = load_policy(ckpt_dir, use_ema=cfg.use_ema, device=resolve_device(cfg.device))
    lang: LanguageActionConfig = policy.config.language_action
    name = f"v{version}"
    offline = evaluate_offline(policy, cfg.shards_dir, cfg.offline, lang, name=name, progress=cfg.progress)
    closed = None
    if cfg.closed_loop is None:
        raise ValueError("retrain evaluation: closed_loop is unset; resolve it with RetrainEvalConfig.resolved first")
    if cfg.closed_loop.enabled:  # the trials run as the evaluate stage runs them (Ray tasks, one core each)
        source = PolicySource(checkpoint=str(ckpt_dir), use_ema=cfg.use_ema)
        closed = run_closed_loop(source, cfg.closed_loop, lang, method=EVAL_NAME, confidence=confidence)
    record = offline.to_dict()
    log.info("version %s (%s, %s weights of step %d): offline seen %s", version, policy.config.method,
             policy.weights["weights"], policy.step, record["seen"])  # fmt: skip
    return Evaluation(version=version, method=policy.config.method, step=policy.step, offline=record,
                      closed_loop=closed, weights=policy.weights)  # fmt: skip
