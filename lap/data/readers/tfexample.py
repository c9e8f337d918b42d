"""TFRecord framing and the `tf.train.Example` protobuf, read and written without TensorFlow.

Wire format (tensorflow/core/example/example.proto, feature.proto):
  Example  { Features features = 1; }
  Features { map<string, Feature> feature = 1; }     map entry: { string key = 1; Feature value = 2; }
  Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
  BytesList { repeated bytes value = 1; }  FloatList { repeated float value = 1 [packed]; }
  Int64List { repeated int64 value = 1 [packed]; }
A TFRecord record is `uint64 length | uint32 masked_crc32c(length) | payload | uint32 masked_crc32c(payload)`,
little-endian. Packed numbers are decoded with numpy in one pass, never element by element.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import BinaryIO

import google_crc32c
import numpy as np

from lap.data.errors import DatasetError

FeatureValue = list[bytes] | np.ndarray
"""bytes_list -> list[bytes]; float_list -> float32 array; int64_list -> int64 array."""

_MASK_DELTA = 0xA282EAD8
_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


class RecordError(DatasetError):
    """A TFRecord file or an Example payload is malformed; the message names file and record."""


def masked_crc32c(data: bytes | memoryview) -> int:
    crc = google_crc32c.value(bytes(data))
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


# -- TFRecord framing ------------------------------------------------------------------------------


def iter_records(path: str | Path, *, verify: bool = True) -> Iterator[bytes]:
    """Yield the payloads of a TFRecord file, checking both CRCs unless `verify` is False."""
    with open(path, "rb") as f:
        yield from _iter_stream(f, str(path), verify)


def _read_exact(f: BinaryIO, n: int, where: str, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise RecordError(f"{where}: truncated {what}: expected {n} bytes, file has {len(data)} left")
    return data


def _iter_stream(f: BinaryIO, name: str, verify: bool) -> Iterator[bytes]:
    index = 0
    while True:
        offset = f.tell()
        header = f.read(12)
        if not header:
            return
        where = f"{name}: record {index} (byte offset {offset})"
        if len(header) != 12:
            raise RecordError(f"{where}: truncated header: expected 12 bytes, file has {len(header)} left")
        (length,), (length_crc,) = struct.unpack("<Q", header[:8]), struct.unpack("<I", header[8:])
        if verify and masked_crc32c(header[:8]) != length_crc:
            raise RecordError(f"{where}: length CRC mismatch (corrupt file)")
        payload = _read_exact(f, length, where, "payload")
        (payload_crc,) = struct.unpack("<I", _read_exact(f, 4, where, "payload CRC"))
        if verify and masked_crc32c(payload) != payload_crc:
            raise RecordError(f"{where}: payload CRC mismatch (corrupt file)")
        yield payload
        index += 1


def frame_record(payload: bytes) -> bytes:
    header = struct.pack("<Q", len(payload))
    return header + struct.pack("<I", masked_crc32c(header)) + payload + struct.pack("<I", masked_crc32c(payload))


def write_records(path: str | Path, payloads: Iterable[bytes]) -> int:
    """Write payloads as one TFRecord file; returns the number of bytes written."""
    size = 0
    with open(path, "wb") as f:
        for payload in payloads:
            size += f.write(frame_record(payload))
    return size


# -- protobuf wire format --------------------------------------------------------------------------


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise RecordError("varint runs past the end of the message")
        byte = buf[pos]
        result |= (byte & 0x7F) << shift
        pos += 1
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise RecordError("a varint is longer than 10 bytes")


def _fields(buf: memoryview) -> Iterator[tuple[int, int, memoryview | int]]:
    """(field number, wire type, value) for each field; LEN values are memoryviews into `buf`."""
    pos = 0
    while pos < len(buf):
        tag, pos = _varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if wire == _WIRE_VARINT:
            value, pos = _varint(buf, pos)
        elif wire == _WIRE_LEN:
            length, pos = _varint(buf, pos)
            if pos + length > len(buf):
                raise RecordError(f"field {field}: length {length} runs past the end of the message")
            value, pos = buf[pos : pos + length], pos + length
        elif wire in (_WIRE_I64, _WIRE_I32):
            width = 8 if wire == _WIRE_I64 else 4
            if pos + width > len(buf):
                raise RecordError(f"field {field}: {width}-byte value runs past the end of the message")
            value, pos = buf[pos : pos + width], pos + width
        else:
            raise RecordError(f"field {field}: unsupported wire type {wire}")
        yield field, wire, value


def decode_varints(data: bytes | memoryview) -> np.ndarray:
    """All varints of a packed buffer as int64 (two's complement for negatives), vectorized."""
    raw = np.frombuffer(data, dtype=np.uint8)
    if raw.size == 0:
        return np.zeros(0, dtype=np.int64)
    ends = np.flatnonzero(raw < 0x80)
    if ends.size == 0 or ends[-1] != raw.size - 1:
        raise RecordError("packed varints: last value is truncated")
    starts = np.concatenate([[0], ends[:-1] + 1])
    position = np.arange(raw.size) - np.repeat(starts, ends - starts + 1)
    if position.max() > 9:
        raise RecordError("packed varints: a value is longer than 10 bytes")
    parts = (raw & 0x7F).astype(np.uint64) << (7 * position).astype(np.uint64)
    return np.add.reduceat(parts, starts).view(np.int64)


def encode_varints(values: np.ndarray) -> bytes:
    """Packed varint encoding of int64 values (the inverse of decode_varints)."""
    out = bytearray()
    for v in np.asarray(values, dtype=np.int64).view(np.uint64).tolist():
        while v >= 0x80:
            out.append((v & 0x7F) | 0x80)
            v >>= 7
        out.append(v)
    return bytes(out)


def _message(value: memoryview | int, what: str) -> memoryview:
    if not isinstance(value, memoryview):
        raise RecordError(f"{what}: expected a length-delimited message, got a varint")
    return value


def _floats(wire: int, value: memoryview | int) -> np.ndarray:
    if wire not in (_WIRE_LEN, _WIRE_I32) or len(_message(value, "float_list")) % 4:
        raise RecordError("float_list: values are not a whole number of 4-byte floats")
    return np.frombuffer(value, dtype="<f4")


def _ints(wire: int, value: memoryview | int) -> np.ndarray:
    if wire == _WIRE_LEN:
        return decode_varints(value)
    if wire == _WIRE_VARINT:
        return np.array([value & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64).view(np.int64)  # two's complement
    raise RecordError(f"int64_list: unexpected wire type {wire}")


def _parse_feature(buf: memoryview) -> FeatureValue:
    value: FeatureValue = []
    for kind, _, body in _fields(buf):
        if kind == 1:
            value = [bytes(v) for f, w, v in _fields(_message(body, "bytes_list")) if f == 1 and w == _WIRE_LEN]
        elif kind == 2:
            chunks = [_floats(w, v) for f, w, v in _fields(_message(body, "float_list")) if f == 1]
            value = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.float32)
        elif kind == 3:
            ints = [_ints(w, v) for f, w, v in _fields(_message(body, "int64_list")) if f == 1]
            value = np.concatenate(ints).astype(np.int64) if ints else np.zeros(0, dtype=np.int64)
    return value


def parse_example(payload: bytes | memoryview) -> dict[str, FeatureValue]:
    """The feature map of a serialized tf.train.Example."""
    out: dict[str, FeatureValue] = {}
    for field, wire, features in _fields(memoryview(payload)):
        if field != 1 or wire != _WIRE_LEN:
            continue
        for entry_field, _, entry in _fields(features):
            if entry_field != 1:
                continue
            key, value = "", []
            for f, _, v in _fields(_message(entry, "feature map entry")):
                if f == 1:
                    try:
                        key = bytes(_message(v, "feature key")).decode("utf-8")
                    except UnicodeDecodeError as exc:
                        raise RecordError(f"feature key is not UTF-8: {exc}") from None
                elif f == 2:
                    value = _parse_feature(_message(v, f"feature {key!r}"))
            out[key] = value
    return out


def _len_field(field: int, body: bytes) -> bytes:
    return encode_varints(np.array([(field << 3) | _WIRE_LEN])) + encode_varints(np.array([len(body)])) + body


def _encode_feature(value: FeatureValue) -> bytes:
    if isinstance(value, list):
        items = b"".join(_len_field(1, bytes(v)) for v in value)
        return _len_field(1, items)
    array = np.asarray(value)
    if array.dtype.kind == "f":
        return _len_field(2, _len_field(1, array.astype("<f4").tobytes()) if array.size else b"")
    if array.dtype.kind in "iub":
        return _len_field(3, _len_field(1, encode_varints(array.reshape(-1))) if array.size else b"")
    raise ValueError(f"cannot encode a feature of dtype {array.dtype}; expected bytes, float or int")


def encode_example(features: Mapping[str, FeatureValue]) -> bytes:
    """Serialize a feature map as a tf.train.Example (list[bytes] / float array / int or bool array)."""
    entries = b"".join(
        _len_field(1, _len_field(1, k.encode()) + _len_field(2, _encode_feature(v))) for k, v in features.items()
    )
    return _len_field(1, entries)
