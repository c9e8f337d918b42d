"""The stats and shards stages: peak memory as the input grows 4x, and their cost per row on one core.

Generates simulator-like LeRobot sources (two cameras recorded at --frame-size, AV1 video) at 1x and
4x, runs the stats stage and then the shards stage (`python -m pipelines.stats|shards`, in-process
executor: one process, one core, whose peak RSS the OS reports exactly), and measures in the same run:

- memory: a naive global shuffle that loads the same training rows into memory, permutes them and
  writes them back, as the baseline. Target: the stage's peak RSS grows by less than 30% from 1x to 4x.
- per-row cost, on the 4x input: steps/s of the stats stage and rows/s of the shards stage (their own
  timers, so start-up is excluded), bytes per row of the shards, and the shard builder's
  decode + resize + encode bound: the same episodes read with their images decoded (the reader) plus
  one resize-with-pad and JPEG encode per row and camera, timed here on one core. Target: the stage
  runs at >= 0.7x of the bound's rows/s (its other work, the text, tables, shuffle and tokenizer fits,
  costs <= 43% on top of the image work). Figures on a loaded machine are ratios, not rates.

    .venv/bin/python benchmarks/shards.py [--episodes 8] [--image-size 224] [--frame-size 256] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lap.config import DataConfig, ShardsConfig, SourceConfig, StatsConfig  # noqa: E402
from lap.data.writers.synthetic import write_sim_like_dataset  # noqa: E402

ARMS = {"a": ("panda", "sawyer"), "b": ("iiwa",), "c": ("jaco",)}
TARGET_GROWTH = 0.30
TARGET_BOUND = 0.7

NAIVE = """
import sys, numpy as np, pyarrow as pa, pyarrow.parquet as pq
from lap.data.shard_files import load_manifest
shards = sys.argv[1]
files = [shards + "/" + r["path"] for r in load_manifest(shards)["splits"]["train"]["files"]]
table = pa.concat_tables([pq.read_table(f) for f in files])
table = table.take(pa.array(np.random.default_rng(0).permutation(table.num_rows)))
pq.write_table(table, sys.argv[2], row_group_size=256)
"""


def write_inputs(root: Path, episodes: int, frame_size: int) -> int:
    steps = 0
    for i, (source, arms) in enumerate(ARMS.items()):
        for j, arm in enumerate(arms):
            lengths = write_sim_like_dataset(
                root / source / f"{arm}__lift",
                embodiment=arm,
                num_episodes=episodes,
                steps=(45, 55),
                image_size=(frame_size, frame_size),
                seed=10 * i + j,
            )
            steps += sum(lengths)
    return steps


def write_params(path: Path, root: Path, out: Path, image_size: int) -> Path:
    sources = tuple(SourceConfig(name=n, path=str(root / n), entry="sim", weight=1.0) for n in ARMS)
    data = DataConfig(
        mixtures={"bench": sources}, mixture="bench", block_episodes=4, val_fraction=0.025, val_episodes=0
    )
    stats = StatsConfig(out_dir=str(out / "stats"), executor="local", progress=False)
    # Shards, buckets and tokenizer samples smaller than the 1x input, so that both sizes run in the regime
    # where these parameters (not the input) bound the memory.
    shards = ShardsConfig(
        out_dir=str(out / "shards"),
        stats_dir=str(out / "stats"),
        executor="local",
        progress=False,
        image_size=image_size,
        rows_per_shard=512,
        rows_per_group=128,
        rows_per_bucket=256,
        fast_fit_rows=1000,
        text_fit_rows=1000,
    )
    doc = {k: v.model_dump(mode="json") for k, v in (("data", data), ("stats", stats), ("shards", shards))}
    path.write_text(yaml.safe_dump(doc))
    return path


def measured(cmd: list[str]) -> tuple[float, float]:
    """(seconds, peak RSS in MB) of a child process, from wait4's rusage (exact, no sampling)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr.read().decode()[-3000:]}")
    return seconds, usage.ru_maxrss / 1024.0


def run_scale(base: Path, scale: int, args: argparse.Namespace) -> dict[str, float]:
    root, out = base / f"x{scale}" / "sources", base / f"x{scale}" / "out"
    steps = write_inputs(root, args.episodes * scale, args.frame_size)
    params = write_params(base / f"x{scale}" / "params.yaml", root, out, args.image_size)
    subprocess.run(
        [sys.executable, "-m", "pipelines.stats", "--params", str(params)], cwd=REPO, check=True, capture_output=True
    )
    stats_s = json.loads((out / "stats_metrics.json").read_text())["seconds"]  # beside the output
    seconds, rss = measured([sys.executable, "-m", "pipelines.shards", "--params", str(params)])
    shards = out / "shards"
    manifest = json.loads((shards / "manifest.json").read_text())
    rows = sum(s["rows"] for s in manifest["splits"].values())
    data_bytes = sum(p.stat().st_size for p in shards.rglob("*.parquet"))
    naive_s, naive_rss = measured([sys.executable, "-c", NAIVE, str(shards), str(out / "naive.parquet")])
    return {
        "steps": steps,
        "rows": rows,
        "data_mb": data_bytes / 2**20,
        "bytes_per_row": data_bytes / rows,
        "seconds": seconds,
        "stage_s": json.loads((out / "shards_metrics.json").read_text())["seconds"],  # beside the output
        "stats_s": stats_s,
        "rss": rss,
        "naive_rss": naive_rss,
        "naive_s": naive_s,
        "params": str(params),
    }


