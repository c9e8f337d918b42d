"""Write RLDS datasets in the prepared-TFDS on-disk layout (the inverse of lap/data/readers/rlds.py).

Used to export episodes for tools that read OXE datasets, and by the tests and benchmarks to build
datasets of every shape OXE uses. Values are serialized as TFDS does: floats as float_list, ints
and bools as int64_list, text and encoded images as bytes_list, steps concatenated over T.
"""

from __future__ import annotations

import io
import json
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from lap.data.readers.rlds import DEFAULT_TEMPLATE, Leaf, parse_features
from lap.data.readers.tfexample import encode_example, frame_record

_PREFIX = "tensorflow_datasets.core.features."


def tensor(shape: Sequence[int], dtype: str = "float32", encoding: str = "none") -> dict[str, Any]:
    cls = "scalar.Scalar" if not shape else "tensor_feature.Tensor"
    dims = {"dimensions": [str(d) for d in shape]} if shape else {}
    return {"pythonClassName": _PREFIX + cls, "tensor": {"shape": dims, "dtype": dtype, "encoding": encoding}}


def image(shape: Sequence[int], encoding_format: str = "jpeg", dtype: str = "uint8") -> dict[str, Any]:
    spec = {"shape": {"dimensions": [str(d) for d in shape]}, "dtype": dtype, "encodingFormat": encoding_format}
    return {"pythonClassName": _PREFIX + "image_feature.Image", "image": spec}


def text() -> dict[str, Any]:
    return {"pythonClassName": _PREFIX + "text_feature.Text", "text": {}}


def features_dict(children: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
    return {"pythonClassName": _PREFIX + "features_dict.FeaturesDict", "featuresDict": {"features": dict(children)}}


def rlds_features(steps: Mapping[str, dict[str, Any]], episode: Mapping[str, dict[str, Any]] | None = None) -> dict:
    """The root FeaturesDict: `steps` (a Dataset of a FeaturesDict) plus episode-level features."""
    dataset = {
        "pythonClassName": _PREFIX + "dataset_feature.Dataset",
        "sequence": {"feature": features_dict(steps), "length": "-1"},
    }
    return features_dict({"steps": dataset, **(episode or {})})


def _encode_image(frame: np.ndarray, fmt: str, quality: int) -> bytes:
    buf = io.BytesIO()
    array = frame[:, :, 0] if frame.shape[-1] == 1 else frame
    Image.fromarray(array).save(buf, format="JPEG" if fmt == "jpeg" else "PNG", quality=quality)
    return buf.getvalue()


def _encode_leaf(leaf: Leaf, value: Any, quality: int) -> Any:
    if leaf.kind == "text":
        items = [value] if isinstance(value, str) else list(np.asarray(value, dtype=object).reshape(-1))
        return [str(s).encode("utf-8") for s in items]
    if leaf.kind == "image":
        frames = value if leaf.in_steps else [value]
        return [f if isinstance(f, bytes) else _encode_image(np.asarray(f), leaf.encoding, quality) for f in frames]
    array = np.asarray(value, dtype=leaf.dtype)
    if leaf.encoding in ("bytes", "zlib"):
        items = array.reshape(-1, *leaf.shape) if leaf.in_steps else array[None]
        blobs = [np.ascontiguousarray(item).astype(array.dtype.newbyteorder("<")).tobytes() for item in items]
        return [zlib.compress(b) for b in blobs] if leaf.encoding == "zlib" else blobs
    return array.reshape(-1).astype(np.float32 if array.dtype.kind == "f" else np.int64)


def encode_episode(
    metadata: Mapping[str, Any], steps: Mapping[str, Any], leaves: list[Leaf], *, jpeg_quality: int = 95
) -> bytes:
    """One episode as a serialized tf.train.Example, keyed as TFDS flattens it."""
    features = {}
    for leaf in leaves:
        source = steps if leaf.in_steps else metadata
        if leaf.path not in source:
            raise ValueError(f"episode has no value for {leaf.key}")
        features[leaf.key] = _encode_leaf(leaf, source[leaf.path], jpeg_quality)
    return encode_example(features)


def write_rlds_dataset(
    builder_dir: str | Path,
    *,
    name: str,
    features: dict[str, Any],
    splits: Mapping[str, Sequence[Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]]]],
    version: str = "0.1.0",
    jpeg_quality: int = 95,
) -> dict[str, Any]:
    """Write `splits[split][shard]` = list of (metadata, steps) episodes; returns dataset_info."""
    builder_dir = Path(builder_dir)
    builder_dir.mkdir(parents=True, exist_ok=True)
    leaves = parse_features(features)
    split_infos = []
    for split, shards in splits.items():
        num_bytes = 0
        for i, episodes in enumerate(shards):
            path = builder_dir / DEFAULT_TEMPLATE.format(
                DATASET=name, SPLIT=split, FILEFORMAT="tfrecord", SHARD_X_OF_Y=f"{i:05d}-of-{len(shards):05d}"
            )
            with open(path, "wb") as f:
                for metadata, steps in episodes:
                    num_bytes += f.write(
                        frame_record(encode_episode(metadata, steps, leaves, jpeg_quality=jpeg_quality))
                    )
        split_infos.append(
            {
                "name": split,
                "numBytes": str(num_bytes),
                "shardLengths": [str(len(e)) for e in shards],
                "filepathTemplate": DEFAULT_TEMPLATE,
            }
        )
    info = {"name": name, "version": version, "fileFormat": "tfrecord", "moduleName": "lap.data.writers.rlds"}
    info["splits"] = split_infos
    (builder_dir / "dataset_info.json").write_text(json.dumps(info, indent=2))
    (builder_dir / "features.json").write_text(json.dumps(features, indent=2))
    return info
