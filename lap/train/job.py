"""The resolved description of one training run: what the driver hands every worker, and what a
checkpoint's config.yaml holds.

The driver (pipelines/pretrain.py, finetune.py, sweep.py) builds a TrainJob from params.yaml: the
model with its method and overrides applied and its vocabulary matched to the tokenizer, the train
section collapsed to the shared TrainConfig fields, and every path made absolute (a `ray job submit`
worker runs in a copy of the working directory, so relative paths would point elsewhere).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from lap.config import (
    LanguageActionConfig,
    LoaderConfig,
    LoraConfig,
    ModelConfig,
    ModelVariant,
    Params,
    TrackingConfig,
    TrainConfig,
)
from lap.files import absolute
from lap.model import weights
from lap.model.config import derive
from lap.types import Tokenizer

JOB_FORMAT = "lap.train-job/1"


class TrainJob(BaseModel):
    """Everything a worker needs; serializable (Ray's train_loop_config) and saved with each checkpoint."""

    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=())

    format: str = JOB_FORMAT
    stage: Literal["pretrain", "finetune", "sweep", "convert"]
    """Experiment family (MLflow experiment <prefix>-<stage>); convert: a checkpoint made by `lap convert`."""
    method: ModelVariant
    """lap, pi05_fast, pi0, vla0 or lap_cotrain (the model variant)."""
    run_key: str
    """The logical run's name: Ray RunConfig.name, checkpoints under <storage_path>/<run_key>, the MLflow run key."""
    run_id: str | None = None
    """MLflow run the driver created (None: tracking disabled)."""
    model: ModelConfig
    train: TrainConfig
    loader: LoaderConfig
    language_action: LanguageActionConfig
    tracking: TrackingConfig
    init_checkpoint: str | None = None
    """Checkpoint whose inference weights initialize the model (fine-tuning), or None."""
    lora: LoraConfig | None = None
    """LoRA fine-tuning: adapters on these layers, the base frozen (lap.train.lora). None: every weight trains."""
    base_dir: str
    """The driver's working directory (the tracking store and relative paths were resolved against it)."""
    tags: dict[str, str] = {}
    """Extra MLflow tags (sweep trial, embodiment, episodes, ...)."""
    vlm_origin: dict[str, str] = {"source": "random"}
    """What the VLM started from (train.vlm_weights): {"source": "random"}, or source ("hf" or
    "lap-vlm-pretrain"), path and sha256 of its weights (lap.model.weights.vlm_origin); fine-tuning inherits it."""

    @property
    def run_dir(self) -> Path:
        """Where this run's checkpoints live (local executor and Ray storage alike)."""
        return Path(self.train.ray.storage_path) / self.run_key

    def to_config(self) -> dict[str, Any]:
        """Plain JSON-compatible values (Ray's train_loop_config)."""
        return self.model_dump(mode="json")


def base_train_config(cfg: TrainConfig) -> TrainConfig:
    """Only the fields of TrainConfig (a PretrainConfig / FinetuneConfig has more)."""
    return TrainConfig.model_validate(cfg.model_dump(mode="json", include=set(TrainConfig.model_fields)))


def resolve_paths(cfg: TrainConfig, base: Path) -> TrainConfig:
    """shards_dir, tokenizer_dir, vlm_weights, storage_path and the fault marker as absolute paths."""
    ray = cfg.ray.model_copy(update={"storage_path": absolute(cfg.ray.storage_path, base)})
    fault = cfg.fault
    if fault.marker:
        fault = fault.model_copy(update={"marker": absolute(fault.marker, base)})
    update: dict[str, Any] = {"shards_dir": absolute(cfg.shards_dir, base), "ray": ray, "fault": fault}
    if cfg.tokenizer_dir:
        update["tokenizer_dir"] = absolute(cfg.tokenizer_dir, base)
    if cfg.vlm_weights:  # the vlm profile's is relative (outputs/vlm_pretrain/...): Ray workers run elsewhere
        update["vlm_weights"] = absolute(cfg.vlm_weights, base)
    return cfg.model_copy(update=update)


def model_for_method(model: ModelConfig, method: str, overrides: dict[str, Any] | None = None) -> ModelConfig:
    """The model section with the method's variant and its overrides (nested keys merge)."""
    return derive(model, **{**(overrides or {}), "variant": method})


def match_vocab(model: ModelConfig, vocab_size: int, *, allowed: bool, source: str) -> ModelConfig:
    """The model with the tokenizer's vocabulary (train.match_tokenizer_vocab), or an error when not allowed."""
    if model.vocab_size == vocab_size:
        return model
    if not allowed:
        raise ValueError(
            f"model.vocab_size {model.vocab_size} != {vocab_size} of the tokenizer at {source} "
            "(set train.match_tokenizer_vocab: true for a preset that learns its embedding)"
        )
    return derive(model, vocab_size=vocab_size)


