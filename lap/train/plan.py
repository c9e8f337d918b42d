"""`lap plan`: the peak memory per rank of one training step, measured under fake tensors, and its FLOPs.

    plan_step(StepSpec(preset="lap-3b", strategy="fsdp2", world_size=8, micro_batch=16)) -> StepMemory

How (the way torchtitan's memory estimation does it): a fake process group of `world_size` ranks and a
device mesh over it, then, under FakeTensorMode (tensors with shapes and dtypes but no storage), the
model is built, wrapped by lap.train.parallel.wrap exactly as training wraps it (activation
checkpointing, DDP / FSDP2 with its mixed precision), and two optimizer steps run on a batch laid out
as the loader lays it out at its longest (every row padded to max_token_len, two valid views; with
loader.pad_multiple a batch of shorter texts is padded less, so this is its worst case). torch's memory
trackers (FSDPMemTracker for FSDP2, MemTracker otherwise) count every storage that the dispatcher
allocates and frees, by kind. A step is what lap.train.step.train_step does: `micro_batches`
forward/backward passes (DDP reduces gradients on the last only; FSDP2 on every one unless
fsdp_reduce_every_micro_batch is off), global-norm clipping, AdamW, the EMA update. The tracker counts
the second step (the first creates AdamW's state; without FSDP2, an update on zero gradients does).

What is not simulated: DDP cannot be built on fake tensors, so a ddp plan is the single-rank step plus
DDP's gradient buckets (one float32 copy of every gradient, the reducer's default layout). Outside the
count: the CUDA context, NCCL buffers and the caching allocator's fragmentation (`fits` keeps a margin
for them).

The attention kernel. On CPU, fake and real tensors alike take torch's fused CPU flash kernel for both
the vision tower and the masked joint attention (`attention="fused"`): it saves the output and the
log-sum-exp, as CUDA's fused kernels (flash, memory-efficient, cuDNN) do. `attention="math"` forces
the math kernel, which also saves the softmax probabilities [B, heads, queries, keys] of every layer:
the difference between the two plans is what depends on the kernel.

LoRA (`StepSpec.lora`): the model is the one lap.train.lora trains, peft's adapters on the targeted nn.Linear
layers (float32) and the base frozen (no gradients, no AdamW state, no EMA), its matrices stored in
`lora.base_dtype` as training stores them (lap.train.lora.cast_frozen: 1-D parameters stay float32). Such a
plan is labelled "planned, not verified" in the table: only the CPU presets' LoRA steps were measured.

`measure_step` runs the same two steps with real tensors on CPU and reads the peak from a different
source, the profiler's allocation events; tests/unit/test_train_plan.py holds the two within 10%.

Legend: B micro-batch, L text tokens, M answer tokens per sample.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import types
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Literal

import torch
from torch import nn

from lap.config import EmaConfig, LoraConfig, ModelConfig, OptimConfig, ParallelConfig
from lap.methods import registry as methods
from lap.model.config import derive, get_preset
from lap.model.losses import answer_rows
from lap.model.synthetic import BOS, EOS, PAD
from lap.model.vla import LapModel, build_model
from lap.train import parallel
from lap.train.optim import Ema, build_optimizer
from lap.types import STATE_DIM, Batch

Strategy = Literal["none", "ddp", "fsdp2"]
PARTS = ("parameters", "gradients", "optimizer", "ema", "activations", "temporaries", "communication", "inputs")
"""The kinds a peak is broken into (StepMemory.parts)."""
_TRACKER_KINDS = {
    "Parameter": "parameters", "Buffer": "parameters", "Sharded Param": "parameters",
    "Unsharded Param": "parameters", "Gradient": "gradients", "Sharded Grad": "gradients",
    "Unsharded Grad": "gradients", "Optstate": "optimizer", "OptState": "optimizer", "Activation": "activations",
    "Temp": "temporaries", "All Gather": "communication", "Reduce Scatter": "communication", "Inputs": "inputs",
    "Other": "inputs",
}  # fmt: skip
"""MemTracker / FSDPMemTracker reference types -> PARTS (the batch is tracked as Inputs / Other)."""
_STEP = "lap.plan.step"


@dataclasses.dataclass(frozen=True, kw_only=True)
class StepSpec:
    """One rank's training step: model, parallelism, batch and kernels."""

    preset: str
    variant: str = methods.DEFAULT
    strategy: Strategy = "fsdp2"
    world_size: int = 8
    micro_batch: int = 8
    """Samples per forward/backward pass on each rank."""
    micro_batches: int = 1
    """Micro-batches per optimizer step on each rank (gradient accumulation); two are simulated when more:
    the second runs with the first one's gradients held, and further ones repeat it."""
    dtype: Literal["float32", "bfloat16"] = "bfloat16"
    """bfloat16: autocast compute, and FSDP2's bfloat16 parameters with float32 gradient reduction."""
    activation_checkpointing: bool = False
    attention: Literal["fused", "math"] = "fused"
    text_tokens: int | None = None
    """L; None: the preset's max_token_len (the loader's longest batch; loader.pad_multiple pads shorter ones less)."""
    answer_tokens: int | None = None
    """M; None: the variant's answer_tokens (lap.methods)."""
    ema: bool = True
    reshard_after_forward: bool = True
    fsdp_reduce_every_micro_batch: bool = True
    lora: LoraConfig | None = None
    """A LoRA fine-tune (lap.train.lora): adapters on lora.target_modules train (float32, with AdamW's state and the
    EMA), the base is frozen (no gradients, no optimizer state), its matrices in lora.base_dtype (the setting a
    finetune.lora run reads, so the plan describes that run). None: every weight trains."""

    def __post_init__(self) -> None:
        if self.strategy == "none" and self.world_size != 1:
            raise ValueError(f"strategy none is one rank, got world_size {self.world_size}")
        if min(self.world_size, self.micro_batch, self.micro_batches) < 1:
            raise ValueError("world_size, micro_batch and micro_batches must be positive")
        if self.answer_tokens is not None and not 0 <= self.answer_tokens <= self.num_text_tokens - 1:
            raise ValueError(f"answer_tokens {self.answer_tokens} must lie in [0, {self.num_text_tokens - 1}]")
        if self.frozen_dtype != "float32" and (self.strategy == "fsdp2" or self.dtype != "bfloat16"):
            raise ValueError(
                f"lora.base_dtype {self.frozen_dtype}: only with strategy none or ddp, and dtype bfloat16 (the matmuls "
                "of a bfloat16 base run in bfloat16, as in training)"
            )

    @property
    def frozen_dtype(self) -> str:
        """The frozen base matrices' dtype: lora.base_dtype (float32 without lora)."""
        return "float32" if self.lora is None else self.lora.base_dtype

    @property
    def model(self) -> ModelConfig:
        cfg = get_preset(self.preset)
        return derive(cfg, variant=self.variant, compute_dtype=self.dtype)

    @property
    def num_text_tokens(self) -> int:
        return self.text_tokens or get_preset(self.preset).max_token_len

    @property
    def num_answer_tokens(self) -> int:
        if not self.model.has_ce:
            return 0
        default = min(methods.get(self.variant).answer_tokens, self.num_text_tokens - 2)
        return default if self.answer_tokens is None else self.answer_tokens

    @property
    def parallel(self) -> ParallelConfig:
        return ParallelConfig(
            strategy="ddp" if self.strategy == "none" else self.strategy,
            mixed_precision=self.dtype,
            activation_checkpointing=self.activation_checkpointing,
            reshard_after_forward=self.reshard_after_forward,
            fsdp_reduce_every_micro_batch=self.fsdp_reduce_every_micro_batch,
        )


