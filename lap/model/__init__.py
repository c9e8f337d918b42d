"""The LAP vision-language-action model: Gemma-family mixture of transformers with a flow-matching expert.

Public API: `build_model`, `LapModel` (lap/model/vla.py), the configuration and its presets (`config.get_preset`), the
tokenizer (`train_tokenizer`, `load_tokenizer`) and HF weight loading (`weights.load_vlm_weights`).
"""

from __future__ import annotations

from typing import Any

__all__ = ["LapModel", "build_model", "get_preset", "load_tokenizer", "train_tokenizer"]

# Torch-backed names load on first use: lap.model.config resolves `model.preset`,
# and validating params.yaml should not pay for importing torch.
_LAZY = {
    "LapModel": "lap.model.vla",
    "build_model": "lap.model.vla",
    "get_preset": "lap.model.config",
    "load_tokenizer": "lap.model.tokenizer",
    "train_tokenizer": "lap.model.tokenizer",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'lap.model' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_LAZY[name]), name)
