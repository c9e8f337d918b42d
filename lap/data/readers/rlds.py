"""RLDS datasets (the Open X-Embodiment layout) read without TensorFlow.

A prepared TFDS directory holds dataset_info.json (splits, shard files and episodes per shard),
features.json (the FeaturesDict schema) and TFRecord shards. Each record is one episode: a
tf.train.Example whose `steps` features are flattened to "/"-joined keys with values concatenated
over the T steps. `iter_raw_episodes` checks every record against features.json and yields
`RawEpisode`s; work splits across processes by shard (`list_shards`, `iter_shard`).
Legend: T steps, H height, W width, C channels.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from lap.data.errors import IMAGE_ERRORS, DatasetError
from lap.data.readers.jsonfile import read_json
from lap.data.readers.raw import RawEpisode
from lap.data.readers.tfexample import RecordError, iter_records, parse_example

logger = logging.getLogger(__name__)

_DTYPES = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "bool"}
DEFAULT_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One stored feature: its record key, how it is stored, and its per-item shape."""

    key: str  # flattened record key, e.g. "steps/observation/image"
    path: str  # key relative to the steps Dataset for step features ("observation/image"), else the key
    kind: str  # "tensor", "image" or "text"
    dtype: str  # numpy dtype name; "string" for text and string tensors
    shape: tuple[int, ...]  # per step (steps features) or per episode; -1 = unknown (images only)
    encoding: str = "none"  # tensors: "none", "bytes" or "zlib"; images: "jpeg" or "png"
    in_steps: bool = False

    @property
    def size(self) -> int:
        return math.prod(self.shape)  # Python ints: np.prod wraps around at 2**63 (a shape of [2**62 + 1, 4])


@dataclasses.dataclass(frozen=True)
class Shard:
    path: Path
    split: str
    index: int
    num_episodes: int


# -- features.json ---------------------------------------------------------------------------------


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DatasetError(f"{where}: expected a JSON object, got {type(value).__name__}")
    return value


def _string(spec: dict[str, Any], name: str, default: str, where: str) -> str:
    value = spec.get(name, default)
    if not isinstance(value, str):
        raise DatasetError(f"{where}: {name} must be a string, got {value!r:.60}")
    return value


def _shape(spec: dict[str, Any], where: str) -> tuple[int, ...]:
    dims = _mapping(spec.get("shape", {}), f"{where}: shape").get("dimensions", [])
    if not isinstance(dims, list) or not all(isinstance(d, int | str) and not isinstance(d, bool) for d in dims):
        raise DatasetError(f"{where}: shape dimensions must be a list of integers, got {dims!r:.60}")
    try:
        return tuple(int(d) for d in dims)
    except ValueError:
        raise DatasetError(f"{where}: shape dimensions must be integers, got {dims}") from None


def _leaf(key: str, path: str, node: dict[str, Any], in_steps: bool) -> Leaf:
    where = f"features.json: {key}"
    if "image" in node:
        spec = _mapping(node["image"], where)
        dtype = _string(spec, "dtype", "uint8", where)
        if dtype not in ("uint8", "uint16"):
            raise DatasetError(f"{where}: image dtype {dtype!r} is not supported (expected uint8 or uint16)")
        fmt = _string(spec, "encodingFormat", "png", where)
        shape = _shape(spec, where)
        if len(shape) != 3:
            raise DatasetError(f"{where}: image shape must be [H, W, C], got {list(shape)}")
        return Leaf(key, path, "image", dtype, shape, fmt, in_steps)
    if "text" in node:
        return Leaf(key, path, "text", "string", (), "none", in_steps)
    if "classLabel" in node:
        return Leaf(key, path, "tensor", "int64", (), "none", in_steps)
    spec = _mapping(node["tensor"], where)
    dtype, encoding = _string(spec, "dtype", "float32", where), _string(spec, "encoding", "none", where)
    if dtype not in _DTYPES and dtype != "string":
        raise DatasetError(f"{where}: tensor dtype {dtype!r} is not supported")
    shape = _shape(spec, where)
    if any(d < 0 for d in shape):
        raise DatasetError(f"{where}: variable tensor shape {shape} is not supported (ragged tensors)")
    if encoding.lower() not in ("none", "bytes", "zlib"):
        raise DatasetError(f"{where}: tensor encoding {encoding!r} is not supported (none, bytes or zlib)")
    return Leaf(key, path, "tensor" if dtype != "string" else "text", dtype, shape, encoding.lower(), in_steps)