@dataclasses.dataclass(frozen=True)
class StepMemory:
    """The peak of one step on one rank, by kind (PARTS, bytes), and the FLOPs that go with it."""

    spec: StepSpec
    peak_bytes: int
    parts: dict[str, int]
    num_parameters: int
    flops_per_sample: float
    """Model FLOPs of one sample, forward + backward (LapModel.flops_per_sample)."""
    recompute_flops_per_sample: float
    """Extra forward FLOPs of one sample under activation checkpointing (the joint layers again); else 0."""
    attention_kernels: tuple[str, ...]
    """The attention ops the step dispatched."""
    seconds: float
    num_trainable_parameters: int | None = None
    """Parameters the optimizer updates (with lora: the adapters'; None: every parameter)."""

    @property
    def flops_per_step(self) -> float:
        """Model FLOPs of this rank's micro-batches in one optimizer step."""
        return self.flops_per_sample * self.spec.micro_batch * self.spec.micro_batches

    def fits(self, capacity_bytes: float, margin: float = 0.1) -> bool:
        """The tracked peak leaves `margin` of the device free (CUDA context, NCCL, fragmentation)."""
        return self.peak_bytes <= (1 - margin) * capacity_bytes

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self) | {"flops_per_step": self.flops_per_step}
        lora = self.spec.lora
        out["spec"]["lora"] = None if lora is None else lora.model_dump(mode="json")
        out["spec"]["frozen_dtype"] = self.spec.frozen_dtype
        return out


