"""`lap plan` against a real GPU: training steps of a preset on one device, with the measured step time,
MFU and peak memory next to the plan's peak (fake tensors on CPU) for the same step.

For each case (FSDP2 on one rank: bfloat16 parameters, float32 gradient reduction; micro-batch;
activation checkpointing) the script runs lap.train.plan.plan_step, then measure_step on the device:
two warm-up steps, the second one's torch.cuda.max_memory_allocated as the measured peak, then
--steps timed steps. MFU = model FLOPs of a step (LapModel.flops_per_sample x micro-batch, backward
= 2 x forward; recompute not counted) / step seconds / the device's dense bfloat16 peak (--peak-tflops;
by default from the device name: H100 / H200 989, A100 312). The plan leaves out the CUDA context and
the allocator's caching, which max_memory_allocated leaves out too.

    python benchmarks/plan_gpu.py [--preset lap-3b] [--micro-batch 2 8] [--steps 5] [--no-ema] [--json out.json]
                                  [--lora-rank 16 [--lora-base-dtype bfloat16]]

--lora-rank R plans and measures a LoRA fine-tune instead (finetune.lora: adapters of rank R on the default
target_modules, float32 with their AdamW state; the base frozen in --lora-base-dtype, bfloat16 by default), on one
rank without FSDP2 (strategy none: a frozen bfloat16 base is not sharded), as `lap plan --lora-rank` plans it.

lap-3b on one 80 GB GPU peaks at AdamW's update (75 GiB with the EMA, `lap plan lap-3b --world-size 1`):
scripts/gpu_check.sh runs it without the EMA (62.5 GiB), which leaves the CUDA context its room.
    python benchmarks/plan_gpu.py --device cpu --preset tiny --micro-batch 2 --steps 1   # the dry run
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import logging
import multiprocessing
import os
import socket
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lap.config import LoraConfig  # noqa: E402
from lap.train.plan import StepSpec, measure_step, plan_step  # noqa: E402

PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0}
"""Dense bfloat16 tensor-core peaks (NVIDIA's datasheets; SXM parts)."""


def _one_thread() -> None:
    torch.set_num_threads(1)


def plan_all(specs: list[StepSpec]) -> list:
    """plan_step of each spec, each in a spawned process of its own and all at once: a lap-3b plan is minutes
    of single-threaded Python (DTensor dispatch), and the GPU machine has the cores for them."""
    workers = max(1, min(len(specs), (os.cpu_count() or 1) - 1))
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_one_thread) as pool:
        return list(pool.map(plan_step, specs))


def device_peak(device: str, given: float | None) -> float | None:
    if given is not None:
        return given * 1e12
    if device.startswith("cuda"):
        name = torch.cuda.get_device_name(torch.device(device))
        return next((t * 1e12 for key, t in PEAK_TFLOPS.items() if key in name), None)
    return None


def init_one_rank(device: str) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    backend = "nccl" if device.startswith("cuda") else "gloo"
    torch.distributed.init_process_group(backend, init_method=f"tcp://127.0.0.1:{port}", rank=0, world_size=1)
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lap-3b")
    parser.add_argument("--micro-batch", type=int, nargs="+", default=[2, 8])
    parser.add_argument("--recompute", choices=["off", "on", "both"], default="both")
    parser.add_argument("--steps", type=int, default=5, help="timed steps after the two warm-up steps")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--peak-tflops", type=float, default=None, help="dense bf16 peak of the device")
    parser.add_argument("--no-ema", action="store_true", help="without the EMA's float32 copy of the weights")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--lora-rank", type=int, default=None, help="a LoRA fine-tune of this rank (one rank, no FSDP2)"
    )
    parser.add_argument("--lora-base-dtype", choices=["float32", "bfloat16"], default="bfloat16")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.device == "cpu":
        torch.set_num_threads(os.cpu_count() or 1)
    peak = device_peak(args.device, args.peak_tflops)
    name = torch.cuda.get_device_name(torch.device(args.device)) if args.device.startswith("cuda") else "cpu"
    checkpointing = {"off": (False,), "on": (True,), "both": (False, True)}[args.recompute]
    lora = None if args.lora_rank is None else LoraConfig(rank=args.lora_rank, base_dtype=args.lora_base_dtype)
    specs = [
        StepSpec(preset=args.preset, strategy="fsdp2" if lora is None else "none", world_size=1, micro_batch=micro,
                 dtype="bfloat16", activation_checkpointing=recompute, ema=not args.no_ema, lora=lora)
        for micro in args.micro_batch for recompute in checkpointing
    ]  # fmt: skip
    plans = plan_all(specs)  # before the real process group: each plan makes a fake one
    init_one_rank(args.device)
    rows = []
    for spec, plan in zip(specs, plans, strict=True):
        try:
            measured = measure_step(spec, device=args.device, timed_steps=args.steps)
        except torch.OutOfMemoryError as exc:
            rows.append({"spec": dataclasses.asdict(spec), "plan_bytes": plan.peak_bytes, "error": str(exc)[:200]})
            torch.cuda.empty_cache()
            continue
        flops = plan.flops_per_step
        mfu = flops / measured.step_seconds / peak if peak and measured.step_seconds else None
        rows.append({
            "spec": dataclasses.asdict(spec), "plan_bytes": plan.peak_bytes, "plan_parts": plan.parts,
            "measured_bytes": measured.peak_bytes, "step_seconds": measured.step_seconds,
            "samples_per_s": spec.micro_batch / measured.step_seconds, "model_flops_per_step": flops, "mfu": mfu,
        })  # fmt: skip
    torch.distributed.destroy_process_group()
    what = "FSDP2" if lora is None else f"LoRA rank {lora.rank} (base frozen in {lora.base_dtype})"
    print(f"{args.preset}, {what} on one {name}, bfloat16, {args.steps} timed steps"
          + (f", dense bf16 peak {peak / 1e12:.0f} TFLOP/s" if peak else ""))  # fmt: skip
    print(f"{'micro':>6}{'AC':>4}{'plan GiB':>10}{'measured GiB':>14}{'plan/measured':>15}{'step s':>9}"
          f"{'samples/s':>11}{'MFU':>7}")  # fmt: skip
    for r in rows:
        s = r["spec"]
        recompute = "on" if s["activation_checkpointing"] else "off"
        head = f"{s['micro_batch']:>6}{recompute:>4}{r['plan_bytes'] / 2**30:>10.2f}"
        if "error" in r:
            print(head + f"   out of memory: {r['error']}")
            continue
        mfu = f"{r['mfu']:.1%}" if r["mfu"] is not None else "-"
        print(head + f"{r['measured_bytes'] / 2**30:>14.2f}{r['plan_bytes'] / r['measured_bytes']:>15.3f}"
              f"{r['step_seconds']:>9.3f}{r['samples_per_s']:>11.1f}{mfu:>7}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps({"device": name, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
