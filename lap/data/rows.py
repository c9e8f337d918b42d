"""The shard row format: the Parquet schema of a row, LASamples to Arrow rows and back, and the JPEG coding of
its images (resized with padding as the reference's image_utils). What the shard builder writes and the loader,
the evaluation and the server read; it imports nothing of the builder or the readers.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
from PIL import Image

from lap.types import ACTION_DIM, STATE_DIM, LASample

# --------------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------------


def _check_rgb(image: np.ndarray) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")


def _padded(image: np.ndarray, size: int) -> Image.Image:
    """The PIL picture of uint8 [h, w, 3] resized to fit size x size (aspect kept, bilinear), centred on black."""
    _check_rgb(image)
    h, w = image.shape[:2]
    picture = Image.fromarray(image)
    if (h, w) == (size, size):
        return picture
    ratio = max(w / size, h / size)
    new_w, new_h = max(1, int(w / ratio)), max(1, int(h / ratio))
    resized = picture.resize((new_w, new_h), Image.BILINEAR)
    canvas = Image.new("RGB", (size, size))
    canvas.paste(resized, ((size - new_w) // 2, (size - new_h) // 2))
    return canvas


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 [h, w, 3] -> [size, size, 3]: aspect kept (bilinear), centred on black (reference image_utils)."""
    _check_rgb(image)
    if image.shape[:2] == (size, size):
        return image
    return np.asarray(_padded(image, size))


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    return _jpeg(Image.fromarray(image), quality)


def resize_and_encode(image: np.ndarray, size: int, quality: int) -> bytes:
    """encode_jpeg(resize_with_pad(image, size), quality), byte for byte, without the pixels' trip back to
    numpy in between (a fifth of the shard builder's per-row image work, benchmarks/shards.py)."""
    return _jpeg(_padded(image, size), quality)


def _jpeg(picture: Image.Image, quality: int) -> bytes:
    buf = io.BytesIO()
    picture.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes) -> np.ndarray:
    """uint8 [H, W, 3]."""
    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image if image.mode == "RGB" else image.convert("RGB"))


# --------------------------------------------------------------------------------------------------
# The shard row format
# --------------------------------------------------------------------------------------------------

_STRING_FIELDS = ("dataset", "embodiment", "episode_id", "instruction", "frame", "prompt", "target_text")
_IMAGE_FIELDS = ("image_primary", "image_wrist", "image_primary_2")


def shard_schema(horizon: int) -> pa.Schema:
    """The Parquet schema of a shard row: the LASample fields plus `key`, the row's shuffle key and id."""
    vec = lambda n: pa.list_(pa.float32(), n)  # noqa: E731
    fields = [pa.field("key", pa.uint64(), nullable=False)]
    fields += [pa.field(name, pa.string(), nullable=False) for name in _STRING_FIELDS[:3]]
    fields += [
        pa.field("t", pa.int32(), nullable=False),
        pa.field("copy", pa.int32(), nullable=False),
        pa.field("fps", pa.float32(), nullable=False),
    ]
    fields += [pa.field(name, pa.string(), nullable=False) for name in _STRING_FIELDS[3:]]
    fields += [
        pa.field("motion", vec(7)),
        pa.field("actions", vec(horizon * ACTION_DIM)),
        pa.field("state", vec(STATE_DIM)),
        pa.field("raw_state", vec(STATE_DIM)),
    ]
    fields += [pa.field("idle", pa.bool_(), nullable=False), pa.field("is_vqa", pa.bool_(), nullable=False)]
    fields += [
        pa.field("image_primary", pa.binary(), nullable=False),
        pa.field("image_wrist", pa.binary()),
        pa.field("image_primary_2", pa.binary()),
    ]
    return pa.schema(fields, metadata={"lap.action_horizon": str(horizon)})


def samples_to_table(samples: Sequence[LASample], keys: np.ndarray, horizon: int) -> pa.Table:
    """Arrow rows of `samples`, with their shuffle keys (uint64 [N])."""
    schema = shard_schema(horizon)

    def column(name: str) -> list[Any]:
        return [getattr(s, name) for s in samples]

    def vectors(name: str, width: int) -> pa.FixedSizeListArray:
        rows = np.stack(column(name)).reshape(len(samples), width) if samples else np.zeros((0, width))
        return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1), type=pa.float32()), width)

    arrays: dict[str, Any] = {"key": pa.array(np.asarray(keys, dtype=np.uint64), pa.uint64())}
    arrays |= {name: pa.array(column(name), pa.string()) for name in _STRING_FIELDS}
    arrays |= {name: pa.array(column(name), pa.int32()) for name in ("t", "copy")}
    arrays["fps"] = pa.array(column("fps"), pa.float32())
    widths = {"motion": 7, "actions": horizon * ACTION_DIM, "state": STATE_DIM, "raw_state": STATE_DIM}
    arrays |= {name: vectors(name, width) for name, width in widths.items()}
    arrays |= {name: pa.array(column(name), pa.bool_()) for name in ("idle", "is_vqa")}
    arrays |= {name: pa.array(column(name), pa.binary()) for name in _IMAGE_FIELDS}
    return pa.table([arrays[f.name] for f in schema], schema=schema)


def _vector(value: Any, shape: tuple[int, ...]) -> np.ndarray:
    return np.asarray(value, dtype=np.float32).reshape(shape)


def row_to_sample(row: Mapping[str, Any], horizon: int | None = None) -> LASample:
    """One shard row (a mapping of column -> value, e.g. from Table.to_pylist) back to an LASample.

    `horizon` defaults to the length of the stored chunk divided by the action dim."""
    horizon = horizon or len(row["actions"]) // ACTION_DIM
    return LASample(
        dataset=row["dataset"],
        embodiment=row["embodiment"],
        episode_id=row["episode_id"],
        t=int(row["t"]),
        fps=float(row["fps"]),
        instruction=row["instruction"],
        frame=row["frame"],
        prompt=row["prompt"],
        target_text=row["target_text"],
        motion=_vector(row["motion"], (7,)),
        actions=_vector(row["actions"], (horizon, ACTION_DIM)),
        state=_vector(row["state"], (STATE_DIM,)),
        raw_state=_vector(row["raw_state"], (STATE_DIM,)),
        idle=bool(row["idle"]),
        is_vqa=bool(row["is_vqa"]),
        image_primary=row["image_primary"],
        image_wrist=row["image_wrist"],
        image_primary_2=row["image_primary_2"],
        copy=int(row["copy"]),
    )


def table_horizon(schema: pa.Schema) -> int:
    """The action horizon recorded in a shard's schema."""
    meta = schema.metadata or {}
    if b"lap.action_horizon" not in meta:
        raise ValueError("shard schema has no lap.action_horizon metadata (not a lap shard)")
    return int(meta[b"lap.action_horizon"])
