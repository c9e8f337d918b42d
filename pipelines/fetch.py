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
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.fetch")


def run(params: Params) -> dict:
    """The stage body, shared by DVC, `ray job submit` and `lap fetch`: the `fetch` section's sources mirrored."""
    manifest = run_fetch(params.fetch)
    logger.info("%s", summarize(manifest, params.fetch.manifest))
    return manifest


@entry_point(logger)  # a FetchError is a ValueError: it exits 2 with the source, file and reason
def main(argv: list[str] | None = None) -> None:
    args = stage_parser("fetch", __doc__, executors=None).parse_args(argv)
    run(stage_params(args)[0])


if __name__ == "__main__":
    sys.exit(main())