# -- the step --------------------------------------------------------------------------------------------


def make_batch(spec: StepSpec, images: torch.Tensor | None = None) -> Batch:
    """A micro-batch laid out as the loader's: BOS + prompt + M answer tokens (EOS last), padded to L.

    `images` (uint8 [B, V, H, W, 3]) defaults to random pixels; every view is valid."""
    cfg, B, L, M = spec.model, spec.micro_batch, spec.num_text_tokens, spec.num_answer_tokens
    gen = torch.Generator().manual_seed(0)
    used = L if M else L - 1  # one pad at the end when there is no answer, as a short prompt leaves
    tokens = torch.randint(3, cfg.vocab_size, (B, L), generator=gen)
    tokens[:, 0], tokens[:, used:] = BOS, PAD
    target = torch.zeros(B, L, dtype=torch.bool)
    if M:
        tokens[:, used - 1] = EOS
        target[:, used - M : used] = True
    if images is None:
        size = cfg.vision.image_size
        images = torch.randint(0, 256, (B, cfg.num_views, size, size, 3), generator=gen, dtype=torch.uint8)
    return Batch(
        images=images,
        image_valid=torch.ones(B, cfg.num_views, dtype=torch.bool),
        tokens=tokens,
        token_valid=tokens != PAD,
        target_mask=target,
        ce_weight=torch.ones(B),
        state=torch.rand(B, STATE_DIM, generator=gen) * 2 - 1,
        actions=torch.rand(B, cfg.action_horizon, cfg.action_dim, generator=gen) * 2 - 1,
        flow_weight=torch.ones(B),
        is_vqa=torch.zeros(B, dtype=torch.bool),
    )


def run_steps(
    module: nn.Module,
    batch: Batch,
    optimizer: torch.optim.Optimizer,
    ema: Ema | None,
    *,
    micro_batches: int,
    steps: range = range(2),
    clip_grad_norm: float | None = 1.0,
    before_forward: Callable[[], None] | None = None,
) -> None:
    """Optimizer steps `steps` as lap.train.step.train_step makes them, without its host-side reads of the
    loss and gradient norm (fake tensors have no values). Each step is a profiler range _STEP<i>.
    `before_forward` runs before each micro-batch (the trackers count one root forward at a time)."""
    for step in steps:
        with torch.profiler.record_function(f"{_STEP}{step}"):
            for i in range(micro_batches):
                if before_forward is not None:
                    before_forward()
                with parallel.gradient_sync(module, enabled=i == micro_batches - 1):
                    loss, _ = module(batch)
                    (loss / micro_batches).backward()
            params = [p for p in module.parameters() if p.grad is not None]
            if clip_grad_norm is not None and params:
                total = torch.nn.utils.get_total_norm([p.grad for p in params])
                torch.nn.utils.clip_grads_with_norm_(params, clip_grad_norm, total)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if ema is not None:
                ema.update(step + 1)


def _build(spec: StepSpec, runtime: parallel.Runtime, mesh: Any) -> tuple[LapModel, nn.Module, Any, Ema | None]:
    torch.manual_seed(0)
    model = build_model(spec.model, device="cpu") if spec.lora is None else _lora_model(spec)
    kind = "none" if spec.strategy == "ddp" and not runtime.distributed else spec.strategy  # see plan_step: ddp
    module = parallel.wrap(model, spec.parallel, runtime, mesh=mesh, kind=kind)
    optimizer = build_optimizer(module, OptimConfig())
    ema = Ema(model.named_parameters(), EmaConfig(decay=0.999, start_step=0), 2) if spec.ema else None
    return model, module, optimizer, ema


