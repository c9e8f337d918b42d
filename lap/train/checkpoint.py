"""Checkpoints: one directory per saved step, written by every rank, loadable for inference without pickle.

Layout of a checkpoint directory (format lap.checkpoint/1):

    model.safetensors       inference weights, consolidated float32: the EMA weights when EMA is on
    model_raw.safetensors   the raw (non-EMA) weights, when EMA is on
    train_state/            torch.distributed.checkpoint of {model, optim, ema}: sharded under FSDP2,
                            one copy under DDP; what a resume loads (any world size: DCP reshards)
    trainer_state.json      step, data position (loader epoch + index), scheduler, per-rank RNG
                            states, last metrics, world size, strategy, EMA on/off
    config.yaml             the resolved TrainJob: model config, method, stage, train, loader,
                            language_action, tracking
    norm_stats.json         normalization statistics the data was normalized with
    tokenizer/              the text tokenizer
    fast_tokenizer/         the FAST tokenizer (pi05_fast only)
    adapter.safetensors     LoRA runs only: the adapters of model.safetensors alone, and adapter_config.json
                            (the run's lora section); `lap lora merge` makes a plain checkpoint of it

`load_policy` reads only the safetensors, JSON, YAML and tokenizer files (no pickle). The DCP state
(whose `.metadata` PyTorch pickles, and whose non-tensor entries it torch.saves) is read by `restore` through
`safe_dcp()`'s reader and planner: a restricted unpickler that admits only DCP's own metadata classes, and
torch.load(weights_only=True) for every entry; anything else is an UnsafeCheckpointError naming the file
(docs/checkpoints.md, "What a resume trusts"). Atomic publication (tmp dir + rename, or Ray's upload) is the
session's job (lap/train/session.py).
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import functools
import json
import logging
import pickle
import random
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from lap.config import LanguageActionConfig
from lap.language_action import NormStats
from lap.methods.pi05_fast import FastTokens
from lap.train import parallel
from lap.train.job import TrainJob
from lap.train.optim import Ema
from lap.types import Tokenizer

log = logging.getLogger(__name__)

FORMAT = "lap.checkpoint/1"
WEIGHTS = "model.safetensors"
RAW_WEIGHTS = "model_raw.safetensors"
TRAIN_STATE = "train_state"
TRAINER_STATE = "trainer_state.json"
CONFIG = "config.yaml"
NORM_STATS = "norm_stats.json"
TOKENIZER = "tokenizer"
FAST_TOKENIZER = "fast_tokenizer"
ADAPTER = "adapter.safetensors"
ADAPTER_CONFIG = "adapter_config.json"
POLICY_FILES = (WEIGHTS, RAW_WEIGHTS, TRAINER_STATE, CONFIG, NORM_STATS, TOKENIZER, FAST_TOKENIZER)
"""What inference needs (the MLflow artifact); TRAIN_STATE is only for resuming."""


@dataclasses.dataclass
class TrainerState:
    """The loop's own state, saved as trainer_state.json."""

    step: int = 0
    data_position: dict[str, int] = dataclasses.field(default_factory=lambda: {"epoch": 0, "index": 0})
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    scheduler: dict[str, Any] = dataclasses.field(default_factory=dict)
    rng: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    world_size: int = 1
    strategy: str = "none"
    ema: bool = False
    format: str = FORMAT

    @property
    def epoch(self) -> int:
        return int(self.data_position.get("epoch", 0))

    @classmethod
    def read(cls, directory: Path) -> TrainerState:
        path = directory / TRAINER_STATE
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read the trainer state: {exc}") from None
        if doc.get("format") != FORMAT:
            raise ValueError(f"{path}: format {doc.get('format')!r}, expected {FORMAT!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in doc.items() if k in known})


# -- RNG states ----------------------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """This process's torch / CUDA / numpy / python RNG states, JSON-ready."""
    state: dict[str, Any] = {
        "torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
        "numpy": _numpy_state(),
        "python": _python_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = [base64.b64encode(s.numpy().tobytes()).decode() for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(torch.frombuffer(bytearray(base64.b64decode(state["torch"])), dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(
            [torch.frombuffer(bytearray(base64.b64decode(s)), dtype=torch.uint8) for s in state["cuda"]]
        )
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def _numpy_state() -> list[Any]:
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)]


def _python_state() -> list[Any]:
    version, internal, gauss_next = random.getstate()
    return [version, list(internal), gauss_next]


# -- saving ---------------------------------------------------------------------------------------------


def save(
    directory: Path,
    *,
    module: nn.Module,
    optimizer: torch.optim.Optimizer,
    ema: Ema | None,
    state: TrainerState,
    job: TrainJob,
    tokenizer: Tokenizer,
    fast_tokenizer: FastTokens | None,
    norm_stats_path: Path,
    runtime: parallel.Runtime,
) -> None:
    """Write this rank's part of a checkpoint into `directory` (every rank calls it: it has collectives)."""
    from torch.distributed import checkpoint as dcp

    train_state = _train_state(module, optimizer, ema)
    with _single_process_ok(runtime):
        dcp.save(train_state, checkpoint_id=str(directory / TRAIN_STATE))
    weights = _full_weights(module, runtime)
    ema_weights = {k: parallel.full_tensor(v).detach().cpu() for k, v in ema.state_dict().items()} if ema else None
    rngs = parallel.all_gather_object(rng_state(), runtime)
    if not runtime.is_main:
        return
    if ema_weights is not None:
        save_file(_contiguous(weights | ema_weights), str(directory / WEIGHTS), metadata={"weights": "ema"})
        save_file(_contiguous(weights), str(directory / RAW_WEIGHTS), metadata={"weights": "raw"})
    else:
        save_file(_contiguous(weights), str(directory / WEIGHTS), metadata={"weights": "raw"})
    state = dataclasses.replace(state, rng=rngs, world_size=runtime.world_size, ema=ema is not None)
    (directory / TRAINER_STATE).write_text(json.dumps(dataclasses.asdict(state), indent=1))
    write_config(job, directory)
    if job.lora is not None:
        _save_adapter(ema_weights if ema_weights is not None else weights, job, directory)
    shutil.copyfile(norm_stats_path, directory / NORM_STATS)
    _save_tokenizer(tokenizer, directory / TOKENIZER)
    if fast_tokenizer is not None:
        fast_tokenizer.save(directory / FAST_TOKENIZER)


def write_config(job: TrainJob, directory: Path) -> None:
    (directory / CONFIG).write_text(yaml.safe_dump(job.to_config(), sort_keys=False))


def _save_adapter(weights: dict[str, torch.Tensor], job: TrainJob, directory: Path) -> None:
    """The LoRA adapters (the inference ones: EMA when on) and the lora section, next to the full weights."""
    assert job.lora is not None
    adapters = {k: v for k, v in weights.items() if ".lora_" in k}
    save_file(_contiguous(adapters), str(directory / ADAPTER), metadata={"lora": job.lora.model_dump_json()})
    (directory / ADAPTER_CONFIG).write_text(job.lora.model_dump_json(indent=1))


def _train_state(module: nn.Module, optimizer: Any, ema: Any) -> dict[str, Any]:
    """The DCP state tree of the resume state (model, optimizer, EMA): what save writes and load fills in."""
    from torch.distributed.checkpoint.state_dict import get_state_dict

    model_sd, optim_sd = get_state_dict(module, optimizer)
    train_state: dict[str, Any] = {"model": model_sd, "optim": optim_sd}
    if ema is not None:
        train_state["ema"] = ema.state_dict()
    return train_state


@contextlib.contextmanager
def _single_process_ok(runtime: parallel.Runtime) -> Iterator[None]:
    """DCP warns that it assumes a single process when there is no process group; at world size 1 that is right."""
    with warnings.catch_warnings():
        if not runtime.distributed:
            warnings.filterwarnings("ignore", message="torch.distributed is disabled", category=UserWarning)
        yield


def _full_weights(module: nn.Module, runtime: parallel.Runtime) -> dict[str, torch.Tensor]:
    """The LapModel's whole state dict on CPU (gathered from FSDP2 shards; rank 0 gets it)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    opts = StateDictOptions(full_state_dict=True, cpu_offload=True)
    full = get_model_state_dict(module, options=opts) if runtime.distributed else module.state_dict()
    prefix = "model."
    return {k.removeprefix(prefix): v.detach().cpu() for k, v in full.items()}


def _contiguous(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.contiguous() for k, v in tensors.items()}


def _save_tokenizer(tokenizer: Tokenizer, directory: Path) -> None:
    save = getattr(tokenizer, "save", None)
    if not callable(save):
        raise ValueError(f"tokenizer {type(tokenizer).__name__} has no save(directory); checkpoints need one")
    save(directory)


# -- resuming ----------------------------------------------------------------------------------------------


class UnsafeCheckpointError(ValueError):
    """A checkpoint file holds a pickle that would build something other than plain data (it could run code)."""


_METADATA = ".metadata"
_DCP_CLASSES = {
    ("torch.distributed.checkpoint.metadata", name)
    for name in (
        "Metadata",
        "MetadataIndex",
        "StorageMeta",
        "TensorStorageMetadata",
        "BytesStorageMetadata",
        "ChunkStorageMetadata",
        "TensorProperties",
        "_MEM_FORMAT_ENCODING",
    )
} | {
    ("torch.distributed.checkpoint.filesystem", "_StorageInfo"),
    ("torch.serialization", "_get_layout"),
    ("torch", "Size"),
    ("pathlib", "PosixPath"),  # StorageMeta.checkpoint_id
    ("pathlib._local", "PosixPath"),  # its module from Python 3.13
}
"""The globals torch.distributed.checkpoint's FileSystemWriter pickles into `.metadata` (torch 2.x), besides dtypes."""


class _MetadataUnpickler(pickle.Unpickler):
    """Unpickles DCP metadata and nothing else: any other global (os.system, builtins.exec, ...) is refused."""

    def __init__(self, file: Any, path: Path) -> None:
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _DCP_CLASSES or (
            module == "torch" and isinstance(getattr(torch, name, None), torch.dtype)
        ):
            return super().find_class(module, name)
        raise UnsafeCheckpointError(
            f"{self.path}: refusing to unpickle {module}.{name}: a DCP metadata file holds only "
            "torch.distributed.checkpoint.metadata records, torch.Size and dtypes (the file was not written by "
            "torch.distributed.checkpoint; do not resume from it)"
        )


def read_dcp_metadata(path: Path) -> Any:
    """A DCP `.metadata` file, unpickled with only DCP's own classes allowed (UnsafeCheckpointError otherwise)."""
    from torch.distributed.checkpoint.metadata import Metadata

    try:
        with open(path, "rb") as f:
            metadata = _MetadataUnpickler(f, path).load()
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, KeyError, ValueError, TypeError) as exc:
        if isinstance(exc, UnsafeCheckpointError):
            raise
        raise ValueError(f"{path}: cannot read the DCP metadata: {exc}") from None
    if not isinstance(metadata, Metadata):
        raise ValueError(f"{path}: expected torch.distributed.checkpoint Metadata, got {type(metadata).__name__}")
    return metadata


@functools.cache
def safe_dcp() -> tuple[type, type]:
    """(SafeReader, SafeLoadPlanner), built on first use so that importing this module does not import DCP.

    SafeReader: a FileSystemReader whose metadata comes through the restricted unpickler (tensors it already
    loads with torch.load(weights_only=True)). SafeLoadPlanner: a DefaultLoadPlanner that reads the non-tensor
    entries (optimizer hyper-parameters, EMA step) with torch.load(weights_only=True), not a full unpickle."""
    from torch.distributed.checkpoint import DefaultLoadPlanner, FileSystemReader
    from torch.distributed.checkpoint._traverse import set_element
    from torch.distributed.checkpoint.metadata import StorageMeta

    class SafeReader(FileSystemReader):
        refused: UnsafeCheckpointError | None = None  # DCP turns read_metadata's errors into its own

        def read_metadata(self, *args: Any, **kwargs: Any) -> Any:
            rank = kwargs.get("rank")
            try:
                metadata = read_dcp_metadata(Path(self.path) / (_METADATA if rank is None else f"__{rank}{_METADATA}"))
            except UnsafeCheckpointError as exc:
                self.refused = exc
                raise
            if getattr(metadata, "storage_meta", None) is None:
                metadata.storage_meta = StorageMeta()
            metadata.storage_meta.load_id = self.load_id
            return metadata

    class SafeLoadPlanner(DefaultLoadPlanner):
        def __init__(self, directory: Path) -> None:
            super().__init__()
            self.directory = directory

        def load_bytes(self, read_item: Any, value: Any) -> None:
            fqn = read_item.dest_index.fqn
            try:
                obj = torch.load(value, weights_only=True)
            except pickle.UnpicklingError as exc:
                first = str(exc).strip().splitlines()[0]
                raise UnsafeCheckpointError(
                    f"{self.directory}: entry {fqn!r} is not plain data (refused by torch.load(weights_only=True): "
                    f"{first}); do not resume from this checkpoint"
                ) from None
            if self.flatten_state_dict:
                set_element(self.original_state_dict, self.mappings[fqn], obj)
            else:
                self.state_dict[fqn] = obj

    return SafeReader, SafeLoadPlanner


def load_train_state(train_state: dict[str, Any], directory: Path) -> None:
    """Fill `train_state` in place from a DCP directory, with no code run from its files."""
    from torch.distributed import checkpoint as dcp
    from torch.distributed.checkpoint.api import CheckpointException

    if (directory / _METADATA).is_file():  # a clear error before DCP's fallbacks and per-rank wrapping
        read_dcp_metadata(directory / _METADATA)
    reader_cls, planner_cls = safe_dcp()
    reader = reader_cls(directory)
    try:
        dcp.load(train_state, storage_reader=reader, planner=planner_cls(directory))
    except CheckpointException as exc:
        refused = [error for error, _ in exc.failures.values() if isinstance(error, UnsafeCheckpointError)]
        if reader.refused is not None or refused:
            raise UnsafeCheckpointError(str(reader.refused or refused[0])) from None
        raise


def restore(
    directory: Path,
    *,
    module: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ema: Ema | None,
    runtime: parallel.Runtime,
) -> TrainerState:
    """Load weights, optimizer, EMA, schedule and RNG from a checkpoint into the wrapped model (every rank)."""
    from torch.distributed.checkpoint.state_dict import set_state_dict

    state = TrainerState.read(directory)
    if ema is not None and not state.ema:
        raise ValueError(f"{directory}: saved without EMA, but ema.enabled is true")
    train_state = _train_state(module, optimizer, ema)
    with _single_process_ok(runtime):
        load_train_state(train_state, directory / TRAIN_STATE)
    set_state_dict(module, optimizer, model_state_dict=train_state["model"], optim_state_dict=train_state["optim"])
    if ema is not None:
        ema.load_state_dict(train_state["ema"])
    scheduler.load_state_dict(state.scheduler)
    if len(state.rng) == runtime.world_size:
        set_rng_state(state.rng[runtime.rank])
    log.info("resumed from %s at step %d (data position %s)", directory, state.step, state.data_position)
    return state


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    """A safetensors file (no pickle: a JSON header and raw tensor bytes); a file of another format is refused."""
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{path}: not a readable safetensors file: {exc}") from None


def load_weights(module: nn.Module, directory: Path) -> None:
    """Initialize an unwrapped LapModel from a checkpoint's inference weights (fine-tuning starts here)."""
    path = Path(directory) / WEIGHTS
    if not path.is_file():
        raise ValueError(f"{path}: missing (not a lap checkpoint directory)")
    missing, unexpected = module.load_state_dict(read_weights(path), strict=False)
    if missing or unexpected:
        raise ValueError(f"{path}: weights do not fit the model: missing {missing[:5]}, unexpected {unexpected[:5]}")


# -- inference ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """A checkpoint ready for inference: the model in eval mode, and what its data was made with."""

    model: nn.Module  # LapModel, tokenizer attached
    tokenizer: Tokenizer
    norm_stats: NormStats
    config: TrainJob
    fast_tokenizer: FastTokens | None
    step: int
    uses_ema: bool

    @property
    def weights(self) -> dict[str, Any]:
        """Which weights these are (weights_info), for every consumer's output."""
        return weights_info(self.config, self.step, self.uses_ema)


def weights_info(job: TrainJob, step: int, uses_ema: bool) -> dict[str, Any]:
    """Which weights a consumer runs: the EMA or the raw weights, of which step of how many, and the EMA's
    resolved decay and start (None with the raw weights)."""
    ema = job.train.resolved_ema if uses_ema else None
    return {
        "weights": "ema" if uses_ema else "raw",
        "step": step,
        "num_steps": job.train.num_steps,
        "ema": None if ema is None else {"decay": ema.decay, "start_step": ema.start_step, "schedule": ema.schedule},
    }


def describe_weights(ckpt_dir: str | Path, *, use_ema: bool = True) -> dict[str, Any]:
    """weights_info of the weights load_policy(ckpt_dir, use_ema=...) (and fine-tuning's init) would use."""
    state = TrainerState.read(Path(ckpt_dir))
    return weights_info(read_config(ckpt_dir), state.step, state.ema and use_ema) | {"checkpoint": str(ckpt_dir)}


def read_config(ckpt_dir: str | Path) -> TrainJob:
    path = Path(ckpt_dir) / CONFIG
    if not path.is_file():
        raise ValueError(f"{path}: missing (not a lap checkpoint directory)")
    try:
        return TrainJob.model_validate(yaml.safe_load(path.read_text()))
    except (yaml.YAMLError, ValueError) as exc:
        raise ValueError(f"{path}: not a valid checkpoint config: {exc}") from None


def checkpoint_language_action(
    job: TrainJob, params_lang: LanguageActionConfig | None, *, what: str
) -> LanguageActionConfig:
    """The checkpoint's language_action section (its convention, text format, state tokens), which serving,
    evaluation and fine-tuning follow: the settings its shards were written with and its training read.

    A params file that sets any of its keys to another value is refused (ValueError naming both values): the
    texts would be decoded and the prompts built with settings the model never saw. Keys the params file leaves
    out take the checkpoint's."""
    ckpt = job.language_action
    if params_lang is None:
        return ckpt
    wrong = ckpt.disagreements(params_lang, only_set=True)
    if wrong:
        raise ValueError(
            f"{what}: the checkpoint was trained with language_action {'; '.join(wrong)} in the params file; set "
            "the params file's language_action to the checkpoint's, or leave those keys out (the checkpoint's are "
            "then used)"
        )
    return ckpt


def load_policy(ckpt_dir: str | Path, *, use_ema: bool = True, device: str | torch.device = "cpu") -> LoadedPolicy:
    """The model (EMA weights unless use_ema is false or there are none), tokenizers, stats and config."""
    from lap.model.tokenizer import load_tokenizer
    from lap.model.vla import build_model

    ckpt_dir = Path(ckpt_dir)
    job = read_config(ckpt_dir)
    if job.lora is not None:
        raise ValueError(
            f"{ckpt_dir}: a LoRA checkpoint (base weights and adapters apart); merge it first: "
            f"lap lora merge {ckpt_dir} OUT_DIR, then load OUT_DIR"
        )
    state = TrainerState.read(ckpt_dir)
    weights = ckpt_dir / (WEIGHTS if use_ema or not state.ema else RAW_WEIGHTS)
    if not weights.is_file():
        raise ValueError(f"{weights}: missing")
    try:
        tokenizer = load_tokenizer(ckpt_dir / TOKENIZER)
    except Exception as exc:  # the tokenizers library raises a bare Exception naming no file
        raise ValueError(f"{ckpt_dir / TOKENIZER}: cannot read the tokenizer: {exc}") from None
    model = build_model(job.model, device="meta")
    model.load_state_dict(read_weights(weights), strict=True, assign=True)
    model.to(device).eval()
    model.attach_tokenizer(tokenizer)
    fast_dir = ckpt_dir / FAST_TOKENIZER
    return LoadedPolicy(
        model=model,
        tokenizer=tokenizer,
        norm_stats=NormStats.load(ckpt_dir / NORM_STATS),
        config=job,
        fast_tokenizer=FastTokens.load(fast_dir) if fast_dir.is_dir() else None,
        step=state.step,
        uses_ema=state.ema and use_ema,
    )


def policy_files(ckpt_dir: Path) -> list[Path]:
    """The files and directories of a checkpoint that inference needs."""
    return [ckpt_dir / name for name in POLICY_FILES if (ckpt_dir / name).exists()]
