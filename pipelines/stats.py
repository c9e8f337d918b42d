"""DVC stage `stats`: per-dataset and global normalization statistics of states and action chunks.

    python -m pipelines.stats [--params params.yaml] [--set KEY=VALUE ...] [--executor ray|local] [--num-cpus N]

Reads the `data` and `stats` sections. Writes stats.out_dir (lap/data/shards/stats.py): one JSON per source,
global.json, held_out/<embodiment>.json, episodes.parquet and manifest.json. Runs one Ray task per
block: a local Ray instance, or the cluster at $RAY_ADDRESS (`ray job submit -- python -m pipelines.stats`).
"""

from __future__ import annotations

import logging
import sys
from typing import Any

from lap.config import Params
from lap.data.shards.stats import run_stats, summary_lines
from pipelines._stage import stage_main

logger = logging.getLogger("pipelines.stats")


def run(params: Params) -> dict[str, Any]:
    """The stage body, shared by DVC, `ray job submit` and `lap stats`: the `data` section's statistics under
    `stats`, over the chunks of language_action.convention."""
    manifest = run_stats(params.data, params.stats, convention=params.language_action.convention)
    for line in summary_lines(manifest):
        logger.info("stats: %s", line)
    return manifest


main = stage_main("stats", __doc__, run, logger, num_cpus=True)

if __name__ == "__main__":
    sys.exit(main())
