"""Loader throughput at 224x224 with two images per sample, against N processes' raw JPEG decode rate.

Builds a small set of shards at 224x224 from simulator-like sources, then measures in the same run,
alternating the two so that a shared machine's load falls on both alike:

- raw decode: N processes decoding the shards' own JPEGs at once (PIL, lap.data.rows.decode_jpeg),
  their images/s summed: the most N cores can decode;
- the loader (decode + tokenize + collate, lap.data.loader.ShardLoader) with N DataLoader workers
  (0 = in the training process, compared with one decoding process), in steady state (the first
  batches, which include the workers' start, are not timed), with and without the training
  augmentation on the CPU (on a GPU it runs on the device).

The ratio column is the loader's images/s over N processes' raw decode: the share of the decode
budget left after reading, tokenizing and collating (target >= 0.6, so that a GPU is never starved).

    .venv/bin/python benchmarks/loader.py [--workers 0 1 2] [--episodes 6] [--batch-size 32] [--repeats 3]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lap.config import DataConfig, LanguageActionConfig, LoaderConfig, ShardsConfig, SourceConfig, StatsConfig  # noqa: E402
from lap.data.collate import Collator, target_format_for  # noqa: E402
from lap.data.loader import ShardLoader  # noqa: E402
from lap.data.rows import decode_jpeg  # noqa: E402
from lap.data.shards.build import build_shards, load_manifest  # noqa: E402
from lap.data.shards.stats import run_stats  # noqa: E402
from lap.data.writers.synthetic import write_sim_like_dataset  # noqa: E402
from lap.model.tokenizer import load_tokenizer, train_tokenizer  # noqa: E402

TARGET = 0.6


def build(base: Path, episodes: int) -> Path:
    for i, arm in enumerate(("panda", "sawyer")):
        write_sim_like_dataset(
            base / "src" / f"{arm}__lift", embodiment=arm, num_episodes=episodes, image_size=(96, 96), seed=i
        )
    data = DataConfig(
        mixtures={"b": (SourceConfig(name="sim", path=str(base / "src"), entry="sim"),)}, mixture="b", val_fraction=0.0
    )
    run_stats(data, StatsConfig(out_dir=str(base / "stats"), executor="local", progress=False))
    cfg = ShardsConfig(
        out_dir=str(base / "shards"),
        stats_dir=str(base / "stats"),
        executor="local",
        progress=False,
        image_size=224,
        rows_per_shard=512,
        rows_per_group=128,
    )
    build_shards(
        data, cfg, LanguageActionConfig(), text_tokenizer_trainer=lambda t, v, r: train_tokenizer(t, v, num_reserved=r)
    )
    return base / "shards"


def shard_images(shards: Path) -> list[bytes]:
    images = []
    for record in load_manifest(shards)["splits"]["train"]["files"]:
        table = pq.read_table(shards / record["path"], columns=["image_primary", "image_wrist"])
        images += [b for col in table.columns for b in col.to_pylist() if b is not None]
    return images


def _decode_for(images: list[bytes], seconds: float, start: mp.Barrier, out: mp.Queue) -> None:
    torch.set_num_threads(1)
    start.wait()
    count, began = 0, time.perf_counter()
    while time.perf_counter() - began < seconds:
        for data in images:
            decode_jpeg(data)
        count += len(images)
    out.put(count / (time.perf_counter() - began))


def raw_decode_rate(images: list[bytes], processes: int, seconds: float) -> float:
    """images/s of `processes` processes decoding at the same time, summed."""
    ctx = mp.get_context("fork")
    start, out = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_decode_for, args=(images, seconds, start, out)) for _ in range(processes)]
    for p in procs:
        p.start()
    rates = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def loader_rate(shards: Path, workers: int, batch_size: int, augment: bool, epochs: int) -> float:
    """Samples/s in steady state: batches after the first 2 x max(workers, 1) are timed."""
    tokenizer = load_tokenizer(shards / "tokenizers" / "text")
    cfg = LoaderConfig(batch_size=batch_size, num_workers=workers)
    collator = Collator(tokenizer, target_format_for("lap", shards), max_token_len=96, pad_multiple=cfg.pad_multiple)
    skip, samples, began = 2 * max(workers, 1), 0, None
    for i, batch in enumerate(ShardLoader(shards, collator, cfg, epochs=epochs, augment=augment)):
        if i == skip:
            began = time.perf_counter()
        elif i > skip:
            samples += batch.batch_size
    return samples / (time.perf_counter() - began)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="DataLoader workers to measure")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per arm (two arms)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--epochs", type=int, default=4, help="passes over the shards per loader measurement")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds; the best of each is kept")
    parser.add_argument("--shards", type=Path, default=None, help="an existing 224 px shards directory")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]
    base = Path(tempfile.mkdtemp(prefix="lap-bench-loader-"))
    try:
        shards = args.shards or build(base, args.episodes)
        images = shard_images(shards)
        raw: dict[int, float] = {}
        rows: dict[tuple[int, bool], float] = {}
        for _ in range(args.repeats):
            for w in args.workers:
                seconds = 2.0
                raw[max(w, 1)] = max(raw.get(max(w, 1), 0.0), raw_decode_rate(images, max(w, 1), seconds))
                for augment in (False, True) if w == max(args.workers) else (False,):
                    rate = loader_rate(shards, w, args.batch_size, augment, args.epochs)
                    rows[(w, augment)] = max(rows.get((w, augment), 0.0), rate)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    load_after = os.getloadavg()[0]
    size = sum(map(len, images)) / len(images)
    cores = os.cpu_count() or 1
    print(
        f"loader at 224x224, two images per sample, batch {args.batch_size}, mean JPEG {size / 1024:.1f} KiB, "
        f"{cores} CPUs, load average {load_before:.1f} before / {load_after:.1f} after"
        + (" (a loaded machine: compare ratios, not rates)" if max(load_before, load_after) > 0.5 * cores else "")
    )
    print(f"{'':44} {'samples/s':>10} {'images/s':>10} {'raw decode images/s':>20} {'ratio':>7}")
    for n, rate in sorted(raw.items()):
        print(f"{f'raw JPEG decode, {n} process(es)':44} {'':>10} {rate:>10.0f} {rate:>20.0f} {1.0:>7.2f}")
    for (w, augment), rate in sorted(rows.items()):
        name = f"loader, {w} worker(s)" + (" + augmentation on the CPU" if augment else "")
        base_rate = raw[max(w, 1)]
        print(f"{name:44} {rate:>10.0f} {2 * rate:>10.0f} {base_rate:>20.0f} {2 * rate / base_rate:>7.2f}")
    for w in args.workers:
        ratio = 2 * rows[(w, False)] / raw[max(w, 1)]
        verdict = "met" if ratio >= TARGET else "NOT met"
        print(f"{w} worker(s): {ratio:.2f}x of {max(w, 1)} process(es)' raw decode (target >= {TARGET}: {verdict})")


if __name__ == "__main__":
    main()
