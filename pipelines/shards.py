"""DVC stage `shards`: shuffled language-action Parquet shards, tokenizers and a manifest.

    python -m pipelines.shards [--params params.yaml] [--set KEY=VALUE ...] [--executor ray|local] [--num-cpus N]

Reads the `data`, `shards` and `language_action` sections and the stats stage's output
(shards.stats_dir). Writes shards.out_dir (lap/data/shards/build.py). Work runs as Ray tasks (one per
block in pass 1, one per output shard in pass 2): a local Ray instance, or the cluster at
$RAY_ADDRESS. Killed midway, the same command resumes where it stopped.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

from lap.config import Params
from lap.data.shards.build import build_shards
from lap.data.shards.report import summary
from lap.data.shards.tokenizers import bpe_trainer
from pipelines._stage import stage_main

logger = logging.getLogger("pipelines.shards")


def run(params: Params) -> dict[str, Any]:
    """The stage body, shared by DVC, `ray job submit` and `lap shards build`: the `data` section's shards with
    the `shards` and `language_action` settings, their text tokenizer trained on the training rows."""
    cfg = params.shards
    manifest = build_shards(params.data, cfg, params.language_action, text_tokenizer_trainer=bpe_trainer(cfg))
    for line in summary(manifest):
        logger.info("shards: %s", line)
    return manifest


main = stage_main("shards", __doc__, run, logger, num_cpus=True)

if __name__ == "__main__":
    sys.exit(main())
