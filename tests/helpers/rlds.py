"""Generated RLDS datasets in the OXE on-disk layout, and the official protobuf runtime as an oracle."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from lap.data.writers import rlds as w


def jpeg(frame: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decoded(data: bytes) -> np.ndarray:
    image = np.asarray(Image.open(io.BytesIO(data)))
    return image[:, :, None] if image.ndim == 2 else image


def _frames(rng: np.random.Generator, num_steps: int, shape: tuple[int, ...], dtype=np.uint8) -> np.ndarray:
    hi = 65535 if dtype == np.uint16 else 255
    return rng.integers(0, hi, size=(num_steps, *shape), endpoint=True).astype(dtype)


# -- fractal / bridge: nested action dict, RT-1 language, JPEG camera ---------------------------------

NESTED_FEATURES = w.rlds_features(
    steps={
        "observation": w.features_dict(
            {
                "image": w.image((24, 32, 3), "jpeg"),
                "base_pose_tool_reached": w.tensor((7,)),
                "natural_language_instruction": w.text(),
                "natural_language_embedding": w.tensor((16,)),
            }
        ),
        "action": w.features_dict(
            {
                "world_vector": w.tensor((3,)),
                "rotation_delta": w.tensor((3,)),
                "gripper_closedness_action": w.tensor((1,)),
                "terminate_episode": w.tensor((3,), "int32"),
            }
        ),
        "is_first": w.tensor((), "bool"),
        "is_last": w.tensor((), "bool"),
        "is_terminal": w.tensor((), "bool"),
        "reward": w.tensor(()),
        "discount": w.tensor(()),
    }
)


def nested_episode(rng: np.random.Generator, num_steps: int) -> tuple[dict, dict]:
    steps = {
        # Pre-encoded JPEG bytes: the reader must return exactly their decode.
        "observation/image": [jpeg(f) for f in _frames(rng, num_steps, (24, 32, 3))],
        "observation/base_pose_tool_reached": rng.normal(size=(num_steps, 7)).astype(np.float32),
        "observation/natural_language_instruction": np.array(["pick rxbar chocolate"] * num_steps, dtype=object),
        "observation/natural_language_embedding": rng.normal(size=(num_steps, 16)).astype(np.float32),
        "action/world_vector": rng.normal(size=(num_steps, 3)).astype(np.float32),
        "action/rotation_delta": rng.normal(size=(num_steps, 3)).astype(np.float32),
        "action/gripper_closedness_action": rng.choice([-1.0, 0.0, 1.0], size=(num_steps, 1)).astype(np.float32),
        "action/terminate_episode": rng.integers(-3, 3, size=(num_steps, 3)).astype(np.int32),
        "is_first": np.arange(num_steps) == 0,
        "is_last": np.arange(num_steps) == num_steps - 1,
        "is_terminal": np.arange(num_steps) == num_steps - 1,
        "reward": (np.arange(num_steps) == num_steps - 1).astype(np.float32),
        "discount": np.ones(num_steps, dtype=np.float32),
    }
    return {}, steps


# -- *_converted_externally_to_rlds: flat action, PNG cameras, uint16 depth, episode metadata -----------

FLAT_FEATURES = w.rlds_features(
    steps={
        "observation": w.features_dict(
            {
                "image": w.image((20, 24, 3), "png"),
                "wrist_image": w.image((20, 24, 3), "png"),
                "depth": w.image((20, 24, 1), "png", "uint16"),
                "state": w.tensor((24,)),
            }
        ),
        "action": w.tensor((7,)),
        "language_instruction": w.text(),
        "language_embedding": w.tensor((8,)),
        "is_first": w.tensor((), "bool"),
        "is_last": w.tensor((), "bool"),
    },
    episode={"episode_metadata": w.features_dict({"file_path": w.text(), "episode_id": w.tensor((), "int64")})},
)


def flat_episode(rng: np.random.Generator, num_steps: int, index: int) -> tuple[dict, dict]:
    steps = {
        "observation/image": _frames(rng, num_steps, (20, 24, 3)),
        "observation/wrist_image": _frames(rng, num_steps, (20, 24, 3)),
        "observation/depth": _frames(rng, num_steps, (20, 24, 1), np.uint16),
        "observation/state": rng.normal(size=(num_steps, 24)).astype(np.float32),
        "action": rng.normal(size=(num_steps, 7)).astype(np.float32),
        "language_instruction": np.array(["put the bowl on the plate"] * num_steps, dtype=object),
        "language_embedding": rng.normal(size=(num_steps, 8)).astype(np.float32),
        "is_first": np.arange(num_steps) == 0,
        "is_last": np.arange(num_steps) == num_steps - 1,
    }
    return {
        "episode_metadata/file_path": f"/raw/demo_{index}.hdf5",
        "episode_metadata/episode_id": 10**12 + index,
    }, steps


# -- DROID-like: float64 tensors, a nested action_dict, three instructions, byte-encoded tensors -------

DROID_FEATURES = w.rlds_features(
    steps={
        "observation": w.features_dict(
            {
                "exterior_image_1_left": w.image((18, 32, 3), "jpeg"),
                "cartesian_position": w.tensor((6,), "float64"),
                "gripper_position": w.tensor((1,), "float64"),
                "joint_position": w.tensor((7,), "float64"),
            }
        ),
        "action_dict": w.features_dict(
            {"gripper_position": w.tensor((1,), "float64"), "cartesian_velocity": w.tensor((6,), "float64")}
        ),
        "language_instruction": w.text(),
        "language_instruction_2": w.text(),
        "raw_tensor": w.tensor((2, 3), "float64", "zlib"),
        "raw_bytes": w.tensor((4,), "uint16", "bytes"),
    },
    episode={"episode_metadata": w.features_dict({"file_path": w.text(), "recording_folderpath": w.text()})},
)


def droid_episode(rng: np.random.Generator, num_steps: int, index: int) -> tuple[dict, dict]:
    steps = {
        "observation/exterior_image_1_left": [jpeg(f) for f in _frames(rng, num_steps, (18, 32, 3))],
        # Values exactly representable in float32, which is how TFDS stores float64.
        "observation/cartesian_position": rng.normal(size=(num_steps, 6)).astype(np.float32).astype(np.float64),
        "observation/gripper_position": rng.random((num_steps, 1)).astype(np.float32).astype(np.float64),
        "observation/joint_position": rng.normal(size=(num_steps, 7)).astype(np.float32).astype(np.float64),
        "action_dict/gripper_position": rng.random((num_steps, 1)).astype(np.float32).astype(np.float64),
        "action_dict/cartesian_velocity": rng.normal(size=(num_steps, 6)).astype(np.float32).astype(np.float64),
        "language_instruction": np.array(["close the drawer"] * num_steps, dtype=object),
        "language_instruction_2": np.array([""] * num_steps, dtype=object),
        "raw_tensor": rng.normal(size=(num_steps, 2, 3)),  # zlib-encoded: full float64 precision
        "raw_bytes": rng.integers(0, 65535, size=(num_steps, 4)).astype(np.uint16),
    }
    meta = {
        "episode_metadata/file_path": f"gs://droid/success/2023-07-0{index}/trajectory.h5",
        "episode_metadata/recording_folderpath": f"gs://droid/success/2023-07-0{index}/recordings/MP4",
    }
    return meta, steps


# -- the protobuf runtime's tf.train.Example, built from a hand-written descriptor ---------------------


def example_message_class(packed: bool = True):
    """tensorflow.Example as a real protobuf class (the reference implementation of the wire format);
    `packed=False` makes it write numbers one field each, which parsers must accept too."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    f = descriptor_pb2.FieldDescriptorProto
    package = "lap_test" if packed else "lap_test_unpacked"
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{package}/example.proto", package=package, syntax="proto3")

    def message(name: str, fields: list[tuple[str, int, int, int, str | None]], oneof: bool = False):
        msg = fdp.message_type.add(name=name)
        if oneof:
            msg.oneof_decl.add(name="kind")
        for field_name, number, ftype, label, type_name in fields:
            field = msg.field.add(name=field_name, number=number, type=ftype, label=label)
            if type_name:
                field.type_name = type_name.replace(".lap_test.", f".{package}.")
            if ftype in (f.TYPE_FLOAT, f.TYPE_INT64):
                field.options.packed = packed
            if oneof:
                field.oneof_index = 0
        return msg

    rep, opt = f.LABEL_REPEATED, f.LABEL_OPTIONAL
    message("BytesList", [("value", 1, f.TYPE_BYTES, rep, None)])
    message("FloatList", [("value", 1, f.TYPE_FLOAT, rep, None)])
    message("Int64List", [("value", 1, f.TYPE_INT64, rep, None)])
    kinds = [
        ("bytes_list", 1, f.TYPE_MESSAGE, opt, ".lap_test.BytesList"),
        ("float_list", 2, f.TYPE_MESSAGE, opt, ".lap_test.FloatList"),
        ("int64_list", 3, f.TYPE_MESSAGE, opt, ".lap_test.Int64List"),
    ]
    message("Feature", kinds, oneof=True)
    features = message("Features", [("feature", 1, f.TYPE_MESSAGE, rep, ".lap_test.Features.FeatureEntry")])

    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=f.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=f.TYPE_MESSAGE, label=opt, type_name=f".{package}.Feature")
    message("Example", [("features", 1, f.TYPE_MESSAGE, opt, ".lap_test.Features")])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.Example"))
