"""Training throughput of the CPU presets with 1 and 2 workers, measured in one run on this machine.

For each preset and worker count the real training loop (lap.train.loop.train, the function Ray
Train workers run) trains on real shards: one process per rank over gloo (DDP), one thread each, the
micro-batch fixed per worker (weak scaling: the global batch grows with the workers). The figures are
those of the loop's own metrics over the second half of the run (the first half warms up):

- samples/s and tokens/s over all workers;
- achieved FLOP/s (LapModel.flops_per_sample x samples/s) as a fraction of the measured peak: the best
  float32 matmul rate of one thread, measured here, times the number of workers (for the bfloat16
  autocast row: the faster of the float32 and bfloat16 rates, since autocast mixes both);
- data-loader wait fraction: the share of wall time the loop waited for its next batch;
- scaling efficiency = samples/s with 2 workers / (2 x samples/s with 1 worker);
- workers vs threads: one worker with 2 threads against 2 one-thread workers at the same global batch
  (docs/experiments.md "Throughput"; the embedded default trains two 1-thread ranks).

The shards are generated here (sim-like LeRobot datasets -> stats -> shards) unless --shards names
a shards directory. `lap train` runs the same loop under Ray; Ray adds start-up time, not step time.

    .venv/bin/python benchmarks/train.py [--presets tiny small] [--steps 8] [--micro-batch 8] [--shards DIR]
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing as mp

from lap.config import (
    DataConfig,
    LanguageActionConfig,
    Params,
    ShardsConfig,
    SourceConfig,
    StatsConfig,
)
from lap.train import driver, launcher
from lap.train.checkpoint import TrainerState
from lap.train.session import complete_checkpoints

log = logging.getLogger("benchmarks.train")


def build_shards(root: Path) -> Path:
    """Sim-like datasets of three arms (one held out) -> statistics -> shards, in `root`."""
    from lap.data.shards.build import build_shards as build
    from lap.data.shards.stats import run_stats
    from lap.data.writers.synthetic import write_sim_like_dataset

    for i, (arm, held) in enumerate((("panda", False), ("sawyer", False), ("ur5e", True))):
        write_sim_like_dataset(root / "src" / f"{arm}__lift", embodiment=arm, num_episodes=8, held_out=held, seed=i)
    data = DataConfig(mixtures={"bench": (SourceConfig(name="sim", path=str(root / "src"), entry="sim"),)},
                      mixture="bench", val_fraction=0.1, val_episodes=0)  # fmt: skip
    run_stats(data, StatsConfig(out_dir=str(root / "stats"), executor="local", progress=False))
    cfg = ShardsConfig(out_dir=str(root / "shards"), stats_dir=str(root / "stats"), executor="local", progress=False,
                       rows_per_shard=512, rows_per_group=32, fast_fit_rows=2000, text_fit_rows=2000)  # fmt: skip
    build(data, cfg, LanguageActionConfig(), text_tokenizer_trainer=_tokenizer_trainer)
    return root / "shards"


def _tokenizer_trainer(texts: Any, vocab_size: int, num_reserved: int) -> Any:
    from lap.model.tokenizer import train_tokenizer

    return train_tokenizer(texts, vocab_size, num_reserved=num_reserved)


def matmul_peak(dtype: torch.dtype, sizes: tuple[int, ...] = (256, 512, 1024), repeats: int = 3) -> float:
    """Best FLOP/s of one thread over square matmuls of these sizes (kernels differ in their best size)."""
    torch.set_num_threads(1)
    best = 0.0
    for size in sizes:
        a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
        a @ b
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            best = max(best, 2 * size**3 / (time.perf_counter() - start))
    return best


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world_size: int, port: int, job_config: dict[str, Any]) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))  # fmt: skip
    logging.basicConfig(level=logging.WARNING)
    from lap.train.job import TrainJob

    launcher.fit_local(TrainJob.model_validate(job_config))
    if world_size > 1:
        torch.distributed.destroy_process_group()


def measure(
    shards: Path, root: Path, preset: str, workers: int, dtype: str, args: argparse.Namespace, threads: int = 1
) -> dict:
    """The loop's metrics over the second half of a 2 x --steps run; with threads > 1 (one worker) the worker's
    micro-batch is as many workers' (the same global batch as that many one-thread workers)."""
    micro = args.micro_batch * threads
    train = {"executor": "local", "shards_dir": str(shards), "num_steps": 2 * args.steps, "log_every": args.steps,
             "val_every": None, "checkpoint_every": 10_000, "micro_batch_size": micro,
             "global_batch_size": micro * workers, "num_threads": threads, "log_checkpoint": False,
             "optim": {"warmup_steps": 2}, "ray": {"storage_path": str(root / "runs"), "num_to_keep": 1}}  # fmt: skip
    raw = {"tracking": {"enabled": False}, "pretrain": train, "model": {"preset": preset, "compute_dtype": dtype}}
    params = Params.model_validate(raw)
    job = driver.pretrain_job(params, "lap", base_dir=root, run_key=f"bench-{preset}-{workers}x{threads}-{dtype}")
    mp.start_processes(_worker, args=(workers, _free_port(), job.to_config()), nprocs=workers, start_method="spawn")
    return TrainerState.read(complete_checkpoints(job.run_dir)[-1]).metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--steps", type=int, default=8, help="measured steps (after as many warm-up steps)")
    parser.add_argument("--micro-batch", type=int, default=8, help="samples per worker and step")
    parser.add_argument("--shards", type=Path, default=None, help="a shards directory (default: generate one)")
    parser.add_argument("--no-bf16", action="store_true", help="skip the bfloat16 autocast rows")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    with tempfile.TemporaryDirectory(prefix="lap-bench-train-") as tmp:
        root = Path(tmp)
        shards = args.shards or build_shards(root / "data")
        peaks = {"float32": matmul_peak(torch.float32), "bfloat16": matmul_peak(torch.bfloat16)}
        rows = []
        cases = [(p, w, 1, "float32") for p in args.presets for w in (1, 2)]
        cases += [(p, 1, 2, "float32") for p in args.presets]
        cases += [] if args.no_bf16 else [(args.presets[0], 1, 1, "bfloat16")]
        for preset, workers, threads, dtype in cases:
            log.info("measuring %s with %d worker(s) x %d thread(s), %s", preset, workers, threads, dtype)
            m = measure(shards, root, preset, workers, dtype, args, threads)
            # Autocast keeps norms, softmax and losses in float32: its denominator is the faster kernel.
            peak = peaks["float32"] if dtype == "float32" else max(peaks.values())
            rows.append((preset, workers, threads, dtype, m, m["perf/flops_per_s"] / (peak * workers * threads)))
    print(f"\nmeasured peak (1 thread): float32 {peaks['float32'] / 1e9:.1f} GFLOP/s, "
          f"bfloat16 {peaks['bfloat16'] / 1e9:.1f} GFLOP/s; micro-batch {args.micro_batch} per worker, "
          f"{args.steps} measured steps\n")  # fmt: skip
    print(f"{'preset':<8}{'workers':>8}{'threads':>8}{'dtype':>10}{'samples/s':>11}{'tokens/s':>10}{'GFLOP/s':>9}"
          f"{'of peak':>9}{'data wait':>11}")  # fmt: skip
    for preset, workers, threads, dtype, m, fraction in rows:
        print(f"{preset:<8}{workers:>8}{threads:>8}{dtype:>10}{m['perf/samples_per_s']:>11.1f}"
              f"{m['perf/tokens_per_s']:>10.0f}{m['perf/flops_per_s'] / 1e9:>9.2f}{fraction:>9.1%}"
              f"{m['perf/data_wait_fraction']:>11.1%}")  # fmt: skip
    print()
    for preset in args.presets:
        rate = {(w, t): m["perf/samples_per_s"] for p, w, t, d, m, _ in rows if p == preset and d == "float32"}
        print(
            f"{preset}: scaling efficiency 1 -> 2 workers = {rate[2, 1] / (2 * rate[1, 1]):.1%}; "
            f"1 worker x 2 threads / 2 workers x 1 thread = {rate[1, 2] / rate[2, 1]:.2f}x"
        )
    bf16 = [r for r in rows if r[3] == "bfloat16"]
    if bf16:
        base = next(m for p, w, t, d, m, _ in rows if (p, w, t, d) == (bf16[0][0], 1, 1, "float32"))
        print(f"{bf16[0][0]}: bfloat16 autocast / float32 samples/s = "
              f"{bf16[0][4]['perf/samples_per_s'] / base['perf/samples_per_s']:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