def _lora_model(spec: StepSpec) -> LapModel:
    """The model with spec.lora's adapters (float32), its frozen base matrices in spec.lora.base_dtype.

    peft moves each new adapter to its base layer's device (Module.to), which cannot swap fake tensors; so the
    adapters are put on a meta-device model outside fake mode, and the whole is then made on CPU (to_empty:
    fake tensors under plan_step, real ones under measure_step) and initialized as build_model initializes."""
    from torch._subclasses.fake_tensor import unset_fake_temporarily

    from lap.train import lora

    assert spec.lora is not None
    with unset_fake_temporarily():
        model = lora.apply_lora(build_model(spec.model, device="meta"), spec.lora)
    model.to_empty(device="cpu")
    model.reset_parameters()
    lora.cast_frozen(model, getattr(torch, spec.lora.base_dtype))  # as apply_lora stored them (to_empty keeps it)
    return model


# -- under fake tensors ----------------------------------------------------------------------------------


def plan_step(spec: StepSpec) -> StepMemory:
    """The peak memory of one training step of `spec` on one rank (module docstring), and its FLOPs."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    started = time.perf_counter()
    cfg = spec.model
    real = make_batch(spec, images=torch.empty(0, dtype=torch.uint8))  # the pixels are made fake below
    positions = answer_rows(real.token_valid, real.target_mask).nonzero(as_tuple=True)
    simulated = min(spec.micro_batches, 2)
    with _fake_process_group(spec) as (runtime, mesh), _attention_kernel(spec.attention), _no_value_checks():
        with FakeTensorMode(allow_non_fake_inputs=True):
            size = cfg.vision.image_size
            batch = dataclasses.replace(real, images=torch.empty(spec.micro_batch, cfg.num_views, size, size, 3,
                                                                 dtype=torch.uint8))  # fmt: skip
            model, module, optimizer, ema = _build(spec, runtime, mesh)
            _hand_over(model, positions)
            if spec.strategy == "fsdp2":  # its first forward also sets FSDP2 up (lazy init): a real first step
                run_steps(module, batch, optimizer, ema, micro_batches=simulated, steps=range(1))
            else:
                _first_update(module, optimizer, ema)
            # The tracker starts from what the first step left (parameters, optimizer state) and the
            # tensors handed to it (the batch and the EMA shadows, as inputs), and counts the second step.
            tracker = _tracker(module, optimizer, spec)
            shadows = list(ema.shadow) if ema is not None else []
            _track_inputs(tracker, [getattr(batch, f.name) for f in dataclasses.fields(batch)] + shadows)
            with tracker, _KernelLog() as kernels:
                run_steps(module, batch, optimizer, ema, micro_batches=simulated, steps=range(1, 2),
                          before_forward=tracker.reset_mod_stats)  # fmt: skip
            peak = next(iter(tracker.get_tracker_snapshot("peak").values()))
            ema_bytes = _nbytes(shadows)
            ddp_buckets = _nbytes([p for p in model.parameters() if p.requires_grad]) if spec.strategy == "ddp" else 0
    parts = _parts(peak)
    parts["inputs"] -= ema_bytes
    parts["ema"] += ema_bytes
    parts["communication"] += ddp_buckets
    return StepMemory(
        spec=spec,
        peak_bytes=sum(parts.values()),
        parts=parts,
        num_parameters=_num_parameters(cfg),
        flops_per_sample=_flops(spec)[0],
        recompute_flops_per_sample=_flops(spec)[1],
        attention_kernels=tuple(sorted(kernels.ops)),
        seconds=round(time.perf_counter() - started, 2),
        num_trainable_parameters=None if spec.lora is None else _num_trainable(spec),
    )


def _first_update(module: nn.Module, optimizer: torch.optim.Optimizer, ema: Ema | None) -> None:
    """What a first step of an unwrapped or DDP module leaves behind (AdamW's state, one EMA update), from
    zero gradients: the step's forward and backward would only cost time, their tensors are freed by its
    end (plans identical to the byte on the CPU presets). Not for FSDP2, whose first forward initializes
    it: lap-3b's plan then held 12.5 GiB more."""
    for p in module.parameters():
        if p.requires_grad:
            p.grad = torch.zeros_like(p)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    if ema is not None:
        ema.update(1)


@contextlib.contextmanager
def _fake_process_group(spec: StepSpec) -> Iterator[tuple[parallel.Runtime, Any]]:
    """A fake process group of spec.world_size ranks (we are rank 0) and its mesh, for FSDP2 plans."""
    import torch.distributed as dist

    runtime = parallel.Runtime(0, spec.world_size if spec.strategy == "fsdp2" else 1, 0, torch.device("cpu"))
    if spec.strategy != "fsdp2":
        yield runtime, None
        return
    if dist.is_initialized():
        raise ValueError("lap plan starts its own (fake) process group: run it outside a distributed job")
    from torch.distributed.device_mesh import init_device_mesh
    from torch.testing._internal.distributed.fake_pg import FakeStore

    dist.init_process_group("fake", rank=0, world_size=spec.world_size, store=FakeStore())
    try:
        yield runtime, init_device_mesh("cpu", (spec.world_size,))  # outside fake mode, as torchtitan
    finally:
        dist.destroy_process_group()


@contextlib.contextmanager
def _attention_kernel(kind: str) -> Iterator[None]:
    if kind == "fused":
        yield
        return
    from torch.nn.attention import SDPBackend, sdpa_kernel

    with sdpa_kernel(SDPBackend.MATH):
        yield


@contextlib.contextmanager
def _no_value_checks() -> Iterator[None]:
    """torch.distributions checks its parameters' values (the flow times' Beta): fake tensors have none."""
    previous = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        torch.distributions.Distribution.set_default_validate_args(previous)


def _hand_over(model: LapModel, positions: tuple[torch.Tensor, torch.Tensor]) -> None:
    """The two data-dependent steps of a training forward, answered from the real batch: the batch's value
    checks (the batch is made here, to the model's shapes) and the answer positions (the CE's row count)."""
    model._check_batch = lambda batch, **kwargs: None
    model._answer_positions = lambda batch: positions


def _tracker(module: nn.Module, optimizer: torch.optim.Optimizer, spec: StepSpec) -> Any:
    if spec.strategy == "fsdp2":
        from torch.distributed._tools.fsdp2_mem_tracker import FSDPMemTracker

        tracker = FSDPMemTracker(module, optimizer)
    else:
        from torch.distributed._tools.mem_tracker import MemTracker

        tracker = MemTracker()
        tracker.track_external(module, optimizer)
    tracker._update_peak_stats = types.MethodType(_global_peak_only, tracker)
    _no_grad_hooks_on_frozen(tracker, module)
    return tracker


class _NoHook:
    def remove(self) -> None:
        pass


def _no_grad_hooks_on_frozen(tracker: Any, module: nn.Module) -> None:
    """MemTracker (torch 2.13) registers a gradient hook on every parameter of a module it enters, which raises
    for a frozen one (LoRA's base): mark those as hooked already (with handles that remove nothing)."""
    for param in module.parameters():
        if not param.requires_grad:
            tracker._param_to_grad_hook_handles[param] = (_NoHook(), _NoHook())


def _global_peak_only(tracker: Any, peak_state: Any) -> None:
    """The trackers' peak update (torch 2.13's MemTracker._update_peak_stats) without the per-module peaks,
    which it updates for every module on every op: the plan reads only the step's peak, and 27B's step
    took 20 minutes with them."""
    for device, snapshot in tracker._curr_mem_snap.items():
        if tracker._peak_mem.get(device, 0) < snapshot["Total"]:
            tracker._peak_mem[device] = snapshot["Total"]
            tracker._peak_mem_snap[device] = dict(snapshot)


def _track_inputs(tracker: Any, tensors: list[Any]) -> None:
    tensors = [t for t in tensors if isinstance(t, torch.Tensor)]
    if hasattr(tracker, "track_inputs"):  # FSDPMemTracker (its track_external does nothing)
        tracker.track_inputs(tuple(tensors))
    else:
        tracker.track_external(*tensors)


class _KernelLog(torch.utils._python_dispatch.TorchDispatchMode):
    """Records which attention ops run (the math kernel is composite: its softmax shows, not its name)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: set[str] = set()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        name = func.overloadpacket.__name__
        fused = "attention" in name and "backward" not in name
        if fused or (name in ("_softmax", "_safe_softmax") and args[0].dim() == 4):
            # A fused kernel, or the math kernel's softmax over [B, heads, queries, keys] (the CE's is
            # _log_softmax, the vision keypoints' is over [views, patches, channels]).
            self.ops.add(name)
        return func(*args, **(kwargs or {}))


def _parts(peak: dict[Any, int]) -> dict[str, int]:
    parts = dict.fromkeys(PARTS, 0)
    for kind, nbytes in peak.items():
        if kind != "Total":
            parts[_TRACKER_KINDS[kind.value]] += int(nbytes)
    return parts


def _nbytes(tensors: Sequence[torch.Tensor]) -> int:
    """Bytes of the tensors' local storage (a DTensor's shard)."""
    from torch.distributed.tensor import DTensor

    local = [t.to_local() if isinstance(t, DTensor) else t for t in tensors]
    return sum(t.untyped_storage().nbytes() for t in local)


def _num_trainable(spec: StepSpec) -> int:
    """The adapters' parameters: rank * (in + out) per targeted nn.Linear."""
    from lap.train import lora

    assert spec.lora is not None
    return lora.num_adapter_parameters(lora.apply_lora(build_model(spec.model, device="meta"), spec.lora))


