"""Fine-tuning shards: N demonstrations for training, the other episodes of the same pool for validation.

Two pools (docs/your-data.md):

- a held-out embodiment of the pre-training shards (`finetune.mixture` null): their `eval/<embodiment>`
  split, every step of the embodiment's episodes, normalized with the pre-training statistics;
- a fine-tuning mixture of your own data (`finetune.mixture: NAME`, one of `data.mixtures`): its stats
  and shards are built here, with the stages' own functions, under <finetune.data_dir>/<NAME>/, and
  normalized with that mixture's own statistics, as the reference fine-tunes LIBERO with LIBERO's;
  every episode is in the pool (val_fraction 0), optionally only those of `finetune.target_embodiment`.
  The text and FAST tokenizers are the pre-trained checkpoint's, whose vocabulary the model has learned.

The episodes of the pool are ordered by a hash of (seed, dataset, episode id); the first N become
the `train` split and the rest the `val` split. Rows keep their shard keys, and each split is written
in key order, which is a uniform shuffle. The result is a shards directory the loader reads like any
other (manifest format lap.shards/1), with the statistics and tokenizers copied in and the chosen
episodes recorded under `finetune`.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from lap.data.config import DataConfig, ShardsConfig, StatsConfig
from lap.data.shards.blocks import source_versions
from lap.data.shards.build import MANIFEST, build_shards, load_manifest
from lap.data.shards.stats import run_stats
from lap.files import absolute, atomic_write_json, sha256_file
from lap.hashing import config_fingerprint, stable_u64
from lap.language_action.config import LanguageActionConfig

log = logging.getLogger(__name__)

_BINARY = ("image_primary", "image_wrist", "image_primary_2")


class BuildSections(Protocol):
    """What a mixture's stats and shards are built with: the params file's sections of the stats and shards
    stages (lap.config.Params has them)."""

    data: DataConfig
    stats: StatsConfig
    shards: ShardsConfig
    language_action: LanguageActionConfig


def held_out_embodiments(manifest: dict[str, Any]) -> list[str]:
    """Embodiments with an eval/<embodiment> split that has rows."""
    return sorted(s.removeprefix("eval/") for s, e in manifest["splits"].items() if s.startswith("eval/") and e["rows"])


def choose_episodes(episodes: list[tuple[str, str]], num_episodes: int, seed: int) -> list[tuple[str, str]]:
    """The first num_episodes of (dataset, episode id) pairs in hash order: a seeded, order-free choice."""
    ranked = sorted(episodes, key=lambda e: stable_u64("finetune", seed, *e))
    return ranked[:num_episodes]


def make_finetune_shards(
    shards_dir: str | Path,
    embodiment: str | None,
    num_episodes: int,
    *,
    seed: int,
    out_dir: str | Path,
    rows_per_group: int,
    pool: tuple[str, ...] | None = None,
    tokenizers_from: str | Path | None = None,
    mixture: str | None = None,
) -> dict[str, Any]:
    """Write (or find already written) the fine-tuning shards; returns their manifest.

    The pool is the rows of `pool` (splits of shards_dir; default eval/<embodiment>), only those of
    `embodiment` when given. `tokenizers_from`: a checkpoint whose tokenizer (and FAST tokenizer) replace
    the shards' own. `mixture`: the fine-tuning mixture the shards were built from, recorded.
    """
    shards_dir, out_dir = Path(shards_dir), Path(out_dir)
    source = load_manifest(shards_dir)
    if pool is None:
        if embodiment is None:
            raise ValueError("make_finetune_shards: name the held-out embodiment (or a pool of splits)")
        pool = (f"eval/{embodiment}",)
    missing = [split for split in pool if split not in source["splits"]]
    if missing:
        raise ValueError(f"{shards_dir}: no split {missing}; held-out embodiments: {held_out_embodiments(source)}")
    wanted = {"source_sha256": sha256_file(shards_dir / MANIFEST), "embodiment": embodiment, "seed": seed,
              "num_episodes": num_episodes, "pool": list(pool),
              "tokenizers_from": str(tokenizers_from) if tokenizers_from else None, "mixture": mixture}  # fmt: skip
    if (out_dir / MANIFEST).is_file():
        done = load_manifest(out_dir)
        if {k: done.get("finetune", {}).get(k) for k in wanted} == wanted:
            return done
    table = pa.concat_tables(
        pq.read_table(shards_dir / f["path"]) for split in pool for f in source["splits"][split]["files"]
    )
    if embodiment is not None:
        present = sorted(set(table.column("embodiment").to_pylist()))
        table = table.filter(pc.equal(table.column("embodiment"), embodiment))
        if table.num_rows == 0:
            raise ValueError(
                f"{shards_dir} {'+'.join(pool)}: no episode of embodiment {embodiment!r}; it has {present}"
            )
    row_episodes = list(zip(table.column("dataset").to_pylist(), table.column("episode_id").to_pylist(), strict=True))
    episodes = sorted(set(row_episodes))
    if num_episodes >= len(episodes):
        where = f"{shards_dir} {'+'.join(pool)}" + (f" ({embodiment})" if embodiment else "")
        raise ValueError(
            f"{where}: {len(episodes)} episodes; fine-tuning on {num_episodes} leaves none to validate on: set "
            f"finetune.num_episodes to at most {len(episodes) - 1}, e.g. [{max(len(episodes) - 1, 1)}] in params.yaml "
            f"(or -S 'finetune.num_episodes=[{max(len(episodes) - 1, 1)}]'; the stage is then "
            f"finetune@<method>-{max(len(episodes) - 1, 1)})"
        )
    chosen = set(choose_episodes(episodes, num_episodes, seed))
    in_train = np.array([e in chosen for e in row_episodes], dtype=bool)
    tmp = out_dir.with_name(f".{out_dir.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    splits = {
        "train": _write_split(table.filter(pa.array(in_train)), tmp, "train", rows_per_group),
        "val": _write_split(table.filter(pa.array(~in_train)), tmp, "val", rows_per_group),
    }
    for name in ("stats", "tokenizers"):
        shutil.copytree(shards_dir / name, tmp / name)
    if tokenizers_from is not None:
        _copy_checkpoint_tokenizers(Path(tokenizers_from), tmp / "tokenizers")
    manifest = {
        "format": source["format"],
        "action_horizon": source["action_horizon"],
        "image_size": source["image_size"],
        "splits": splits,
        "stats": source["stats"],
        "params": source["params"],
        "finetune": {
            "source": str(shards_dir),
            **wanted,
            "train_episodes": sorted(f"{d}/{e}" for d, e in chosen),
            "val_episodes": sorted(f"{d}/{e}" for d, e in set(episodes) - chosen),
        },
    }
    atomic_write_json(tmp / MANIFEST, manifest)
    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp.rename(out_dir)
    log.info("fine-tuning shards %s: %s, %d train rows, %d val rows", out_dir, embodiment or "+".join(pool),
             splits["train"]["rows"], splits["val"]["rows"])  # fmt: skip
    return manifest


CHECKPOINT_TOKENIZERS = (("tokenizer", "text"), ("fast_tokenizer", "fast"))
"""A checkpoint's tokenizer directories (lap.train.checkpoint's TOKENIZER and FAST_TOKENIZER; the data layer does
not import training, a test holds the two equal) and the shards' tokenizers/ directories they become."""


