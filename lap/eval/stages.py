"""Where a pipeline run's time went: each stage's wall time, read from the manifest it wrote.

Every stage records the seconds of its own work in its manifest (`seconds`: from reading its inputs to
writing its outputs; the interpreter's start-up and imports, a few seconds per stage, are not in it), the
shards stage beside its output (outputs/shards_metrics.json), so that the wall time does not change the
hash of an unchanged shard set. The evaluate stage collects them into analyses.json, so the report can
show them beside the results.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lap.config import Params

logger = logging.getLogger(__name__)


def _seconds(path: Path) -> float | None:
    try:
        value = json.loads(path.read_text()).get("seconds")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return float(value) if isinstance(value, int | float) else None


def _beside(out_dir: str, suffix: str) -> Path:
    """outputs/shards -> outputs/shards_metrics.json: lap/data/shards/build.py's metrics_path (which evaluation
    may not import)."""
    out = Path(out_dir)
    return out.with_name(out.name + suffix)


def stage_seconds(params: Params) -> dict[str, float]:
    """Stage (or matrix entry, e.g. `pretrain@lap-tiny`) -> seconds, for the stages upstream of evaluate whose
    manifests exist; missing ones are left out."""
    found: dict[str, float | None] = {
        "sim": _seconds(Path(params.sim.out_dir) / "manifest.json"),
        "stats": _seconds(Path(params.stats.out_dir) / "manifest.json"),
        "shards": _seconds(_beside(params.shards.out_dir, "_metrics.json")),
    }
    for stage, folder in (("pretrain", params.pretrain.out_dir), ("finetune", params.finetune.out_dir)):
        for manifest in sorted(Path(folder).glob("*.json")) if Path(folder).is_dir() else []:
            found[f"{stage}@{manifest.stem}"] = _seconds(manifest)
    return {k: round(v, 1) for k, v in found.items() if v is not None}


def total_seconds(times: dict[str, Any]) -> float:
    return round(sum(float(v) for v in times.values()), 1)