def image_bound(params_path: str, rows: int, image_size: int, quality: int) -> dict[str, float]:
    """Seconds of the builder's image work for these inputs on one core: every episode read with its images
    decoded (the reader), then one resize-with-pad + JPEG encode per row and camera (from the frames' mean)."""
    from lap.config import load_params
    from lap.data.readers.sources import SkipCounter
    from lap.data.rows import resize_and_encode
    from lap.data.shards.blocks import list_mixture_blocks, read_block, skip_policy

    data = load_params(params_path).data
    sources = {s.name: s for s in data.sources}
    decode_s = encode_s = 0.0
    frames = 0
    for block in list_mixture_blocks(data):
        policy = skip_policy(data, sources[block.source])
        began = time.perf_counter()
        episodes = list(read_block(block, policy, SkipCounter(), with_images=True))
        decode_s += time.perf_counter() - began
        began = time.perf_counter()
        for ep in episodes:
            for cams in (ep.image_primary, ep.image_wrist):
                for frame in cams if cams is not None else ():
                    resize_and_encode(frame, image_size, quality)
                    frames += 1
        encode_s += time.perf_counter() - began
    views = 2  # primary and wrist in every row of these sources
    bound_s = decode_s + encode_s / frames * views * rows
    return {"decode_s": decode_s, "encode_per_frame_s": encode_s / frames, "bound_s": bound_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per arm at 1x")
    parser.add_argument("--image-size", type=int, default=224, help="stored image size")
    parser.add_argument("--frame-size", type=int, default=256, help="recorded camera size (OXE: mostly 256)")
    parser.add_argument("--keep", type=Path, default=None, help="work here and keep the files")
    args = parser.parse_args()
    base = args.keep or Path(tempfile.mkdtemp(prefix="lap-bench-shards-"))
    try:
        results = {scale: run_scale(base, scale, args) for scale in (1, 4)}
        quality = yaml.safe_load(Path(results[4]["params"]).read_text())["shards"]["jpeg_quality"]
        bounds = [image_bound(results[4]["params"], results[4]["rows"], args.image_size, quality) for _ in range(2)]
        results[4]["bound"] = min(bounds, key=lambda b: b["bound_s"])  # the faster: the bound, on a busy machine
    finally:
        if args.keep is None:
            shutil.rmtree(base, ignore_errors=True)
    one, four = results[1], results[4]
    print(f"shards stage, {args.image_size}x{args.image_size} images, in-process executor, on {os.cpu_count()} CPUs")
    print(
        f"{'input':>6} {'steps':>7} {'rows':>7} {'shards MB':>10} {'stage s':>8} {'rows/s':>8} {'stage RSS MB':>13} "
        f"{'naive RSS MB':>13}"
    )
    for scale, r in results.items():
        print(
            f"{scale:>5}x {r['steps']:>7} {r['rows']:>7} {r['data_mb']:>10.1f} {r['seconds']:>8.1f} "
            f"{r['rows'] / r['seconds']:>8.0f} {r['rss']:>13.0f} {r['naive_rss']:>13.0f}"
        )
    growth, naive_growth = four["rss"] / one["rss"] - 1, four["naive_rss"] / one["naive_rss"] - 1
    print(
        f"peak RSS growth 1x -> 4x: stage {growth:+.1%} (target < {TARGET_GROWTH:.0%}: "
        f"{'met' if growth < TARGET_GROWTH else 'NOT met'}), naive in-memory shuffle {naive_growth:+.1%}"
    )
    bound = four["bound"]
    stage_rate, bound_rate = four["rows"] / four["stage_s"], four["rows"] / bound["bound_s"]
    ratio = stage_rate / bound_rate
    load = os.getloadavg()[0]
    print(
        f"\nper row, 4x input ({four['steps']} steps, {four['rows']} rows), one core"
        + (f"; load average {load:.1f} on {os.cpu_count()} CPUs: compare ratios" if load > 1 else "")
    )
    print(f"  stats stage            {four['steps'] / four['stats_s']:>8.0f} steps/s")
    print(
        f"  shards stage           {stage_rate:>8.0f} rows/s   {four['bytes_per_row'] / 1024:.1f} KiB per row on disk"
    )
    print(
        f"  image bound            {bound_rate:>8.0f} rows/s   (decode {bound['decode_s']:.2f} s + "
        f"{bound['encode_per_frame_s'] * 1e3:.2f} ms resize + encode per camera frame)"
    )
    verdict = "met" if ratio >= TARGET_BOUND else "NOT met"
    print(f"  shards stage / bound   {ratio:>8.2f}x   (target >= {TARGET_BOUND}: {verdict})")


if __name__ == "__main__":
    main()
