"""Model throughput on this machine, for the `tiny` and `small` presets, measured in one run:

- training samples/s (forward + backward + AdamW step) in float32 and under bfloat16 autocast;
- achieved FLOP/s = LapModel.flops_per_sample x samples/s, as a fraction of this machine's matmul peak,
  measured here as the best float32 and bfloat16 matmul over a few shapes (same dtype as denominator);
- action-sampling latency (10 Euler steps, batch 1) with the prefix key/value cache and without it.

Times are the best of --repeats runs (wall clock), so a busy machine inflates them less. The default
is one torch thread: on a machine shared with other jobs, OpenMP threads spin-waiting for each other
made the two-thread run 10-70x slower (`--threads 0` uses torch's default). The batches are synthetic,
laid out as the loader lays them out.

    .venv/bin/python benchmarks/model.py [--batch-size 8] [--prompt-len 48] [--answer-len 24] [--threads N]
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

import torch

from lap.model import build_model
from lap.model.config import derive, get_preset
from lap.model.synthetic import synthetic_batch

log = logging.getLogger("benchmarks.model")

PRESETS = ("tiny", "small")
DTYPES = ("float32", "bfloat16")


def best_seconds(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


SHAPES = ((128, 128, 128), (256, 256, 256), (512, 512, 512), (1024, 256, 1024), (1024, 1024, 1024), (2048, 2048, 2048))
"""(m, k, n) matmuls tried for the peak, smallest first; the model's own matmuls are mostly thin ones."""


def matmul_peak(dtype: torch.dtype, repeats: int) -> tuple[float, str]:
    """(best FLOP/s, shape) over SHAPES in `dtype`, stopping once one product takes over 0.3 s.

    The best over several shapes, not one large square: a dtype's kernels can be fast on some shapes
    and slow on others (bfloat16 on this AVX2-only CPU), and the stop keeps slow dtypes short.
    """
    best = (0.0, "")
    for m, k, n in SHAPES:
        log.info("matmul %s %dx%dx%d", dtype, m, k, n)
        # x [m, k] times a weight stored [n, k], as nn.Linear does (some bf16 kernels are much faster so).
        x, w = torch.randn(m, k, dtype=dtype), torch.randn(n, k, dtype=dtype)
        seconds = best_seconds(lambda: torch.nn.functional.linear(x, w), repeats)  # noqa: B023 (x, w are current)
        best = max(best, (2 * m * k * n / seconds, f"{m}x{k}x{n}"))
        if seconds > 0.3:
            break
    return best


def training_rate(preset: str, dtype: str, args: argparse.Namespace) -> tuple[float, float]:
    """(samples/s, FLOPs per sample) of full training steps."""
    log.info("training steps: %s %s", preset, dtype)
    torch.manual_seed(0)
    model = build_model(derive(get_preset(preset), compute_dtype=dtype), "cpu")
    batch = synthetic_batch(
        model.config, batch_size=args.batch_size, prompt_len=args.prompt_len, answer_len=args.answer_len
    )
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step() -> None:
        loss, _ = model.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    seconds = best_seconds(step, args.repeats)
    num_answer = int(batch.target_mask[:, 1:].sum()) / batch.batch_size
    flops = model.flops_per_sample(batch.tokens.shape[1], num_answer_tokens=round(num_answer))
    return batch.batch_size / seconds, flops


def sampling_latency(preset: str, args: argparse.Namespace) -> tuple[float, float]:
    """(seconds with the prefix cache, seconds without) for one 10-step action chunk, batch 1."""
    log.info("sampling: %s", preset)
    torch.manual_seed(0)
    model = build_model(preset, "cpu")
    batch = synthetic_batch(model.config, batch_size=1, prompt_len=args.prompt_len, answer_len=args.answer_len)
    noise = torch.randn(1, model.config.action_horizon, model.config.action_dim)
    cached = best_seconds(lambda: model.sample_actions(batch, noise=noise), args.repeats)
    uncached = best_seconds(lambda: model.sample_actions(batch, noise=noise, use_cache=False), args.repeats)
    return cached, uncached


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--prompt-len", type=int, default=48, help="prompt tokens per sample (before padding)")
    parser.add_argument("--answer-len", type=int, default=24, help="answer tokens per sample, EOS included")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default, every core)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.threads:
        torch.set_num_threads(args.threads)

    # The peak is measured before and after the model timings and the better one kept: on a shared
    # machine either can fall in a busy moment.
    before = {d: matmul_peak(getattr(torch, d), args.repeats) for d in DTYPES}
    training = {(p, d): training_rate(p, d, args) for p in PRESETS for d in DTYPES}
    sampling = {p: sampling_latency(p, args) for p in PRESETS}
    after = {d: matmul_peak(getattr(torch, d), args.repeats) for d in DTYPES}
    measured = {d: max(before[d], after[d]) for d in DTYPES}
    peak = {d: flops for d, (flops, _) in measured.items()}

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU {torch.backends.cpu.get_cpu_capability()}; "
        f"batch {args.batch_size}, text {1 + args.prompt_len + args.answer_len} tokens"
    )
    sizes = ", ".join(f"{d} {flops / 1e9:.2f} GFLOP/s ({shape})" for d, (flops, shape) in measured.items())
    print(f"matmul peak: {sizes}; bfloat16 / float32 = {peak['bfloat16'] / peak['float32']:.2f}x\n")
    print(
        f"{'preset':<8}{'dtype':<10}{'params':>10}{'samples/s':>11}{'GFLOP/sample':>14}"
        f"{'GFLOP/s':>10}{'of peak':>9}{'vs fp32':>9}"
    )
    for (preset, dtype), (rate, flops) in training.items():
        params = build_model(preset).num_parameters()
        achieved, fp32_rate = rate * flops, training[(preset, "float32")][0]
        print(
            f"{preset:<8}{dtype:<10}{params / 1e6:>9.2f}M{rate:>11.1f}{flops / 1e9:>14.3f}"
            f"{achieved / 1e9:>10.2f}{achieved / peak[dtype]:>9.1%}{rate / fp32_rate:>8.2f}x"
        )
    print(f"\n{'preset':<8}{'sample_actions, 10 steps, batch 1':<36}{'cached ms':>10}{'uncached ms':>13}{'speedup':>9}")
    for preset, (cached, uncached) in sampling.items():
        print(f"{preset:<8}{'float32':<36}{cached * 1e3:>10.1f}{uncached * 1e3:>13.1f}{uncached / cached:>8.2f}x")


if __name__ == "__main__":
    main()
