"""`RawEpisode`: the raw type every reader produces and standardization reads (lap/data/readers/standardize.py)."""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class RawEpisode:
    """One episode as a reader stores it, before standardization: episode-level fields and step fields stacked
    over T steps. RLDS reads it as stored; a LeRobot episode is turned into one (lap.data.readers.sources)."""

    metadata: dict[str, Any]  # e.g. "episode_metadata/file_path" -> str
    steps: dict[str, Any]  # e.g. "observation/state" -> float32 [T, 8]; images uint8 [T, H, W, C]; text [T] str
    source: str  # "<shard file>:<record index>"

    def __len__(self) -> int:
        return next((len(v) for v in self.steps.values()), 0)