def _num_parameters(cfg: ModelConfig) -> int:
    return build_model(cfg, device="meta").num_parameters()


def _flops(spec: StepSpec) -> tuple[float, float]:
    """(model FLOPs of one training sample, the joint layers' forward again under activation checkpointing)."""
    from lap.model import sizes

    model = build_model(spec.model, device="meta")
    L, M = spec.num_text_tokens, spec.num_answer_tokens
    recompute = sizes.forward_flops(model, L, num_answer_tokens=M)["layers"] if spec.activation_checkpointing else 0
    return model.flops_per_sample(L, num_answer_tokens=M), float(recompute)


# -- the real step, for validation -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MeasuredStep:
    """A real step: its peak bytes allocated (CPU: profiler events from before the build; CUDA: the caching
    allocator's max_memory_allocated), what stays allocated after it, and the timed steps' mean seconds."""

    spec: StepSpec
    peak_bytes: int
    persistent_bytes: int  # parameters, optimizer state, EMA, batch
    seconds: float
    step_seconds: float | None = None


def measure_step(spec: StepSpec, *, device: str = "cpu", timed_steps: int = 0) -> MeasuredStep:
    """The same steps with real tensors on `device` (world size: the initialized process group, else 1).

    Memory comes from a different source than the trackers plan_step uses. CPU: the profiler's allocation
    and free events, summed in time order from before the model is built, peak inside the second step.
    CUDA: torch.cuda.max_memory_allocated over the second step. `timed_steps` more steps are timed after it."""
    import torch.distributed as dist

    started = time.perf_counter()
    world = dist.get_world_size() if dist.is_initialized() else 1
    if world != spec.world_size:
        raise ValueError(f"measure_step: the process group has {world} ranks, the spec {spec.world_size}")
    rank = dist.get_rank() if dist.is_initialized() else 0
    runtime = parallel.Runtime(rank, world, rank, torch.device(device))
    steps = min(spec.micro_batches, 2)
    if runtime.device.type == "cpu":
        from torch.profiler import ProfilerActivity, profile

        with _attention_kernel(spec.attention), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as p:
            batch = make_batch(spec)
            _, module, optimizer, ema = _build(spec, runtime, None)
            run_steps(module, batch, optimizer, ema, micro_batches=steps)
        peak, final = _profiled_peak(p, f"{_STEP}1")
        step_s = _timed(module, batch, optimizer, ema, steps, timed_steps, runtime)
        return MeasuredStep(spec, peak, final, round(time.perf_counter() - started, 2), step_s)
    with _attention_kernel(spec.attention):
        batch = make_batch(spec).to(runtime.device)
        _, module, optimizer, ema = _build(spec, runtime, None)
        run_steps(module, batch, optimizer, ema, micro_batches=steps, steps=range(1))
        torch.cuda.synchronize(runtime.device)
        torch.cuda.reset_peak_memory_stats(runtime.device)
        run_steps(module, batch, optimizer, ema, micro_batches=steps, steps=range(1, 2))
        torch.cuda.synchronize(runtime.device)
        peak, final = torch.cuda.max_memory_allocated(runtime.device), torch.cuda.memory_allocated(runtime.device)
        step_s = _timed(module, batch, optimizer, ema, steps, timed_steps, runtime)
    return MeasuredStep(spec, peak, final, round(time.perf_counter() - started, 2), step_s)


