"""DVC stage `fetch`: mirror the sources in params.yaml `fetch:` into the data directory.

    python -m pipelines.fetch [--params params.yaml] [--set KEY=VALUE ...]

Reads only the `fetch` section. Writes the manifest (outputs/fetch/manifest.json by default) even
when there is nothing to fetch, which is the embedded default.
"""

from __future__ import annotations

import logging
import sys

from lap.config import Params
from lap.data.fetch import run_fetch, summarize
from pipelines._stage import stage_main

logger = logging.getLogger("pipelines.fetch")


def run(params: Params) -> dict:
    """The stage body, shared by DVC, `ray job submit` and `lap fetch`: the `fetch` section's sources mirrored."""
    manifest = run_fetch(params.fetch)
    logger.info("%s", summarize(manifest, params.fetch.manifest))
    return manifest


# A FetchError is a ValueError: it exits 2 with the source, file and reason.
main = stage_main("fetch", __doc__, run, logger, executors=None)

if __name__ == "__main__":
    sys.exit(main())