def parse_features(features_json: dict[str, Any]) -> list[Leaf]:
    """Every stored leaf of a TFDS features.json, nested FeaturesDicts and the `steps` Dataset included."""
    leaves: list[Leaf] = []

    def walk(node: Any, key: str, steps_prefix: str | None) -> None:
        node = _mapping(node, f"features.json: {key or 'top level'}")
        if "featuresDict" in node:
            where = f"features.json: {key or 'top level'}"
            children = _mapping(_mapping(node["featuresDict"], where).get("features"), where)
            for name, child in children.items():
                walk(child, f"{key}/{name}" if key else name, steps_prefix)
        elif "sequence" in node:
            if steps_prefix is not None:
                raise DatasetError(f"features.json: {key}: a Dataset nested inside a Dataset is not supported")
            walk(_mapping(node["sequence"], f"features.json: {key}").get("feature"), key, key + "/")
        elif any(k in node for k in ("tensor", "image", "text", "classLabel")):
            path = key[len(steps_prefix) :] if steps_prefix else key
            leaves.append(_leaf(key, path, node, steps_prefix is not None))
        else:
            kind = node.get("pythonClassName", sorted(node))
            raise DatasetError(f"features.json: {key}: unknown feature kind {kind!r:.80}")

    walk(features_json, "", None)
    return leaves


# -- dataset_info.json and shards -------------------------------------------------------------------


def load_builder(builder_dir: str | Path) -> tuple[dict[str, Any], list[Leaf]]:
    """(dataset_info.json, leaves of features.json) of a prepared TFDS directory."""
    builder_dir = Path(builder_dir)
    out = []
    for name in ("dataset_info.json", "features.json"):
        path = builder_dir / name
        if not path.is_file():
            raise DatasetError(f"{builder_dir}: not an RLDS builder directory ({name} is missing)")
        out.append(_mapping(read_json(path), str(path)))  # bounded depth: parse_features recurses
    try:
        return out[0], parse_features(out[1])
    except DatasetError as exc:
        raise DatasetError(f"{builder_dir}/{exc}") from None


def list_shards(builder_dir: str | Path, split: str = "train", info: dict[str, Any] | None = None) -> list[Shard]:
    """The shard files of a split with their episode counts, from dataset_info.json."""
    builder_dir = Path(builder_dir)
    info = info if info is not None else load_builder(builder_dir)[0]
    where = f"{builder_dir}/dataset_info.json"
    splits = _splits(info, where)
    if split not in splits:
        raise DatasetError(f"{where}: no split {split!r}; splits: {sorted(splits)}")
    entry = splits[split]
    lengths = entry.get("shardLengths")
    if not isinstance(lengths, list) or not all(isinstance(n, int | str) and str(n).isdigit() for n in lengths):
        raise DatasetError(f"{where}: split {split!r}: shardLengths must be a list of counts, got {lengths!r:.60}")
    template = entry.get("filepathTemplate") or DEFAULT_TEMPLATE
    shards = []
    for i, n in enumerate(lengths):
        try:
            name = str(template).format(
                DATASET=info["name"],
                SPLIT=split,
                FILEFORMAT=info.get("fileFormat", "tfrecord"),
                SHARD_X_OF_Y=f"{i:05d}-of-{len(lengths):05d}",
                SHARD_INDEX=f"{i:05d}",
                NUM_SHARDS=f"{len(lengths):05d}",
            )
        except (KeyError, IndexError, ValueError, AttributeError) as exc:
            raise DatasetError(
                f"{where}: split {split!r}: filepathTemplate {template!r:.80} or name: {exc!r}"
            ) from None
        shards.append(Shard(builder_dir / name, split, i, int(n)))
    return shards