def _copy_checkpoint_tokenizers(checkpoint: Path, tokenizers: Path) -> None:
    for name, target in CHECKPOINT_TOKENIZERS:
        if (checkpoint / name).is_dir():
            shutil.rmtree(tokenizers / target, ignore_errors=True)
            shutil.copytree(checkpoint / name, tokenizers / target)


# -- a fine-tuning mixture of your own data ------------------------------------------------------------


def _rebased(params: BuildSections, base: Path) -> dict[str, Any]:
    """The data section as JSON with relative source and model paths made absolute against `base`."""
    data = params.data.model_dump(mode="json")
    inline = [s["entry"] for sources in data["mixtures"].values() for s in sources if isinstance(s["entry"], dict)]
    for entry in [*data["entries"].values(), *inline]:
        if entry.get("kinematics"):
            entry["kinematics"]["model"] = absolute(entry["kinematics"]["model"], base)
    for sources in data["mixtures"].values():
        for s in sources:
            s["path"] = absolute(s["path"], base)
    return data


def build_mixture(params: BuildSections, mixture: str, out_dir: str | Path, *, base: Path) -> Path:
    """Stats and shards of a data mixture under out_dir/{stats,shards} (the stages' functions, every episode
    in the training pool, its own statistics); rebuilt only when the configuration or the sources change.
    Returns the shards directory."""
    if mixture not in params.data.mixtures:
        raise ValueError(f"finetune.mixture {mixture!r} is not one of data.mixtures: {sorted(params.data.mixtures)}")
    out_dir = Path(out_dir)
    data = DataConfig.model_validate(
        {**_rebased(params, base), "mixture": mixture, "val_fraction": 0.0, "val_episodes": 0}
    )
    stats = params.stats.model_copy(update={"out_dir": str(out_dir / "stats")})
    shards = params.shards.model_copy(
        update={"out_dir": str(out_dir / "shards"), "stats_dir": str(out_dir / "stats"), "work_dir": None}
    )
    versions = [source_versions(s, data.entry_for(s)) for s in data.sources]
    fingerprint = config_fingerprint(data, stats, shards, params.language_action, versions)
    stamp = out_dir / "build.json"
    if stamp.is_file() and (out_dir / "shards" / MANIFEST).is_file():
        if json.loads(stamp.read_text()).get("fingerprint") == fingerprint:
            log.info("fine-tuning mixture %s: stats and shards up to date in %s", mixture, out_dir)
            return out_dir / "shards"
    log.info("fine-tuning mixture %s: building its stats and shards in %s", mixture, out_dir)
    stamp.unlink(missing_ok=True)
    run_stats(data, stats)
    build_shards(data, shards, params.language_action, text_tokenizer_trainer=None)  # text: the checkpoint's
    atomic_write_json(stamp, {"fingerprint": fingerprint, "mixture": mixture})
    return out_dir / "shards"


