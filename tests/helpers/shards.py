"""Generated sources and a built shards directory for the shards, loader and stage tests (never downloaded)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import yaml

from lap.config import DataConfig, LanguageActionConfig, ShardsConfig, SourceConfig, StatsConfig
from lap.data.shards.build import build_shards
from lap.data.shards.stats import run_stats
from lap.data.writers.synthetic import write_sim_like_dataset


@dataclasses.dataclass(frozen=True)
class Part:
    source: str
    embodiment: str
    episodes: int
    seed: int
    held_out: bool = False
    corrupt: tuple[int, ...] = ()


# Three training sources (one with two arms), plus a held-out arm inside source "b".
PARTS = (
    Part("a", "panda", 6, 1),
    Part("a", "sawyer", 4, 2),
    Part("b", "iiwa", 8, 3),
    Part("b", "ur5e", 3, 4, held_out=True),
    Part("c", "jaco", 5, 5, corrupt=(2,)),  # one invalid episode: skipped and counted
)
WEIGHTS = {"a": 1.0, "b": 2.0, "c": 0.5}


def write_sources(root: Path, scale: int = 1) -> dict[str, list[int]]:
    """The datasets under root/<source>/<embodiment>__lift; returns the episode lengths per dataset directory."""
    steps = {}
    for p in PARTS:
        path = root / p.source / f"{p.embodiment}__lift"
        steps[str(path)] = write_sim_like_dataset(
            path,
            embodiment=p.embodiment,
            num_episodes=p.episodes * scale,
            held_out=p.held_out,
            seed=p.seed,
            corrupt_episodes=p.corrupt,
        )
    return steps


def configs(root: Path, out: Path, **shards: object) -> tuple[DataConfig, StatsConfig, ShardsConfig]:
    sources = tuple(SourceConfig(name=n, path=str(root / n), entry="sim", weight=w) for n, w in WEIGHTS.items())
    data = DataConfig(
        mixtures={"test": sources},
        mixture="test",
        balance_weights=False,
        block_episodes=3,
        val_fraction=0.15,
        val_episodes=0,  # the hash split only (params.yaml's 5 per dataset would take most of these small ones)
        skip_invalid=True,  # source c has one invalid episode: counted as skipped, within max_skip_fraction
        max_skip_fraction=0.25,
    )
    stats = StatsConfig(out_dir=str(out / "stats"), executor="local", progress=False)
    settings = {
        "out_dir": str(out / "shards"),
        "stats_dir": str(out / "stats"),
        "executor": "local",
        "progress": False,
        "rows_per_shard": 256,
        "rows_per_group": 32,
        "rows_per_bucket": 128,
        "vqa_fraction": 0.2,
        "fast_fit_rows": 2000,
        "text_fit_rows": 2000,
        **shards,
    }
    return data, stats, ShardsConfig(**settings)


def train_text_tokenizer(texts, vocab_size: int, num_reserved: int):
    from lap.model.tokenizer import train_tokenizer

    return train_tokenizer(texts, vocab_size, num_reserved=num_reserved)


def build(root: Path, out: Path, **shards: object) -> dict:
    data, stats, cfg = configs(root, out, **shards)
    run_stats(data, stats)
    return build_shards(data, cfg, LanguageActionConfig(), text_tokenizer_trainer=train_text_tokenizer)


def cached_build(tmp_path_factory) -> tuple[Path, Path, dict[str, list[int]]]:
    """Sources and shards built once per test session: (sources root, output root, steps per directory)."""
    base = tmp_path_factory.getbasetemp() / "lap_shard_fixture"
    root, out = base / "sources", base / "out"
    done = base / "steps.json"
    if not done.is_file():
        steps = write_sources(root)
        build(root, out)
        done.write_text(json.dumps(steps))
    return root, out, json.loads(done.read_text())


def write_params(path: Path, root: Path, out: Path, **shards: object) -> Path:
    """A params.yaml for the stage subprocesses, with these sources and outputs."""
    data, stats, cfg = configs(root, out, **shards)
    doc = {
        "data": data.model_dump(mode="json"),
        "stats": stats.model_dump(mode="json"),
        "shards": cfg.model_dump(mode="json"),
    }
    path.write_text(yaml.safe_dump(doc))
    return path