def _splits(info: dict[str, Any], where: str) -> dict[str, dict[str, Any]]:
    splits = info.get("splits", [])
    if not isinstance(splits, list) or not all(isinstance(s, dict) and isinstance(s.get("name"), str) for s in splits):
        raise DatasetError(f"{where}: splits must be a list of objects with a name, got {splits!r:.80}")
    return {s["name"]: s for s in splits}


def split_names(builder_dir: str | Path) -> list[str]:
    return list(_splits(load_builder(builder_dir)[0], f"{builder_dir}/dataset_info.json"))


# -- decoding ---------------------------------------------------------------------------------------


def _decode_image(data: bytes, leaf: Leaf, where: str) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as opened:
            width, height = opened.size  # checked before decoding: a damaged header may claim 60000 x 60000
            if any(want >= 0 and got != want for want, got in zip(leaf.shape[:2], (height, width), strict=True)):
                raise DatasetError(f"{where}: a {width} x {height} image, features.json says {list(leaf.shape)}")
            image = np.asarray(opened)
    except IMAGE_ERRORS as exc:
        raise DatasetError(f"{where}: cannot decode the {leaf.encoding} image ({len(data)} bytes): {exc}") from None
    if image.ndim == 2:
        image = image[:, :, None]
    if leaf.dtype == "uint16" and image.dtype == np.int32:  # PIL's "I" mode for 16-bit PNGs
        image = image.astype(np.uint16)
    if image.dtype != leaf.dtype:
        raise DatasetError(f"{where}: decoded a {image.dtype} image, features.json says {leaf.dtype}")
    return image


def _decode_leaf(leaf: Leaf, value: Any, num_items: int, where: str, decode_images: bool) -> Any:
    shape = (num_items, *leaf.shape) if leaf.in_steps else leaf.shape
    if leaf.kind == "text":
        _expect_list(value, num_items * leaf.size, where)
        try:
            texts = np.array([b.decode("utf-8") for b in value], dtype=object).reshape(shape)
        except UnicodeDecodeError as exc:
            raise DatasetError(f"{where}: text is not valid UTF-8: {exc}") from None
        return texts if shape else str(texts[()])
    if leaf.kind == "image":
        _expect_list(value, num_items, where)
        if not decode_images:
            return list(value) if leaf.in_steps else value[0]
        images = [_decode_image(b, leaf, f"{where}: step {t}" if leaf.in_steps else where) for t, b in enumerate(value)]
        known = [d if d >= 0 else images[0].shape[i] for i, d in enumerate(leaf.shape)] if images else []
        for t, image in enumerate(images):
            if list(image.shape) != known:
                raise DatasetError(f"{where}: step {t}: image of shape {image.shape}, features.json says {leaf.shape}")
        stacked = np.stack(images) if images else np.zeros((0, *[max(d, 0) for d in leaf.shape]), dtype=leaf.dtype)
        return stacked if leaf.in_steps else stacked[0]
    if leaf.encoding in ("bytes", "zlib"):
        _expect_list(value, num_items, where)
        try:
            blob = b"".join(zlib.decompress(b) if leaf.encoding == "zlib" else b for b in value)
        except zlib.error as exc:
            raise DatasetError(f"{where}: not a zlib stream: {exc}") from None
        dtype = np.dtype(leaf.dtype).newbyteorder("<")
        if len(blob) != num_items * leaf.size * dtype.itemsize:
            raise DatasetError(f"{where}: {len(blob)} bytes, expected {num_items} x {leaf.shape} {leaf.dtype}")
        flat = np.frombuffer(blob, dtype=dtype)
    else:
        _expect_array(value, leaf, num_items * leaf.size, where)
        flat = value
    if flat.size != num_items * leaf.size:
        raise DatasetError(
            f"{where}: {flat.size} values, expected {num_items * leaf.size} ({num_items} x {leaf.shape})"
        )
    # float64 is stored as float32 and every integer type as int64 by TFDS; cast back to the schema dtype.
    out = flat.astype(leaf.dtype, copy=False).reshape(shape)
    return out[()] if out.ndim == 0 else out


def _expect_list(value: Any, count: int, where: str) -> None:
    if not isinstance(value, list):
        raise DatasetError(f"{where}: stored as a numeric list, features.json expects bytes")
    if len(value) != count:
        raise DatasetError(f"{where}: {len(value)} byte strings, expected {count}")


