"""The one log line format of every lap process: the stages, the `lap` verbs and the Ray Train workers."""

from __future__ import annotations

import logging

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: int = logging.INFO, *, datefmt: str | None = None) -> None:
    """Records of `level` and above to stderr in FORMAT (logging.basicConfig: the first call of a process decides,
    later ones change nothing)."""
    logging.basicConfig(level=level, format=FORMAT, datefmt=datefmt)
