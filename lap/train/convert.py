"""`lap convert SRC DST`: a released reference checkpoint (LAP-3B, LAP-3B-Libero) as a lap checkpoint.

SRC is the reference's checkpoint directory (what `<ckpt>/params` and `<ckpt>/assets` hold for its
policy server):

    SRC/params/                      orbax PyTree checkpoint of the inference weights (EMA when trained with it)
    SRC/assets/<asset>/norm_stats.json   normalization statistics ("oxe" for LAP-3B, "libero" for LAP-3B-Libero)

plus the PaliGemma SentencePiece tokenizer (`paligemma_tokenizer.model`, which the reference downloads
separately; pass --tokenizer or put it in SRC). DST is written in this project's checkpoint format
(lap/train/checkpoint.py): model.safetensors (float32), trainer_state.json, config.yaml (a TrainJob of stage
`convert` whose language_action.convention is `reference`), norm_stats.json, tokenizer/, and
conversion.json (where it came from, what was inferred). `lap serve`, fine-tuning (finetune.init_checkpoint),
evaluation and `lap model info DST` load it like any checkpoint.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors.torch import save_file

from lap.config import LanguageActionConfig, LoaderConfig, ModelConfig, TrackingConfig, TrainConfig
from lap.language_action import NormStats
from lap.model import openpi_weights
from lap.train import checkpoint
from lap.train.job import TrainJob

log = logging.getLogger(__name__)

TOKENIZER_NAMES = ("paligemma_tokenizer.model", "tokenizer.model")
"""File names looked for in SRC when --tokenizer is not given."""
PALIGEMMA_RESERVED = 1024 + 128
"""PaliGemma's <loc> and <seg> ids at the top of its vocabulary: never produced by encoding text."""
ASSET_DEFAULTS: dict[str, dict[str, Any]] = {
    "libero": {"action_horizon": 10, "knowledge_insulation": False, "language_loss_weight": 0.4},
}
"""Model fields of the reference's training config per asset id (lap_libero); others get lap's (below)."""
DEFAULTS: dict[str, Any] = {"action_horizon": 16, "max_token_len": 180, "knowledge_insulation": True,
                            "language_loss_weight": 1.0}  # fmt: skip
"""The reference's `lap` config: H 16, 180 text tokens, knowledge insulation, lambda 1.0 in code."""


def find_asset(src: Path, asset: str | None) -> Path:
    """SRC/assets/<asset>/norm_stats.json; with asset None the only one there (as the reference loads it)."""
    assets = src / "assets"
    found = sorted(p.parent for p in assets.glob("*/norm_stats.json")) if assets.is_dir() else []
    if asset is not None:
        path = assets / asset / "norm_stats.json"
        if not path.is_file():
            raise ValueError(f"{path}: missing; assets with norm stats: {[p.name for p in found]}")
        return path.parent
    if len(found) != 1:
        raise ValueError(f"{assets}: expected exactly one <asset>/norm_stats.json, found {[p.name for p in found]}; "
                         "pass --asset")  # fmt: skip
    return found[0]


def find_tokenizer(src: Path, tokenizer: Path | None) -> Path:
    if tokenizer is not None:
        if not tokenizer.is_file():
            raise ValueError(f"{tokenizer}: no such tokenizer file")
        return tokenizer
    for name in TOKENIZER_NAMES:
        if (src / name).is_file():
            return src / name
    raise ValueError(
        f"{src}: no {' or '.join(TOKENIZER_NAMES)}; pass --tokenizer PATH to the PaliGemma SentencePiece model "
        "(gs://big_vision/paligemma_tokenizer.model, which the reference downloads at run time)"
    )


def model_config(shapes: dict[openpi_weights.LeafPath, tuple[int, ...]], asset: str, **overrides: Any) -> ModelConfig:
    fields = {**DEFAULTS, **ASSET_DEFAULTS.get(asset, {}), **{k: v for k, v in overrides.items() if v is not None}}
    return openpi_weights.infer_config(shapes, **fields)


