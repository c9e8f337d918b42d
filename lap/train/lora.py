"""LoRA fine-tuning with peft: low-rank adapters on the model's nn.Linear layers, the base weights frozen.

    apply_lora(model, cfg)          the same LapModel, each targeted nn.Linear replaced by peft's lora.Linear, the
                                    frozen base's matrices in cfg.base_dtype
    merge_lora(model)               the same LapModel with every adapter folded into its base weight
    merge_checkpoint(src, out)      a plain checkpoint directory (`lap lora merge`), loaded like any other

peft wraps our layers as they are: they are plain nn.Linear modules, so `inject_adapter_in_model` on the torch
module replaces each targeted one by a lora.Linear that keeps the original as `base_layer`, and the LapModel
stays the module the loop, the DDP / FSDP2 wrappers and the checkpoints see (no PeftModel in between, whose
forward and `base_model.model.` key prefix the rest of lap does not expect). No adapter code of our own.

Parameter names change only under targeted layers: `<name>.weight` becomes `<name>.base_layer.weight`, next to
`<name>.lora_A.default.weight` [rank, in] and `<name>.lora_B.default.weight` [out, rank] (B starts at zero, so
the wrapped model computes what the base does until the first update). A LoRA checkpoint's model.safetensors
holds these names (what a resume and `merge_checkpoint` read), its adapter.safetensors the adapters alone.

A bfloat16 base (`base_dtype`, for a 3B model on one GPU): every frozen parameter of 2 or more dims (Linear and
embedding weights, conv kernels) is stored in bfloat16, and the model must compute in bfloat16 (its
compute_dtype: autocast over every public forward, which the finetune stage sets for such a run), since a float32
input cannot meet a bfloat16 weight in a matmul. The 1-D parameters (norm scales, biases: under 0.1% of the
bytes) stay float32, as do the adapters and their AdamW state: autocast casts an adapter to bfloat16 for its
matmul, its gradient and update are float32. A merge upcasts the base and adds the update in float32 (a bfloat16
sum would round away most of an update smaller than the base weight's bfloat16 step): merged checkpoints are
float32.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from lap.config import LoraConfig
from lap.model.vla import LapModel, build_model
from lap.train import checkpoint
from lap.train.job import TrainJob

log = logging.getLogger(__name__)

ADAPTER_NAME = "default"
"""peft's adapter name (the `default` in the adapters' parameter names)."""
ADAPTER_MARK = ".lora_"
"""What every adapter parameter's name contains (lora_A, lora_B)."""


def linear_names(model: nn.Module) -> list[str]:
    """The distinct last parts of the names of the model's nn.Linear layers (what target_modules may name)."""
    return sorted({name.rsplit(".", 1)[-1] for name, module in model.named_modules() if isinstance(module, nn.Linear)})


def check_targets(model: nn.Module, cfg: LoraConfig, *, key: str = "finetune.lora.target_modules") -> None:
    """ValueError naming `key` when a target is not the name of one of the model's nn.Linear layers."""
    known = linear_names(model)
    unknown = [name for name in cfg.target_modules if name not in known]
    if unknown:
        raise ValueError(f"{key}: {unknown} name no nn.Linear layer of the model; its Linear layers are {known}")


def _peft():  # noqa: ANN202 (peft is imported only when LoRA is used)
    try:
        import peft
    except ImportError:
        raise ImportError("finetune.lora needs peft: pip install -e '.[hf]' (peft>=0.21,<0.22)") from None
    return peft


def peft_config(cfg: LoraConfig):  # noqa: ANN201
    """peft's LoraConfig for ours (no bias adapters: a merge then changes only the weights)."""
    peft = _peft()
    return peft.LoraConfig(
        r=cfg.rank, lora_alpha=cfg.alpha, lora_dropout=cfg.dropout, target_modules=list(cfg.target_modules),
        bias="none",
    )  # fmt: skip


