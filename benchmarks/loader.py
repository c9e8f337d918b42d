"""Loader throughput at 224x224 with two images per sample, against N processes' raw JPEG decode rate.

Records a few short scripted episodes with the simulator at 224 px (robosuite through the sim stage's own
recorder, pipelines.sim.record_job: one LeRobot dataset per arm, lift, the arms in parallel processes;
cached under the run's temp dir, or in --sources to reuse across runs), builds 224 px shards from them, then
measures, repetition by repetition, alternating the two (the order flips every repetition) so that a shared
machine's load falls on both alike:

- raw decode: N processes decoding the shards' own JPEGs at once (PIL, lap.data.rows.decode_jpeg),
  their images/s summed: the most N cores can decode;
- the loader (decode + tokenize + collate, lap.data.loader.ShardLoader) with N DataLoader workers
  (0 = in the training process, compared with one decoding process), in steady state (the first
  batches, which include the workers' start, are not timed), with and without the training
  augmentation on the CPU (on a GPU it runs on the device), feeding a consumer that reads every pixel as
  the model's input path does (lap.model.vla `_prefix`: uint8 [B*V, 3, H, W] -> float32 / 127.5 - 1, in
  [-1, 1]) and reduces it to one sum, so that no pixel is skipped.

The ratio is the loader's images/s over N processes' raw decode measured next to it in the same repetition:
the share of the decode budget left after reading, tokenizing, collating and the consumer's conversion
(target >= 0.6, so that a GPU is never starved). Printed: the median over repetitions and its range (min-max).

    .venv/bin/python benchmarks/loader.py [--workers 0 1 2] [--episodes 3] [--batch-size 32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # the recorder's workers import robosuite, which reads them
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pyarrow.parquet as pq  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lap.config import DataConfig, LanguageActionConfig, LoaderConfig, ShardsConfig, SourceConfig, StatsConfig  # noqa: E402
from lap.data.collate import Collator  # noqa: E402
from lap.data.loader import ShardLoader  # noqa: E402
from lap.data.rows import decode_jpeg  # noqa: E402
from lap.data.shards.build import build_shards, load_manifest  # noqa: E402
from lap.data.shards.stats import run_stats  # noqa: E402
from lap.methods.registry import make_target_format  # noqa: E402
from lap.model.config import tiny  # noqa: E402
from lap.model.tokenizer import load_tokenizer, train_tokenizer  # noqa: E402
from pipelines.sim import BlockJob, record_job  # noqa: E402

TARGET = 0.6
IMAGE_SIZE = 224
ARMS = ("panda", "sawyer")
TASK = "lift"
MAX_TOKEN_LEN = tiny().max_token_len
"""The default preset's (tiny, 128): the simulator's prompts with state tokens run past 96."""


def record(sources: Path, episodes: int) -> tuple[float, int]:
    """Scripted lift episodes of each arm at 224 px into sources/<arm>__lift (kept if already there with
    `episodes` episodes); returns (wall seconds spent recording, steps recorded)."""
    jobs = [
        BlockJob(
            embodiment=arm,
            task=TASK,
            held_out=False,
            num_episodes=episodes,
            root=str(sources / f"{arm}__{TASK}"),
            image_size=IMAGE_SIZE,
            fps=10,
            seed=0,
            max_failure_rate=0.5,
        )
        for arm in ARMS
    ]
    todo = [j for j in jobs if not _recorded(Path(j.root), episodes)]
    if not todo:
        return 0.0, 0
    began = time.perf_counter()
    workers = min(len(todo), os.cpu_count() or 1)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        rows = list(pool.map(record_job, todo))
    return time.perf_counter() - began, sum(r["steps"] for r in rows)


def _recorded(root: Path, episodes: int) -> bool:
    """A complete dataset of `episodes` episodes at 224 px (record_block renames it into place when done)."""
    if not (root / "meta" / "lap.json").is_file():
        return False
    side = json.loads((root / "meta" / "lap.json").read_text())
    info = json.loads((root / "meta" / "info.json").read_text())
    shape = info["features"]["observation.images.primary"]["shape"]
    return len(side["episode_seeds"]) == episodes and int(shape[0]) == IMAGE_SIZE


def build(base: Path, sources: Path) -> Path:
    data = DataConfig(
        mixtures={"b": (SourceConfig(name="sim", path=str(sources), entry="sim"),)},
        mixture="b",
        val_fraction=0.0,
        val_episodes=0,
    )
    run_stats(data, StatsConfig(out_dir=str(base / "stats"), executor="local", progress=False))
    cfg = ShardsConfig(
        out_dir=str(base / "shards"),
        stats_dir=str(base / "stats"),
        executor="local",
        progress=False,
        image_size=IMAGE_SIZE,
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


def consume(images: torch.Tensor) -> torch.Tensor:
    """What the model does with a batch's pixels before the vision tower (lap.model.vla `_prefix`), then a
    sum over every element: uint8 [B, V, H, W, 3] -> float32 [3, H, W] in [-1, 1] per view -> one float64.

    The same arithmetic as the model's, one view at a time: the whole batch at once makes 38 MB float32
    temporaries whose allocation and first touch cost ~30x the arithmetic on this CPU (120 against 4 ms per
    batch of 32, measured here), a cost the model pays on its device, not in the loader's process."""
    b, v, h, w, c = images.shape
    total = torch.zeros((), dtype=torch.float64)
    for view in images.reshape(b * v, h, w, c):
        total += (view.permute(2, 0, 1).float() / 127.5 - 1.0).sum()
    return total