def _timed(module: nn.Module, batch: Batch, optimizer: Any, ema: Ema | None, micro: int, n: int,
           runtime: parallel.Runtime) -> float | None:  # fmt: skip
    """Mean seconds of n more optimizer steps (None when n is 0)."""
    if not n:
        return None
    sync = torch.cuda.synchronize if runtime.device.type == "cuda" else (lambda *_: None)
    sync(runtime.device)
    began = time.perf_counter()
    run_steps(module, batch, optimizer, ema, micro_batches=micro, steps=range(2, 2 + n))
    sync(runtime.device)
    return (time.perf_counter() - began) / n


def _profiled_peak(prof: Any, range_name: str) -> tuple[int, int]:
    """(peak of the running allocation total inside the named range, the total at the end)."""
    events = prof.profiler.kineto_results.events()
    (start, end), *_ = [(e.start_ns(), e.end_ns()) for e in events if e.name() == range_name]
    current = peak = 0
    for ts, nbytes in sorted((e.start_ns(), e.nbytes()) for e in events if e.name() == "[memory]"):
        current += nbytes
        if start <= ts <= end:
            peak = max(peak, current)
    return peak, current


# -- tables ------------------------------------------------------------------------------------------------

H100_80GB_BYTES = 81_559 * 2**20
"""What an 80 GB H100 (SXM, HBM3) reports as total memory (nvidia-smi: 81,559 MiB)."""


