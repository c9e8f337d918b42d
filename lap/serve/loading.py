"""What `lap serve` serves: a trained checkpoint (LapPolicy.from_checkpoint: safetensors weights, EMA by
default, normalization statistics, tokenizer, the config with its language_action settings) or an untrained
preset."""

from __future__ import annotations

from pathlib import Path

from lap.config import LanguageActionConfig, ServeConfig
from lap.serve.policy import LapPolicy
from lap.serve.server import PolicyServer, check_exposure, server_token


def serve(
    checkpoint: str | Path | None,
    cfg: ServeConfig,
    *,
    untrained: str | None = None,
    params_lang: LanguageActionConfig | None = None,
) -> None:
    """Load the policy and serve it until interrupted (the token comes from the environment, cfg.token_env)."""
    if (checkpoint is None) == (untrained is None):
        raise ValueError("give exactly one of a checkpoint directory and an untrained preset")
    token = server_token(cfg)  # checked (characters, length) before minutes of loading
    check_exposure(cfg.host, token, cfg)
    if untrained is not None:
        from lap.serve.untrained import build_untrained_policy

        policy = build_untrained_policy(untrained, cfg)
    else:
        policy = LapPolicy.from_checkpoint(checkpoint, cfg, params_lang=params_lang)
    PolicyServer(policy, cfg, token=token).serve_forever()