def consumer_rate(batch_size: int, repeats: int = 20) -> float:
    """Samples/s of `consume` alone on one core, on a batch of random 224 px pixels (its cost, for reference)."""
    images = torch.randint(0, 256, (batch_size, 2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=torch.uint8)
    consume(images)
    began = time.perf_counter()
    for _ in range(repeats):
        consume(images)
    return batch_size * repeats / (time.perf_counter() - began)


def loader_rate(shards: Path, workers: int, batch_size: int, augment: bool, epochs: int) -> tuple[float, float]:
    """(samples/s in steady state, the mean of every pixel the consumer read, in [-1, 1]): batches after the
    first 2 x max(workers, 1) are timed; every batch is read whole by `consume`."""
    tokenizer = load_tokenizer(shards / "tokenizers" / "text")
    cfg = LoaderConfig(batch_size=batch_size, num_workers=workers)
    collator = Collator(
        tokenizer,
        make_target_format("lap", shards_dir=shards),
        max_token_len=MAX_TOKEN_LEN,
        pad_multiple=cfg.pad_multiple,
    )
    skip, samples, began, i = 2 * max(workers, 1), 0, None, -1
    total, elements = torch.zeros((), dtype=torch.float64), 0
    for i, batch in enumerate(ShardLoader(shards, collator, cfg, epochs=epochs, augment=augment)):
        total += consume(batch.images)
        elements += batch.images.numel()
        if i == skip:
            began = time.perf_counter()
        elif i > skip:
            samples += batch.batch_size
    if began is None or samples == 0:
        raise ValueError(f"loader_rate: {i + 1} batches are too few to time after {skip}; raise --epochs")
    return samples / (time.perf_counter() - began), float(total) / elements


def _span(values: list[float], fmt: str = ".0f") -> str:
    return f"{statistics.median(values):{fmt}} ({min(values):{fmt}}-{max(values):{fmt}})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="DataLoader workers to measure")
    parser.add_argument("--episodes", type=int, default=3, help="recorded episodes per arm (two arms, lift)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument(
        "--epochs", type=int, default=None,
        help="passes over the shards per loader measurement (default: enough for ~--seconds at 2,500 samples/s)",
    )  # fmt: skip
    parser.add_argument("--repeats", type=int, default=5, help="alternating repetitions; median and range reported")
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each raw-decode burst")
    parser.add_argument("--shards", type=Path, default=None, help="an existing 224 px shards directory")
    parser.add_argument(
        "--sources", type=Path, default=None,
        help="keep the recorded datasets here and reuse them on the next run (default: the run's temp dir)",
    )  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    base = Path(tempfile.mkdtemp(prefix="lap-bench-loader-"))
    recorded = (0.0, 0)
    try:
        if args.shards is None:
            sources = args.sources or base / "src"
            recorded = record(sources, args.episodes)
            shards = build(base, sources)
        else:
            shards = args.shards
        images = shard_images(shards)
        rows_n = len(images) // 2
        # enough passes for about --seconds of steady state at 2,500 samples/s (250 with the CPU augmentation)
        epochs = {
            augment: args.epochs or max(2, math.ceil((rate * args.seconds + 4 * args.batch_size) / max(rows_n, 1)))
            for augment, rate in ((False, 2500), (True, 250))
        }
        raw: dict[int, list[float]] = {}
        rows: dict[tuple[int, bool], list[float]] = {}
        ratios: dict[tuple[int, bool], list[float]] = {}
        means: list[float] = []
        for r in range(args.repeats):
            for w in args.workers:
                n = max(w, 1)
                steps = ["raw", False, True] if w == max(args.workers) else ["raw", False]  # False, True: augment
                for step in steps if r % 2 == 0 else steps[::-1]:  # the order flips every repetition
                    if step == "raw":
                        raw.setdefault(n, []).append(raw_decode_rate(images, n, args.seconds))
                    else:
                        rate, mean = loader_rate(shards, w, args.batch_size, step, epochs[step])
                        rows.setdefault((w, step), []).append(rate)
                        means.append(mean)
                for augment in steps[1:]:
                    ratios.setdefault((w, augment), []).append(2 * rows[(w, augment)][-1] / raw[n][-1])
    finally:
        shutil.rmtree(base, ignore_errors=True)
    consumer = consumer_rate(args.batch_size)
    load_after = os.getloadavg()[0]
    size = sum(map(len, images)) / len(images)
    cores = os.cpu_count() or 1
    if args.shards is None:
        what = f"recorded {recorded[1]} steps in {recorded[0]:.0f} s" if recorded[1] else f"reused {args.sources}"
        print(f"sources: {'+'.join(ARMS)} {TASK}, {args.episodes} episodes each at {IMAGE_SIZE} px, {what}")
    source = "simulator frames" if args.shards is None else f"the shards in {args.shards}"
    print(
        f"loader at {IMAGE_SIZE}x{IMAGE_SIZE} ({source}), two images per sample, {rows_n} rows, batch "
        f"{args.batch_size}, {epochs[False]} epochs per measurement ({epochs[True]} augmented), mean JPEG "
        f"{size / 1024:.1f} KiB, {cores} CPUs, "
        f"{args.repeats} repetitions, load average {load_before:.1f} before / {load_after:.1f} after"
        + (" (a loaded machine: compare ratios, not rates)" if max(load_before, load_after) > 0.5 * cores else "")
    )
    print(
        f"consumer: every pixel of every batch to float32 in [-1, 1] and summed ({len(means)} loader runs, mean "
        f"pixel {min(means):+.4f} to {max(means):+.4f}); alone on one core it takes {consumer:.0f} samples/s, "
        "counted in the loader's rows"
    )
    print("median (min-max) over repetitions")
    print(f"{'':44} {'samples/s':>16} {'images/s':>16} {'raw decode images/s':>20} {'ratio':>16}")
    for n, rates in sorted(raw.items()):
        print(f"{f'raw JPEG decode, {n} process(es)':44} {'':>16} {_span(rates):>16} {_span(rates):>20} {'1':>16}")
    for (w, augment), rates in sorted(rows.items()):
        name = f"loader, {w} worker(s)" + (" + augmentation on the CPU" if augment else "")
        print(
            f"{name:44} {_span(rates):>16} {_span([2 * x for x in rates]):>16} {_span(raw[max(w, 1)]):>20} "
            f"{_span(ratios[(w, augment)], '.2f'):>16}"
        )
    for w in args.workers:
        got = ratios[(w, False)]
        med, above = statistics.median(got), sum(x >= TARGET for x in got)
        verdict = "met" if med >= TARGET else "NOT met"
        print(
            f"{w} worker(s): median {med:.2f}x of {max(w, 1)} process(es)' raw decode, range {min(got):.2f}-"
            f"{max(got):.2f} over {len(got)} repetitions, {above} of them >= {TARGET} (target >= {TARGET} by the "
            f"median: {verdict})"
        )
    if max(load_before, load_after) > 0.5 * cores:
        print(
            f"caveat: load average {max(load_before, load_after):.1f} on {cores} CPUs: other work shared the cores, "
            "and the raw-decode bursts take whatever it leaves, so the ratio moves with the machine's load"
        )
    print(f"benchmark: {time.perf_counter() - started:.0f} s in all")


if __name__ == "__main__":
    main()
