"""The shards manifest's accounting: every input step of a source, the rows written, the realized mixture."""

from __future__ import annotations

import collections
from collections.abc import Iterable
from typing import Any

from lap.data.shards.blocks import merge_skip_counts
from lap.data.shards.mixture import SourcePlan


def _sum_counters(parts: Iterable[dict[str, Any]], key: str) -> dict[str, int]:
    total: collections.Counter = collections.Counter()
    for p in parts:
        total.update(p[key])
    return dict(sorted(total.items()))


def source_accounting(name: str, parts: list[dict[str, Any]], plan: SourcePlan) -> dict[str, Any]:
    """Every input step of a source accounted for: skipped (by reason), held out, val, or train (selected
    or excluded by the mixture); and the rows written from them."""
    counts = merge_skip_counts(p["counts"] for p in parts)
    steps = _sum_counters(parts, "steps")
    selected, excluded = sum(p["train_selected"] for p in parts), sum(p["excluded_by_mixture"] for p in parts)
    held = sum(n for split, n in steps.items() if split.startswith("eval/"))
    accounted = sum(counts["skipped_steps"].values()) + held + steps.get("val", 0) + steps.get("train", 0)
    if accounted != counts["steps_seen"] or selected + excluded != steps.get("train", 0):
        raise RuntimeError(
            f"source {name!r}: step accounting does not add up: seen {counts['steps_seen']}, "
            f"accounted {accounted}, steps {steps}, selected {selected}, excluded {excluded}"
        )
    rows = _sum_counters(parts, "rows")
    return {
        "episodes": {k: counts[k] for k in ("episodes_seen", "episodes_kept", "skipped_episodes")},
        "steps": {
            "seen": counts["steps_seen"],
            "skipped": counts["skipped_steps"],
            "held_out": held,
            "val": steps.get("val", 0),
            "train": steps.get("train", 0),
            "train_selected": selected,
            "excluded_by_mixture": excluded,
            "by_split": steps,
        },
        "rows": rows,
        "repeated_rows": rows.get("train", 0) - selected,
        "vqa_rows": _sum_counters(parts, "vqa_rows"),
        "idle_rows": _sum_counters(parts, "idle_rows"),
        "embodiment_rows": _sum_counters(parts, "embodiment_rows"),
        "skip_examples": counts["examples"],
        "mixture": {"weight": plan.weight, "target": plan.target, "rate": plan.rate, "planned_rows": plan.rows},
    }


def mixture_report(sources: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    total = sum(s["rows"].get("train", 0) for s in sources.values())
    return {
        name: {
            "target": s["mixture"]["target"],
            "realized": s["rows"].get("train", 0) / total if total else 0.0,
            "rows": s["rows"].get("train", 0),
        }
        for name, s in sources.items()
    }


def split_records(splits: list[str], written: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Rows, VQA rows and file records per split, from (split, file record) pairs."""
    out: dict[str, Any] = {split: {"rows": 0, "vqa_rows": 0, "files": []} for split in splits}
    for split, record in written:
        entry = out[split]
        entry["rows"] += record["rows"]
        entry["vqa_rows"] += sum(v for _, v in record["row_groups"])
        entry["files"].append(record)
    return out