def make_mixture_finetune_shards(
    params: BuildSections,
    mixture: str,
    embodiment: str | None,
    num_episodes: int,
    *,
    seed: int,
    checkpoint: str | Path,
    build_dir: str | Path,
    out_dir: str | Path,
    rows_per_group: int,
    base: Path,
) -> dict[str, Any]:
    """Fine-tuning shards from a mixture of your own data (module docstring): its stats and shards in
    build_dir, then N training episodes and the rest for validation in out_dir, with the checkpoint's
    tokenizers; `seed` orders the episodes (finetune.episode_seed)."""
    shards_dir = build_mixture(params, mixture, build_dir, base=base)
    splits = load_manifest(shards_dir)["splits"]
    return make_finetune_shards(
        shards_dir, embodiment, num_episodes, seed=seed, out_dir=out_dir,
        rows_per_group=rows_per_group, pool=tuple(s for s, e in splits.items() if e["rows"]),
        tokenizers_from=checkpoint, mixture=mixture,
    )  # fmt: skip


def _write_split(table: pa.Table, root: Path, split: str, rows_per_group: int) -> dict[str, Any]:
    table = table.sort_by("key")
    path = root / split / "shard-00000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    names = table.schema.names
    groups = []
    with pq.ParquetWriter(
        path, table.schema, compression={n: ("none" if n in _BINARY else "zstd") for n in names}
    ) as writer:
        for lo in range(0, table.num_rows, rows_per_group):
            group = table.slice(lo, rows_per_group)
            writer.write_table(group, row_group_size=rows_per_group)
            groups.append([group.num_rows, int(pc.sum(group.column("is_vqa")).as_py() or 0)])
    record = {
        "path": f"{split}/{path.name}",
        "rows": table.num_rows,
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
        "row_groups": groups,
    }
    vqa = int(pc.sum(table.column("is_vqa")).as_py() or 0)
    idle = int(pc.sum(pc.and_(table.column("idle"), pc.invert(table.column("is_vqa")))).as_py() or 0)
    return {"rows": table.num_rows, "vqa_rows": vqa, "idle_rows": idle, "files": [record]}