def apply_lora(model: LapModel, cfg: LoraConfig) -> LapModel:
    """Adapters on the targeted layers, in place (on the base weights' device, float32); every other parameter
    frozen, so the optimizer (lap.train.optim.build_optimizer) and the EMA see only the adapters, and the frozen
    matrices stored in cfg.base_dtype (cast_frozen)."""
    peft = _peft()
    check_targets(model, cfg)
    if cfg.base_dtype == "bfloat16" and model.config.compute_dtype != "bfloat16":
        raise ValueError(
            "finetune.lora.base_dtype bfloat16 needs the model's compute_dtype bfloat16 (a float32 matmul cannot "
            f"read a bfloat16 weight), not {model.config.compute_dtype}"
        )
    peft.inject_adapter_in_model(peft_config(cfg), model, adapter_name=ADAPTER_NAME)
    for name, param in model.named_parameters():
        param.requires_grad_(ADAPTER_MARK in name)
    cast_frozen(model, getattr(torch, cfg.base_dtype))
    return model


@torch.no_grad()
def cast_frozen(model: nn.Module, dtype: torch.dtype) -> None:
    """Store every frozen parameter of 2 or more dims in `dtype` (the 1-D ones, norm scales and biases, stay)."""
    for param in model.parameters():
        if not param.requires_grad and param.ndim >= 2 and param.dtype != dtype:
            param.data = param.data.to(dtype)


def is_adapter(name: str) -> bool:
    return ADAPTER_MARK in name


def num_adapter_parameters(model: nn.Module) -> int:
    return sum(p.numel() for name, p in model.named_parameters() if is_adapter(name))


@torch.no_grad()
def merge_lora(model: LapModel) -> LapModel:
    """Fold every adapter into its base weight (W + alpha / rank * B A, peft's merge) and put the base nn.Linear
    back in its place: the model's names and forward are then a plain LapModel's. Every parameter trainable again."""
    _peft()
    from peft.tuners.tuners_utils import BaseTunerLayer

    wrapped = [(name, module) for name, module in model.named_modules() if isinstance(module, BaseTunerLayer)]
    for name, module in wrapped:
        module.merge(adapter_names=[ADAPTER_NAME])
        parent, _, child = name.rpartition(".")
        setattr(model.get_submodule(parent), child, module.get_base_layer())
    model.requires_grad_(True)
    return model


def merged_weights(job: TrainJob, weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A LoRA run's state dict (base + adapters) as a plain LapModel's (adapters merged), in float32: a bfloat16
    base is upcast (exactly) before the update is added."""
    assert job.lora is not None
    model = apply_lora(build_model(job.model, device="cpu"), job.lora.model_copy(update={"base_dtype": "float32"}))
    model.load_state_dict(weights, strict=True)  # copies each bfloat16 tensor into its float32 parameter
    return {k: v.contiguous() for k, v in merge_lora(model).state_dict().items()}


def merge_checkpoint(src: Path, out: Path) -> Path:
    """Write `out`: the LoRA checkpoint `src` with its adapters merged (model.safetensors and, with EMA,
    model_raw.safetensors), its config without `lora`, and its tokenizers, statistics and trainer state. The
    resume state (train_state/) is left out: `out` is for inference and for fine-tuning from."""
    src, out = Path(src), Path(out)
    job = checkpoint.read_config(src)
    if job.lora is None:
        raise ValueError(f"{src}: not a LoRA checkpoint (its config.yaml has no lora section); nothing to merge")
    if out.exists():
        raise ValueError(f"{out}: exists; give a new directory for the merged checkpoint")
    out.mkdir(parents=True)
    for name in (checkpoint.WEIGHTS, checkpoint.RAW_WEIGHTS):
        if (src / name).is_file():
            weights = checkpoint.read_weights(src / name)
            kind = "ema" if name == checkpoint.WEIGHTS and (src / checkpoint.RAW_WEIGHTS).is_file() else "raw"
            save_file(merged_weights(job, weights), str(out / name), metadata={"weights": kind, "lora": "merged"})
    for name in (checkpoint.TRAINER_STATE, checkpoint.NORM_STATS, checkpoint.TOKENIZER, checkpoint.FAST_TOKENIZER):
        if (src / name).is_dir():
            shutil.copytree(src / name, out / name)
        elif (src / name).is_file():
            shutil.copyfile(src / name, out / name)
    tags = job.tags | {"lora_merged_from": str(src), "lora": json.dumps(job.lora.model_dump(mode="json"))}
    checkpoint.write_config(job.model_copy(update={"lora": None, "tags": tags}), out)
    log.info("merged the LoRA adapters of %s into %s", src, out)
    return out
