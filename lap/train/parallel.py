"""The only place that knows about ranks: the runtime, DDP / FSDP2 wrapping, gradient sync, collectives.

The model (lap/model) is single-device and has several entry points (compute_loss, sample_actions).
DDP and FSDP2 hook `forward`, so the wrapper goes around a `PolicyModule` whose forward dispatches to
them: every call goes through the wrapper, and DDP's reducer and FSDP2's all-gathers see it.

FSDP2 (`fully_shard`): each vision block and each joint layer is one unit, then the root (embedding,
projector, norms, action head). On GPU the units compute in bfloat16 and reduce gradients in float32
(`parallel.mixed_precision: auto`); on CPU everything stays float32 (gloo). Activation checkpointing
replaces each joint layer's forward with a non-reentrant torch.utils.checkpoint call, which keeps the
parameter names (and so the checkpoint keys) unchanged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import warnings
from collections.abc import Iterator
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from lap.config import ParallelConfig
from lap.model.vla import LapModel
from lap.types import Batch

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Runtime:
    """Where this process sits in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    cpus: float | None = None  # CPUs reserved for this worker (Ray), None when unknown

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def local_runtime(cfg: ParallelConfig) -> Runtime:
    """World size 1, or the torchrun environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        backend = cfg.backend if cfg.backend != "auto" else ("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend)
    return Runtime(int(os.environ.get("RANK", "0")), world_size, local_rank, device)


def set_threads(num_threads: int | None, runtime: Runtime) -> int:
    """torch intra-op threads: the configured number, else the CPUs reserved for this worker (>= 1)."""
    if num_threads is None:
        num_threads = max(1, int(runtime.cpus)) if runtime.cpus is not None else (os.cpu_count() or 1)
    torch.set_num_threads(num_threads)
    return num_threads


# -- the module every call goes through ----------------------------------------------------------------


class PolicyModule(nn.Module):
    """forward(batch) -> (loss, metrics); forward(batch, task="sample", noise=...) -> sampled actions."""

    def __init__(self, model: LapModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Batch, *, task: str = "loss", num_steps: int = 10, noise: Tensor | None = None) -> Any:
        if task == "loss":
            return self.model.compute_loss(batch)
        if task == "sample":
            return self.model.sample_actions(batch, num_steps=num_steps, noise=noise)
        raise ValueError(f"task: expected 'loss' or 'sample', got {task!r}")


def unwrap(module: nn.Module) -> LapModel:
    """The LapModel inside a PolicyModule, DDP or FSDP2 wrapper (FSDP2 keeps the same module objects)."""
    inner = module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module
    return inner.model if isinstance(inner, PolicyModule) else inner


def find_unused(cfg: ParallelConfig, model: LapModel) -> bool:
    """The method's default (pi0 trains no CE, so the last VLM layer's MLP and the final VLM norm get no gradient)."""
    if cfg.find_unused_parameters is not None:
        return cfg.find_unused_parameters
    return model.config.method.find_unused_parameters


def strategy(cfg: ParallelConfig, runtime: Runtime) -> str:
    """none at world size 1, else the configured ddp / fsdp2."""
    return cfg.strategy if runtime.distributed else "none"


def wrap(
    model: LapModel, cfg: ParallelConfig, runtime: Runtime, *, mesh: Any = None, kind: str | None = None
) -> nn.Module:
    """The model on its device, with activation checkpointing and DDP / FSDP2 as configured.

    lap.train.plan's options: `mesh`, the FSDP2 device mesh made by the caller (outside fake-tensor mode);
    `kind`, none / ddp / fsdp2 instead of strategy(cfg, runtime) (FSDP2 on one rank: its mixed precision)."""
    if any(p.device != runtime.device for p in model.parameters()):
        model.to(runtime.device)  # (a no-op move would still swap every parameter: fake tensors cannot be)
    if cfg.activation_checkpointing:
        for layer in model.layers:
            _checkpoint_forward(layer)
    module = PolicyModule(model)
    kind = kind or strategy(cfg, runtime)
    if kind == "ddp":
        ids = [runtime.device.index] if runtime.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(
            module, device_ids=ids, find_unused_parameters=find_unused(cfg, model)
        )
    if kind == "fsdp2":
        return _fully_shard(module, cfg, runtime, mesh)
    return module


def _checkpoint_forward(layer: nn.Module) -> None:
    forward = layer.forward

    def recomputed(*args: Any, **kwargs: Any) -> Any:
        return checkpoint(forward, *args, use_reentrant=False, **kwargs)

    layer.forward = recomputed


def _fully_shard(module: PolicyModule, cfg: ParallelConfig, runtime: Runtime, mesh: Any = None) -> nn.Module:
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    if mesh is None:
        mesh = init_device_mesh(runtime.device.type, (runtime.world_size,))
    bf16 = cfg.mixed_precision == "bfloat16" or (cfg.mixed_precision == "auto" and runtime.device.type == "cuda")
    mp = MixedPrecisionPolicy()
    if bf16:
        mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    model = module.model
    # Joint layers return views of their outputs; the warning is about in-place ops on them, which the
    # model never does (it builds new stream records from each layer's outputs).
    warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")
    for unit in [*model.vision.blocks, *model.layers]:
        fully_shard(unit, mesh=mesh, reshard_after_forward=cfg.reshard_after_forward, mp_policy=mp)
    fully_shard(module, mesh=mesh, reshard_after_forward=cfg.reshard_after_forward, mp_policy=mp)
    module.reduce_every_micro_batch = cfg.fsdp_reduce_every_micro_batch  # read by gradient_sync
    log.info("FSDP2 over %d ranks (%s), %s", runtime.world_size, runtime.device.type, "bf16" if bf16 else "fp32")
    return module


@contextlib.contextmanager
def gradient_sync(module: nn.Module, enabled: bool) -> Iterator[None]:
    """Inside, backward reduces gradients across ranks only when enabled (the last micro-batch of a step);
    FSDP2 reduces every micro-batch unless parallel.fsdp_reduce_every_micro_batch is off."""
    if isinstance(module, nn.parallel.DistributedDataParallel) and not enabled:
        with module.no_sync():
            yield
        return
    set_sync = getattr(module, "set_requires_gradient_sync", None)  # FSDP2 modules
    if set_sync is not None:
        set_sync(enabled or getattr(module, "reduce_every_micro_batch", False))
    yield


# -- collectives (no-ops at world size 1) -----------------------------------------------------------


def all_reduce_sum(values: Tensor, runtime: Runtime) -> Tensor:
    """Elementwise sum over ranks (float64 on the runtime's device)."""
    values = values.to(device=runtime.device, dtype=torch.float64)
    if runtime.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def all_gather_object(obj: Any, runtime: Runtime) -> list[Any]:
    if not runtime.distributed:
        return [obj]
    out: list[Any] = [None] * runtime.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(runtime: Runtime) -> None:
    if runtime.distributed:
        dist.barrier()


def full_tensor(t: Tensor) -> Tensor:
    """The whole tensor of a DTensor shard (a collective: every rank calls it), or the tensor itself."""
    from torch.distributed.tensor import DTensor

    return t.full_tensor() if isinstance(t, DTensor) else t
