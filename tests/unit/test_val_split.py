"""The validation split in whole episodes: data.val_episodes per LeRobot dataset (one arm of the simulator),
besides the hash fraction, whatever the blocks the episodes are read in."""

from __future__ import annotations

import collections

from lap.config import DataConfig, SourceConfig
from lap.data.readers.sources import SkipCounter
from lap.data.shards.blocks import episode_split, list_blocks, read_block, skip_policy
from lap.data.writers.synthetic import write_sim_like_dataset


def _splits(root, **data) -> dict[str, dict[str, str]]:
    source = SourceConfig(name="sim", path=str(root / "*"), entry="sim", weight=1.0)
    cfg = DataConfig(mixtures={"t": (source,)}, mixture="t", **data)
    out: dict[str, dict[str, str]] = collections.defaultdict(dict)
    for block in list_blocks(source, cfg.block_episodes, cfg.entry_for(source)):
        for ep in read_block(block, skip_policy(cfg, source), SkipCounter(), with_images=False):
            out[ep.embodiment][ep.episode_id] = episode_split("sim", ep, cfg, block)
    return out


def test_every_dataset_gets_its_validation_episodes_whatever_the_blocks(tmp_path):
    for arm, seed in (("panda", 1), ("sawyer", 2)):
        write_sim_like_dataset(tmp_path / f"{arm}__lift", embodiment=arm, num_episodes=9, seed=seed)
    write_sim_like_dataset(tmp_path / "ur5e__lift", embodiment="ur5e", num_episodes=3, held_out=True, seed=3)
    splits = _splits(tmp_path, val_fraction=0.0, val_episodes=3, block_episodes=2)
    for arm in ("panda", "sawyer"):
        assert collections.Counter(splits[arm].values()) == {"val": 3, "train": 6}, splits[arm]
    assert set(splits["ur5e"].values()) == {"eval/ur5e"}  # held out before anything else
    # The same episodes, read in other blocks: the same split.
    assert _splits(tmp_path, val_fraction=0.0, val_episodes=3, block_episodes=9) == splits
    # The fraction still adds episodes below it; val_episodes 0 is the fraction alone (the old split).
    fraction = _splits(tmp_path, val_fraction=0.5, val_episodes=0, block_episodes=2)
    both = _splits(tmp_path, val_fraction=0.5, val_episodes=3, block_episodes=2)
    for arm in ("panda", "sawyer"):
        by_fraction = {e for e, s in fraction[arm].items() if s == "val"}
        by_count = {e for e, s in splits[arm].items() if s == "val"}
        assert {e for e, s in both[arm].items() if s == "val"} == by_fraction | by_count
        # The chosen episodes are the smallest hashes: the fraction's are among them, or include them.
        assert by_fraction <= by_count or by_count <= by_fraction
