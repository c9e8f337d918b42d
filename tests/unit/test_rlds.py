"""RLDS without TensorFlow: the Example wire format against protobuf, TFRecord framing and CRCs, and
whole datasets of the OXE shapes written in the real on-disk layout and read back value for value."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from lap.data.readers import rlds
from lap.data.readers.tfexample import (
    RecordError,
    decode_varints,
    encode_example,
    encode_varints,
    frame_record,
    iter_records,
    parse_example,
    write_records,
)
from lap.data.writers import rlds as rlds_writer
from tests.helpers import rlds as fx

# -- the Example wire format ------------------------------------------------------------------------


def test_varints_round_trip_including_negatives_and_extremes():
    rng = np.random.default_rng(0)
    values = np.concatenate(
        [rng.integers(-(2**63), 2**63 - 1, 500, dtype=np.int64), np.array([0, 1, -1, 127, 128, 2**63 - 1, -(2**63)])]
    )
    np.testing.assert_array_equal(decode_varints(encode_varints(values)), values)
    assert encode_varints(np.array([300])) == b"\xac\x02"  # the protobuf documentation's example
    with pytest.raises(RecordError, match="truncated"):
        decode_varints(b"\xac")


def _features(rng):
    return {
        "steps/observation/image": [rng.bytes(n) for n in (0, 5, 300)],
        "steps/action": rng.normal(size=13).astype(np.float32),
        "steps/is_first": np.array([1, 0, 0]),
        "ids": np.array([-5, 2**40, -(2**62), 0]),
        "empty_floats": np.zeros(0, dtype=np.float32),
        "empty_bytes": [],
        "text": [b"wipe the table"],
    }


def _assert_features_equal(got, want):
    assert set(got) == set(want)
    for key, value in want.items():
        if isinstance(value, list):
            assert got[key] == value, key
        else:
            np.testing.assert_array_equal(got[key], value, err_msg=key)


def _to_proto(cls, features):
    msg = cls()
    for key, value in features.items():
        feature = msg.features.feature[key]
        if isinstance(value, list):
            feature.bytes_list.value.extend(value)
        elif value.dtype.kind == "f":
            feature.float_list.value.extend(value.tolist())
        else:
            feature.int64_list.value.extend(value.tolist())
    return msg


@pytest.mark.parametrize("packed", [True, False])
def test_example_parser_and_encoder_match_protobuf(packed):
    cls = fx.example_message_class(packed=packed)
    rng = np.random.default_rng(1)
    features = _features(rng)
    # protobuf writes, we read (packed and unpacked numbers)
    _assert_features_equal(parse_example(_to_proto(cls, features).SerializeToString()), features)
    # we write, protobuf reads
    msg = cls.FromString(encode_example(features))
    for key, value in features.items():
        feature = msg.features.feature[key]
        if isinstance(value, list):
            assert list(feature.bytes_list.value) == value
        elif value.dtype.kind == "f":
            np.testing.assert_array_equal(np.array(feature.float_list.value, dtype=np.float32), value)
        else:
            assert list(feature.int64_list.value) == value.tolist()


def test_tfrecord_framing_checks_both_crcs_and_truncation(tmp_path):
    path = tmp_path / "x.tfrecord"
    payloads = [b"first", b"", b"third record" * 20]
    write_records(path, payloads)
    assert list(iter_records(path)) == payloads
    data = path.read_bytes()
    second = len(frame_record(payloads[0]))

    corrupt = bytearray(data)
    corrupt[second + 12 + 16 + 12 + 3] ^= 0xFF  # a payload byte of record 2
    (tmp_path / "payload.tfrecord").write_bytes(bytes(corrupt))
    with pytest.raises(RecordError, match=rf"payload.tfrecord: record 2 \(byte offset {second + 16}\): payload CRC"):
        list(iter_records(tmp_path / "payload.tfrecord"))
    assert len(list(iter_records(tmp_path / "payload.tfrecord", verify=False))) == 3

    corrupt = bytearray(data)
    corrupt[second] ^= 0x01  # the length of record 1
    (tmp_path / "length.tfrecord").write_bytes(bytes(corrupt))
    with pytest.raises(RecordError, match="record 1 .*length CRC mismatch"):
        list(iter_records(tmp_path / "length.tfrecord"))

    (tmp_path / "short.tfrecord").write_bytes(data[:-7])
    with pytest.raises(RecordError, match="record 2 .*truncated payload: expected 240 bytes, file has 237 left"):
        list(iter_records(tmp_path / "short.tfrecord"))
    (tmp_path / "header.tfrecord").write_bytes(data[: second + 5])
    with pytest.raises(RecordError, match="record 1 .*truncated header"):
        list(iter_records(tmp_path / "header.tfrecord"))


# -- whole datasets ---------------------------------------------------------------------------------


def _assert_episode(got: rlds.RawEpisode, meta: dict, steps: dict) -> None:
    assert got.metadata.keys() == meta.keys()
    for key, value in meta.items():
        assert got.metadata[key] == value and type(got.metadata[key]) is not np.ndarray, key
    assert got.steps.keys() == steps.keys()
    for key, value in steps.items():
        out = got.steps[key]
        if isinstance(value, list):  # pre-encoded JPEGs: exactly their decode
            np.testing.assert_array_equal(out, np.stack([fx.decoded(b) for b in value]), err_msg=key)
        else:
            assert out.dtype == value.dtype and out.shape == value.shape, (key, out.dtype, out.shape)
            np.testing.assert_array_equal(out, value, err_msg=key)


def _write(tmp_path, name, features, make, splits):
    rng = np.random.default_rng(7)
    counter = iter(range(1000))
    episodes = {
        split: [[make(rng, n, next(counter)) for n in shard] for shard in shards] for split, shards in splits.items()
    }
    root = tmp_path / name / "0.1.0"
    rlds_writer.write_rlds_dataset(root, name=name, features=features, splits=episodes)
    return root, episodes


def test_nested_action_dict_dataset_round_trips_across_shards_and_splits(tmp_path):
    root, episodes = _write(
        tmp_path, "fractal20220817_data", fx.NESTED_FEATURES, lambda rng, n, _: fx.nested_episode(rng, n),
        {"train": [[5, 3, 1], [4, 2]], "val": [[6]]},
    )  # fmt: skip
    info = json.loads((root / "dataset_info.json").read_text())
    assert [s["shardLengths"] for s in info["splits"]] == [["3", "2"], ["1"]]
    assert rlds.split_names(root) == ["train", "val"]
    shards = rlds.list_shards(root, "train")
    assert [s.path.name for s in shards] == [
        "fractal20220817_data-train.tfrecord-00000-of-00002",
        "fractal20220817_data-train.tfrecord-00001-of-00002",
    ]
    for split in ("train", "val"):
        got = list(rlds.iter_raw_episodes(root, split))
        want = [e for shard in episodes[split] for e in shard]
        assert len(got) == len(want)
        for g, (meta, steps) in zip(got, want, strict=True):
            _assert_episode(g, meta, steps)
    assert [len(e) for e in rlds.iter_raw_episodes(root, "train")] == [5, 3, 1, 4, 2]
    # work splits by shard across processes, covering everything exactly once
    ranks = [[e.source for e in rlds.iter_raw_episodes(root, "train", worker=(r, 2))] for r in range(2)]
    assert [s.rsplit(":", 1)[1] for s in ranks[0]] == ["0", "1", "2"] and len(ranks[1]) == 2
    assert all("00000-of" in s for s in ranks[0]) and all("00001-of" in s for s in ranks[1])


def test_flat_action_dataset_with_png_and_uint16_depth_round_trips(tmp_path):
    root, episodes = _write(
        tmp_path, "austin_buds_dataset_converted_externally_to_rlds", fx.FLAT_FEATURES, fx.flat_episode,
        {"train": [[3, 0, 4]]},
    )  # fmt: skip
    got = list(rlds.iter_raw_episodes(root))
    for g, (meta, steps) in zip(got, episodes["train"][0], strict=True):
        _assert_episode(g, meta, steps)
    assert got[0].steps["observation/depth"].dtype == np.uint16
    assert len(got[1]) == 0 and got[1].steps["observation/image"].shape == (0, 20, 24, 3)  # zero-length episode kept


def test_droid_like_float64_and_byte_encoded_tensors_round_trip(tmp_path):
    root, episodes = _write(tmp_path, "droid", fx.DROID_FEATURES, fx.droid_episode, {"train": [[4, 6], [5]]})
    got = list(rlds.iter_raw_episodes(root))
    for g, (meta, steps) in zip(got, [e for s in episodes["train"] for e in s], strict=True):
        _assert_episode(g, meta, steps)
    (raw,) = list(rlds.iter_raw_episodes(root, worker=(1, 2), decode_images=False))
    assert raw.source.endswith("droid-train.tfrecord-00001-of-00002:0")
    assert (
        raw.steps["observation/exterior_image_1_left"]
        == episodes["train"][1][0][1]["observation/exterior_image_1_left"]
    )


def _one_shard_dataset(tmp_path, payloads, features=fx.FLAT_FEATURES):
    root = tmp_path / "bad" / "0.1.0"
    root.mkdir(parents=True)
    (root / "features.json").write_text(json.dumps(features))
    split = {"name": "train", "shardLengths": [str(len(payloads))], "filepathTemplate": rlds.DEFAULT_TEMPLATE}
    (root / "dataset_info.json").write_text(json.dumps({"name": "bad", "splits": [split]}))
    write_records(root / "bad-train.tfrecord-00000-of-00001", payloads)
    return root


def _flat_record(**changes):
    leaves = rlds.parse_features(fx.FLAT_FEATURES)
    meta, steps = fx.flat_episode(np.random.default_rng(0), 3, 0)
    record = rlds.parse_example(rlds_writer.encode_episode(meta, steps, leaves))
    record.update(changes)
    return encode_example({k: v for k, v in record.items() if v is not None})


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (
            {"steps/observation/state": np.zeros(70, dtype=np.float32)},
            r"steps/observation/state: 70 values, expected 72",
        ),
        ({"steps/action": None}, r"missing \['steps/action'\]"),
        ({"steps/extra": np.zeros(3, dtype=np.float32)}, r"unexpected \['steps/extra'\]"),
        ({"steps/action": [b"x"] * 3}, r"steps/action: stored as bytes, features.json expects float32"),
        ({"steps/is_first": np.zeros(3, dtype=np.float32)}, r"steps/is_first: stored as float32 list, .* needs int64"),
        ({"steps/observation/image": [b"not an image"] * 3}, r"steps/observation/image: step 0: cannot decode the png"),
        ({"steps/language_instruction": [b"a"]}, r"steps/language_instruction: 1 byte strings, expected 3"),
    ],
)
def test_records_that_do_not_match_features_json_fail_with_file_record_and_key(tmp_path, changes, message):
    root = _one_shard_dataset(tmp_path, [_flat_record(), _flat_record(**changes)])
    with pytest.raises(ValueError, match=r"bad-train.tfrecord-00000-of-00001:1: .*" + message):
        list(rlds.iter_raw_episodes(root))


def test_dataset_info_problems_are_clear_errors(tmp_path):
    root = _one_shard_dataset(tmp_path, [_flat_record()])
    info = json.loads((root / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"] = ["2"]
    (root / "dataset_info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="1 episodes, dataset_info.json shardLengths says 2"):
        list(rlds.iter_raw_episodes(root))
    with pytest.raises(ValueError, match=r"no split 'val'; splits: \['train'\]"):
        list(rlds.iter_raw_episodes(root, "val"))
    (root / "bad-train.tfrecord-00000-of-00001").unlink()
    with pytest.raises(ValueError, match="shard file is missing"):
        list(rlds.iter_raw_episodes(root))
    (root / "features.json").unlink()
    with pytest.raises(ValueError, match="features.json is missing"):
        list(rlds.iter_raw_episodes(root))
    with pytest.raises(ValueError, match="variable tensor shape"):
        rlds.parse_features(rlds_writer.rlds_features({"action": rlds_writer.tensor((-1,))}))


def test_not_an_example_is_a_record_error(tmp_path):
    root = _one_shard_dataset(tmp_path, [struct.pack("<B", 0x0F) + b"\x00"])
    with pytest.raises(RecordError, match="bad-train.tfrecord-00000-of-00001:0: not a valid tf.train.Example"):
        list(rlds.iter_raw_episodes(root))
