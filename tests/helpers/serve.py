"""Tiny LAP policies for the serving tests: random weights everywhere (zero-initialised norms would hide
mistakes), a BPE tokenizer trained on example prompts, and example normalization statistics."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from lap.config import SafetyConfig, ServeConfig
from lap.serve.policy import LapPolicy
from lap.serve.server import RunningServer
from lap.serve.untrained import build_untrained_policy

LOOSE_SAFETY = SafetyConfig(
    max_step_translation_m=None, max_step_rotation_deg=None, workspace_min=None, workspace_max=None
)
"""No limits: tests that compare chunks want the model's output itself."""


def serve_config(**updates) -> ServeConfig:
    """Loopback, a free port, CPU, no warm-up, no limits (unless overridden)."""
    base = {"port": 0, "device": "cpu", "warmup": False, "safety": LOOSE_SAFETY, "num_steps": 4}
    return ServeConfig.model_validate({**base, **updates})


def tiny_policy(cfg: ServeConfig | None = None, seed: int = 0) -> LapPolicy:
    policy = build_untrained_policy("tiny", cfg or serve_config(), seed=seed)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.2)
    return policy


@contextlib.contextmanager
def running(policy, cfg: ServeConfig, token: str | None = None) -> Iterator[RunningServer]:
    with RunningServer(policy, cfg, token=token) as server:
        yield server