def convert(
    src: str | Path,
    dst: str | Path,
    *,
    tokenizer: str | Path | None = None,
    asset: str | None = None,
    action_horizon: int | None = None,
    max_token_len: int | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Convert SRC into DST (see the module docstring); returns the conversion record (conversion.json)."""
    from lap.model.tokenizer import SentencePieceTokenizer
    from lap.model.vla import build_model

    src, dst = Path(src), Path(dst)
    params_dir = src / "params"
    if not params_dir.is_dir():
        raise ValueError(f"{params_dir}: missing (SRC must be a reference checkpoint directory with params/)")
    if dst.exists() and any(dst.iterdir()) and not overwrite:
        raise ValueError(f"{dst}: exists and is not empty (pass --overwrite to replace it)")
    asset_dir = find_asset(src, asset)
    sp_file = find_tokenizer(src, Path(tokenizer) if tokenizer else None)
    shapes = openpi_weights.read_shapes(params_dir)
    cfg = model_config(shapes, asset_dir.name, action_horizon=action_horizon, max_token_len=max_token_len)
    expected = {k: v.shape for k, v in build_model(cfg, device="meta").state_dict().items()}
    leaves = {path: openpi_weights.to_tensor(array) for path, array in openpi_weights.read_params(params_dir)}
    state = openpi_weights.convert_leaves(leaves, cfg, expected)
    del leaves
    sp = SentencePieceTokenizer(sp_file, vocab_size=None, num_reserved=0)
    if sp.vocab_size != cfg.vocab_size:
        raise ValueError(f"{sp_file}: {sp.vocab_size} pieces, but the checkpoint embeds {cfg.vocab_size} ids")
    reserved = PALIGEMMA_RESERVED if cfg.vocab_size == 257_152 else 0
    sp = SentencePieceTokenizer(sp_file, vocab_size=cfg.vocab_size, num_reserved=reserved)
    norm = NormStats.load(asset_dir / "norm_stats.json")
    for key, dim in (("actions", cfg.action_dim), ("state", 10)):
        if key not in norm.keys or norm[key].dim != dim:
            raise ValueError(f"{asset_dir / 'norm_stats.json'}: expected {key!r} statistics of dimension {dim}")
    record = {
        "format": "lap.conversion/1",
        "source": str(src.resolve()),
        "asset": asset_dir.name,
        "tokenizer": str(sp_file.resolve()),
        "num_leaves": len(shapes),
        "num_parameters": int(sum(t.numel() for t in state.values())),
        "preset": cfg.preset,
        "action_horizon": cfg.action_horizon,
        "language_action_convention": "reference",
        # LAP-3B-Libero predicts LIBERO's own per-step OSC commands (the reference's LiberoDataset chunks)
        "action_chunk": "per_step_delta" if asset_dir.name == "libero" else "cumulative",
    }
    _write(dst, cfg, state, norm, sp, record, overwrite=overwrite)
    log.info("converted %s (%d leaves, %d parameters) into %s", src, len(shapes), record["num_parameters"], dst)
    return record


def _job(dst: Path, cfg: ModelConfig, record: dict[str, Any]) -> TrainJob:
    return TrainJob(
        stage="convert",
        method=cfg.variant,
        run_key=dst.name,
        model=cfg,
        train=TrainConfig(num_steps=1, ema={"enabled": False}),
        loader=LoaderConfig(),
        language_action=LanguageActionConfig(convention="reference"),
        tracking=TrackingConfig(),
        base_dir=str(dst.resolve()),
        tags={"converted_from": record["source"], "asset": record["asset"], "action_chunk": record["action_chunk"]},
    )


def _write(
    dst: Path,
    cfg: ModelConfig,
    state: dict[str, torch.Tensor],
    norm: NormStats,
    tokenizer: Any,
    record: dict[str, Any],
    *,
    overwrite: bool,
) -> None:
    """Into a temporary sibling, then renamed: a failed conversion leaves no half checkpoint behind."""
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(state, str(tmp / checkpoint.WEIGHTS), metadata={"weights": "raw", "converted_from": record["source"]})
    trainer = checkpoint.TrainerState(step=0, ema=False)
    (tmp / checkpoint.TRAINER_STATE).write_text(json.dumps(trainer.__dict__, indent=1))
    (tmp / checkpoint.CONFIG).write_text(yaml.safe_dump(_job(dst, cfg, record).to_config(), sort_keys=False))
    norm.save(tmp / checkpoint.NORM_STATS)
    tokenizer.save(tmp / checkpoint.TOKENIZER)
    (tmp / "conversion.json").write_text(json.dumps(record, indent=1) + "\n")
    if dst.exists() and overwrite:
        shutil.rmtree(dst)
    tmp.rename(dst)
