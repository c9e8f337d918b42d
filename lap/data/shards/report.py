"""`lap shards inspect DIR`: the manifest summary, a few decoded samples and a PNG contact sheet."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from PIL import Image, ImageDraw

from lap.data.rows import decode_jpeg, row_to_sample
from lap.data.shard_files import load_manifest
from lap.files import timings_path
from lap.types import LASample


def summary(manifest: dict[str, Any]) -> list[str]:
    """Splits, mixture and per-source step accounting, one line each."""
    timing = ""  # the stage's wall time, when the caller merged <out_dir>_metrics.json in
    if "seconds" in manifest:
        timing = f", {manifest['seconds']:.1f} s ({manifest['rows_per_second']:.0f} rows/s)"
    lines = [f"image size {manifest['image_size']}, action horizon {manifest['action_horizon']}{timing}"]
    lines.append("splits:")
    for split, e in manifest["splits"].items():
        lines.append(
            f"  {split:<24} {e['rows']:>9} rows  {e['vqa_rows']:>7} VQA  {e['idle_rows']:>7} idle  "
            f"{len(e['files'])} files"
        )
    lines.append("mixture (training rows):")
    for name, m in manifest["mixture"].items():
        lines.append(f"  {name:<24} target {m['target']:.4f}  realized {m['realized']:.4f}  {m['rows']} rows")
    lines.append("steps per source (seen = skipped + held out + val + train; train = selected + excluded):")
    for name, s in manifest["sources"].items():
        st = s["steps"]
        skipped = sum(st["skipped"].values())
        lines.append(
            f"  {name:<24} seen {st['seen']}  skipped {skipped} {st['skipped'] or ''}  held out {st['held_out']}  "
            f"val {st['val']}  train {st['train']} (selected {st['train_selected']}, excluded "
            f"{st['excluded_by_mixture']}, repeated rows {s['repeated_rows']})"
        )
    for name, t in manifest.get("tokenizers", {}).items():
        lines.append(f"tokenizer {name}: {t['dir']} (vocab {t['vocab_size']})")
    return lines


def first_samples(shards_dir: str | Path, split: str, num_samples: int) -> list[LASample]:
    manifest = load_manifest(shards_dir)
    if split not in manifest["splits"]:
        raise ValueError(f"{shards_dir}: no split {split!r}; splits: {sorted(manifest['splits'])}")
    out: list[LASample] = []
    for record in manifest["splits"][split]["files"]:
        table = pq.read_table(Path(shards_dir) / record["path"]).slice(0, num_samples - len(out))
        out.extend(row_to_sample(row, manifest["action_horizon"]) for row in table.to_pylist())
        if len(out) >= num_samples:
            break
    return out


def contact_sheet(samples: list[LASample], path: str | Path, thumb: int = 96) -> Path:
    """One row per sample: its two views (primary and wrist, or the two VQA frames), labelled."""
    label_w = 40
    sheet = Image.new("RGB", (label_w + 2 * thumb, max(1, len(samples)) * thumb), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, s in enumerate(samples):
        second = s.image_primary_2 if s.is_vqa else s.image_wrist
        for v, data in enumerate((s.image_primary, second)):
            image = decode_jpeg(data) if data is not None else np.zeros((thumb, thumb, 3), np.uint8)
            sheet.paste(Image.fromarray(image).resize((thumb, thumb)), (label_w + v * thumb, i * thumb))
        draw.text((2, i * thumb + 2), f"{i}{' Q' if s.is_vqa else ''}", fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def inspect_shards(
    shards_dir: str | Path, *, split: str = "train", num_samples: int = 4, png: str | Path | None = None
) -> str:
    """The report `lap shards inspect` prints; writes the contact sheet to `png` (default DIR/contact_sheet.png)."""
    manifest = load_manifest(shards_dir)
    timing = timings_path(shards_dir)  # the stage's wall time, kept beside the output
    manifest |= json.loads(timing.read_text()) if timing.is_file() else {}
    lines = [f"{shards_dir}: {manifest['format']}", *summary(manifest)]
    samples = first_samples(shards_dir, split, num_samples)
    lines.append(f"first {len(samples)} samples of {split}:")
    for i, s in enumerate(samples):
        kind = "VQA" if s.is_vqa else ("idle" if s.idle else "robot")
        lines.append(f"  [{i}] {s.dataset} / {s.embodiment} / {s.episode_id} t={s.t} ({kind}, {s.frame} frame)")
        lines.append(f"      prompt: {s.prompt}")
        lines.append(f"      target: {s.target_text}")
    sheet = contact_sheet(samples, png or Path(shards_dir) / "contact_sheet.png")
    lines.append(f"contact sheet: {sheet}")
    return "\n".join(lines)