def accumulation(global_batch: int | None, micro_batch: int, world_size: int) -> int:
    """Micro-batches per optimizer step on each rank (lap.train.inputs.accumulation's rule)."""
    if global_batch is None:
        return 1
    if global_batch % (micro_batch * world_size):
        raise ValueError(f"global batch {global_batch} is not a multiple of micro-batch {micro_batch} x {world_size}")
    return global_batch // (micro_batch * world_size)


_SHORT = dict(zip(PARTS, ("params", "grads", "optim", "ema", "acts", "temps", "comm", "inputs"), strict=True))


def format_table(plans: Sequence[StepMemory], capacity_bytes: float = H100_80GB_BYTES, margin: float = 0.1) -> str:
    """One line per plan: the peak and its parts in GiB, this rank's TFLOP per step, and whether it fits."""
    lines = [
        f"{'preset':<16}{'strategy':>9}{'ranks':>6}{'micro':>6}{'accum':>6}{'AC':>4}{'attn':>6}{'peak GiB':>9}"
        + "".join(f"{_SHORT[p]:>8}" for p in PARTS)
        + f"{'TFLOP':>8}{'fits':>6}"
    ]
    for m in plans:
        s = m.spec
        name = s.preset if s.lora is None else f"{s.preset}+lora{s.lora.rank}"
        row = f"{name:<16}{s.strategy:>9}{s.world_size:>6}{s.micro_batch:>6}{s.micro_batches:>6}"
        row += f"{'on' if s.activation_checkpointing else 'off':>4}{s.attention:>6}{m.peak_bytes / 2**30:>9.2f}"
        row += "".join(f"{m.parts[p] / 2**30:>8.2f}" for p in PARTS)
        tflop = (m.flops_per_step + m.recompute_flops_per_sample * s.micro_batch * s.micro_batches) / 1e12
        lines.append(row + f"{tflop:>8.1f}{'yes' if m.fits(capacity_bytes, margin) else 'no':>6}")
    lines.append(
        "GiB per rank at the step's peak (FakeTensorMode + torch's memory trackers); TFLOP: this rank's micro-batches"
        f" per step, recompute included; fits: peak <= {1 - margin:.0%} of {capacity_bytes / 2**30:.1f} GiB"
    )
    for m in plans:
        if m.spec.lora is not None:
            lines.append(_lora_note(m))
            break
    return "\n".join(lines)


def _lora_note(m: StepMemory) -> str:
    """The +lora rows: what trains, and that a GPU has not measured them (the CPU presets' plans were)."""
    s = m.spec
    assert s.lora is not None
    return (
        f"+loraR: LoRA rank R on {','.join(s.lora.target_modules)} ({m.num_trainable_parameters:,} adapter parameters,"
        f" float32 with AdamW state and EMA), base frozen in {s.frozen_dtype}: planned, not verified on a GPU"
        " (the plan matches the profiled CPU step of the tiny preset; TFLOP counts a full fine-tune's backward)"
    )
