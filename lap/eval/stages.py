"""Where a pipeline run's time went: each stage's wall time, read from the files it wrote.

Every stage records the seconds of its own work (`seconds`: from reading its inputs to writing its outputs; the
interpreter's start-up and imports, a few seconds per stage, are not in it). The data stages (sim, stats, shards)
write them beside their output (lap/files.py timings_path: data/sim_metrics.json, outputs/stats_metrics.json,
outputs/shards_metrics.json), so that a wall time does not change the hash of an unchanged output; the training
stages in their manifests. The evaluate stage collects them into analyses.json, so the report can show them
beside the results.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lap.config import Params
from lap.files import timings_path

logger = logging.getLogger(__name__)


def _seconds(path: Path) -> float | None:
    try:
        value = json.loads(path.read_text()).get("seconds")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return float(value) if isinstance(value, int | float) else None


def stage_seconds(params: Params) -> dict[str, float]:
    """Stage (or matrix entry, e.g. `pretrain@lap-tiny`) -> seconds, for the stages upstream of evaluate whose
    manifests exist; missing ones are left out."""
    found: dict[str, float | None] = {
        "sim": _seconds(timings_path(params.sim.out_dir)),
        "stats": _seconds(timings_path(params.stats.out_dir)),
        "shards": _seconds(timings_path(params.shards.out_dir)),
    }
    for stage, folder in (("pretrain", params.pretrain.out_dir), ("finetune", params.finetune.out_dir)):
        for manifest in sorted(Path(folder).glob("*.json")) if Path(folder).is_dir() else []:
            found[f"{stage}@{manifest.stem}"] = _seconds(manifest)
    return {k: round(v, 1) for k, v in found.items() if v is not None}


def total_seconds(times: dict[str, Any]) -> float:
    return round(sum(float(v) for v in times.values()), 1)