def _expect_array(value: Any, leaf: Leaf, count: int, where: str) -> None:
    if isinstance(value, list):
        raise DatasetError(f"{where}: stored as bytes, features.json expects {leaf.dtype} numbers")
    wanted = np.float32 if np.dtype(leaf.dtype).kind == "f" else np.int64
    if value.dtype != wanted:
        raise DatasetError(
            f"{where}: stored as {value.dtype} list, features.json dtype {leaf.dtype} needs {wanted.__name__}"
        )


def _num_steps(leaves: list[Leaf], features: dict[str, Any], where: str) -> int:
    """T, from the first step feature (each is then checked to hold exactly T items)."""
    for leaf in leaves:
        if leaf.in_steps:
            value = features[leaf.key]
            per_step = 1 if (leaf.kind == "image" or leaf.encoding in ("bytes", "zlib")) else leaf.size
            if len(value) % per_step:
                raise DatasetError(f"{where}: {leaf.key}: {len(value)} values is not a multiple of {per_step} per step")
            return len(value) // per_step
    return 0


def decode_episode(payload: bytes, leaves: list[Leaf], source: str, *, decode_images: bool = True) -> RawEpisode:
    """Decode one serialized episode against the features.json leaves; errors name source and key."""
    try:
        features = parse_example(payload)
    except RecordError as exc:
        raise RecordError(f"{source}: not a valid tf.train.Example: {exc}") from None
    keys = {leaf.key: leaf for leaf in leaves}
    missing, extra = sorted(set(keys) - set(features)), sorted(set(features) - set(keys))
    if missing or extra:
        raise DatasetError(f"{source}: record does not match features.json: missing {missing}, unexpected {extra}")
    num_steps = _num_steps(leaves, features, source)
    metadata, steps = {}, {}
    for key, leaf in keys.items():
        decoded = _decode_leaf(
            leaf, features[key], num_steps if leaf.in_steps else 1, f"{source}: {key}", decode_images
        )
        (steps if leaf.in_steps else metadata)[leaf.path] = decoded
    return RawEpisode(metadata=metadata, steps=steps, source=source)


def iter_shard(
    shard: Shard | str | Path,
    leaves: list[Leaf],
    *,
    decode_images: bool = True,
    on_bad_record: Callable[[str, DatasetError], None] | None = None,
) -> Iterator[RawEpisode]:
    """The episodes of one shard file, in file order.

    A record that does not decode raises DatasetError, or, with `on_bad_record`, is handed to it (source,
    error) and skipped; a broken TFRecord frame (CRC, truncation) always raises, nothing after it is readable.
    """
    path = shard.path if isinstance(shard, Shard) else Path(shard)
    if not path.is_file():
        raise DatasetError(f"{path}: shard file is missing")
    count = 0
    for index, payload in enumerate(iter_records(path)):
        count += 1
        try:
            episode = decode_episode(payload, leaves, f"{path}:{index}", decode_images=decode_images)
        except DatasetError as exc:
            if on_bad_record is None:
                raise
            on_bad_record(f"{path}:{index}", exc)
            continue
        yield episode
    if isinstance(shard, Shard) and count != shard.num_episodes:
        raise DatasetError(f"{path}: {count} episodes, dataset_info.json shardLengths says {shard.num_episodes}")


def iter_raw_episodes(
    builder_dir: str | Path,
    split: str = "train",
    *,
    worker: tuple[int, int] = (0, 1),
    decode_images: bool = True,
) -> Iterator[RawEpisode]:
    """Every episode of a split; `worker=(rank, world)` takes every world-th shard starting at rank."""
    rank, world = worker
    if not 0 <= rank < world:
        raise ValueError(f"worker must be (rank, world) with 0 <= rank < world, got {worker}")
    info, leaves = load_builder(builder_dir)
    for shard in list_shards(builder_dir, split, info)[rank::world]:
        logger.debug("reading %s (%d episodes)", shard.path, shard.num_episodes)
        yield from iter_shard(shard, leaves, decode_images=decode_images)