def tokenizer_dir(job_or_shards: TrainJob | Path, explicit: str | None = None) -> Path:
    """train.tokenizer_dir, else <shards_dir>/tokenizers/text."""
    if isinstance(job_or_shards, TrainJob):
        explicit, shards = job_or_shards.train.tokenizer_dir, Path(job_or_shards.train.shards_dir)
    else:
        shards = job_or_shards
    return Path(explicit) if explicit else shards / "tokenizers" / "text"


def load_text_tokenizer(directory: Path) -> Tokenizer:
    from lap.model.tokenizer import load_tokenizer

    if not directory.is_dir():
        raise ValueError(f"{directory}: no text tokenizer (the shards stage writes tokenizers/text)")
    return load_tokenizer(directory)


def shards_language_action(manifest: Path, given: LanguageActionConfig, *, what: str) -> LanguageActionConfig:
    """The language_action settings the shards at `manifest` were written with (its params.language_action),
    which training reads its texts, state tokens and targets with. `given` (the params file's, or a checkpoint's
    when fine-tuning) must agree on every key: ValueError naming both values otherwise. A manifest without the
    section (older shards) is checked on the convention it records; no manifest: `given`."""
    if not manifest.is_file():
        return given
    doc = json.loads(manifest.read_text())
    section = doc.get("params", {}).get("language_action")
    if section is None:
        built = doc.get("language_action_convention") or "exact"
        recorded = given.model_copy(update={"convention": built})
    else:
        recorded = LanguageActionConfig.model_validate(section)
    wrong = recorded.disagreements(given, only_set=False)
    if wrong:
        raise ValueError(
            f"{manifest}: the shards were written with language_action {'; '.join(wrong)} in {what}; rebuild "
            "the shards (stats and shards stages) with these settings, or train with the shards' own"
        )
    return recorded


def fingerprint(*parts: Any) -> str:
    """12 hex digits identifying a configuration (the default run key suffix)."""
    text = json.dumps([p.model_dump(mode="json") if isinstance(p, BaseModel) else p for p in parts], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def make_job(
    params: Params,
    train: TrainConfig,
    model: ModelConfig,
    *,
    stage: str,
    method: str,
    base_dir: Path,
    run_key: str | None = None,
    init_checkpoint: str | None = None,
    tags: dict[str, str] | None = None,
    language_action: LanguageActionConfig | None = None,
    lora: LoraConfig | None = None,
    vlm_origin: dict[str, str] | None = None,
) -> TrainJob:
    """The resolved job of a run (driver side): paths absolute, vocabulary matched, tracking URI fixed.

    The run's language_action is the one its shards were written with (their manifest); `language_action`
    (default: params') must agree with it on every key (shards_language_action). Fine-tuning passes the
    pre-trained checkpoint's. `vlm_origin` (default: train.vlm_weights' path and hash, or random) names the
    VLM the weights started from; fine-tuning passes the pre-trained checkpoint's.

    `model` already carries the method's variant and overrides. Without run_key the key is
    `<stage>-<method>-<preset>-<fingerprint>` of the whole configuration and the shards manifest:
    rerunning an identical configuration resumes (or finds finished) the same run, and any change
    starts a new one.
    """
    from lap.tracking import resolve_tracking_uri

    base = base_dir.resolve()
    train = resolve_paths(base_train_config(train), base)
    tok_dir = tokenizer_dir(Path(train.shards_dir), train.tokenizer_dir)
    tokenizer = load_text_tokenizer(tok_dir)
    model = match_vocab(model, tokenizer.vocab_size, allowed=train.match_tokenizer_vocab, source=str(tok_dir))
    tracking = params.tracking
    if tracking.enabled:
        tracking = tracking.model_copy(update={"store_dir": absolute(tracking.store_dir, base)})
        tracking = tracking.model_copy(update={"uri": resolve_tracking_uri(tracking, base)})
    given = language_action or params.language_action
    what = "the pre-trained checkpoint" if language_action is not None else "the params file"
    lang = shards_language_action(Path(train.shards_dir) / "manifest.json", given, what=what)
    origin = vlm_origin if vlm_origin is not None else weights.vlm_origin(train.vlm_weights)
    if run_key is None:
        manifest = Path(train.shards_dir) / "manifest.json"
        data_id = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else "no-manifest"
        lora_id = [] if lora is None else [lora]  # a full fine-tune keeps the run key it always had
        vlm_id = [] if origin["source"] == "random" else [origin["sha256"]]  # the default keeps its run key
        config_id = fingerprint(model, train, params.loader, lang, data_id, init_checkpoint, *lora_id, *vlm_id)
        run_key = f"{stage}-{method}-{model.preset or 'custom'}-{config_id}"
    return TrainJob(
        stage=stage,
        method=method,
        run_key=run_key,
        model=model,
        train=train,
        loader=params.loader,
        language_action=lang,
        tracking=tracking,
        init_checkpoint=init_checkpoint,
        lora=lora,
        base_dir=str(base),
        tags=dict(tags or {}),
        vlm_origin=origin,
    )
