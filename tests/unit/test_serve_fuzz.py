"""Property-based fuzzing of the request decoder (protocol.unpack, then request.parse_request).

Every frame, however broken, must either decode into a checked Query or raise RequestError (ProtocolError
is one) whose one-line message starts with the key, field or layer that was wrong; any other exception,
or a message naming nothing, fails the test. Three sources of frames: structured requests with random
values, valid frames with mutated bytes, and hand-made numpy records with random dtypes, shapes and data.
Example counts are bounded so the file runs in a few seconds.
"""

from __future__ import annotations

import re

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lap.serve.protocol import RequestError, pack, unpack
from lap.serve.request import (
    GRIPPER_TOLERANCE,
    MAX_STATE_POSITION_M,
    PRIMARY_KEYS,
    ROT6D_TOLERANCE,
    WRIST_KEYS,
    Query,
    example_request,
    parse_request,
)
from lap.types import STATE_DIM
from tests.helpers.openpi_codec import openpi_pack

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

NAMED = re.compile(
    r"(observation(/\w+)?|prompt|instruction|frame_description|frame|noise_seed|decode_text): "
    r"|missing key '|expected a map |numpy |unknown numpy dtype |msgpack extension type |not a msgpack message "
    r"|expected a binary frame"
)
"""How a RequestError message starts: the request key, or the wire layer (numpy record, msgpack) at fault."""


def decode(frame: bytes) -> Query | None:
    """The Query of a frame, or None after checking the RequestError names what was wrong."""
    try:
        query = parse_request(unpack(frame))
    except RequestError as exc:
        message = str(exc)
        assert "\n" not in message and NAMED.match(message), f"message names no key or field: {message!r}"
        assert not re.search(r"-\d+ bytes", message), f"an overflowed size: {message!r}"
        return None
    assert query.image_primary.dtype == np.uint8 and query.image_primary.ndim == 3
    assert query.state.shape == (STATE_DIM,) and np.isfinite(query.state).all()
    columns_32 = query.state[3:9].reshape(2, 3).T
    assert np.abs(query.state[:3]).max() <= MAX_STATE_POSITION_M  # metres, not millimetres or 1e30
    assert np.abs(columns_32.T @ columns_32 - np.eye(2)).max() <= ROT6D_TOLERANCE  # a rotation, not zeros
    assert -GRIPPER_TOLERANCE <= query.state[9] <= 1 + GRIPPER_TOLERANCE  # an opening, not 7.5 or 1e30
    assert query.frame in ("base", "end_effector") and query.prompt.strip()
    return query


def small_request() -> dict:
    request = example_request({"image_size": 4}, seed=0)
    request["observation"]["left_wrist_0_rgb"] = request["observation"]["left_wrist_0_rgb"][:2]
    return request


# -- structured requests with random values ---------------------------------------------------------

DTYPES = st.sampled_from([np.uint8, np.float32, np.float64, np.int32, np.int64, np.bool_, np.dtype("<U3")])
ARRAYS = hnp.arrays(DTYPES, hnp.array_shapes(min_dims=0, max_dims=4, max_side=4))
INTS = st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
SCALARS = st.one_of(st.none(), st.booleans(), INTS, st.floats(), st.text(max_size=8), st.binary(max_size=8))
VALUES = st.recursive(
    st.one_of(SCALARS, ARRAYS),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6,
)
STATES = st.one_of(
    hnp.arrays(st.sampled_from([np.float32, np.float64]), st.just((STATE_DIM,)), elements={"allow_nan": True}),
    VALUES,
)
IMAGES = st.one_of(hnp.arrays(np.uint8, hnp.array_shapes(min_dims=2, max_dims=4, max_side=6)), VALUES)


@st.composite
def requests(draw: st.DrawFn) -> dict:
    obs = {}
    for names, values in ((PRIMARY_KEYS, IMAGES), (WRIST_KEYS, IMAGES), (("state",), STATES)):
        if draw(st.booleans()):
            obs[draw(st.sampled_from(names))] = draw(values)
    request = {"observation": obs if draw(st.integers(0, 9)) else draw(VALUES)}
    for key in ("prompt", "instruction", "frame_description", "frame", "noise_seed", "decode_text"):
        if draw(st.integers(0, 2)) == 0:
            request[key] = draw(st.one_of(VALUES, st.sampled_from(["pick up the cup", "end-effector frame", 7])))
    if draw(st.booleans()):  # openpi's flat keys
        request = {f"observation/{k}": v for k, v in obs.items()} | {
            k: v for k, v in request.items() if k != "observation"
        }
    return request


def _request_with(**obs) -> dict:
    request = small_request()
    request["observation"].update(obs)
    return request


@FUZZ
@given(requests())
@example(_request_with(state=np.full(STATE_DIM, 1e30, np.float32)))
@example(_request_with(state=np.array([0.4, 0, 0.2, 0, 0, 0, 0, 0, 0, 1], np.float32)))
@example(_request_with(state=np.array([0.4, 0, 0.2, 1, 0, 0, 0, -1, 0, 1e308])))  # a gripper of 1e308
def test_random_requests_decode_or_name_the_key(request):
    decode(pack(request))


# -- valid frames with mutated bytes ----------------------------------------------------------------

VALID_FRAMES = (pack(small_request()), openpi_pack(small_request()))


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    frame = bytearray(draw(st.sampled_from(VALID_FRAMES)))
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, max(len(frame) - 1, 0)))
        op = draw(st.sampled_from(["set", "flip", "insert", "delete", "truncate"]))
        if op == "set" and frame:
            frame[i] = draw(st.integers(0, 255))
        elif op == "flip" and frame:
            frame[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            frame[i:i] = draw(st.binary(min_size=1, max_size=9))
        elif op == "delete":
            del frame[i : i + draw(st.integers(1, 9))]
        elif op == "truncate":
            del frame[i:]
    return bytes(frame)


def test_the_unmutated_frames_decode():
    for frame in VALID_FRAMES:
        assert decode(frame) is not None


@FUZZ
@given(mutated())
def test_mutated_frames_decode_or_name_the_field(frame):
    decode(frame)


# -- numpy records with random dtypes, shapes and data -----------------------------------------------

DTYPE_TEXT = st.one_of(
    st.sampled_from(["<f4", "<f8", "|u1", "|b1", "<i8", "|O", "|V4", "<U3", "|S2", "<U2000000000", "S0", "U", "<M8"]),
    st.builds(lambda kind, n: f"<{kind}{n}", st.sampled_from("USfiuV"), st.integers(0, 2**40)),
    st.text(max_size=12),
    INTS,
    st.none(),
)
SHAPES = st.one_of(st.lists(st.integers(-3, 2**40), max_size=10), INTS, st.text(max_size=3), st.none())


@st.composite
def numpy_records(draw: st.DrawFn) -> dict:
    record: dict = {"__ndarray__" if draw(st.booleans()) else "__npgeneric__": draw(st.sampled_from([True, 1, "x"]))}
    for key, values in (("dtype", DTYPE_TEXT), ("shape", SHAPES), ("data", st.one_of(st.binary(max_size=80), SCALARS))):
        if draw(st.integers(0, 7)):
            record[key.encode() if draw(st.booleans()) else key] = draw(values)
    return record


@FUZZ
@given(numpy_records(), st.sampled_from(["state", "base_0_rgb", "left_wrist_0_rgb"]))
@example({b"__ndarray__": True, b"data": b"", b"dtype": "<U2000000000", b"shape": [1]}, "state")  # int32 item size
@example({"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [2, np.zeros((4, 4, 3), np.uint8)]}, "state")
def test_hand_made_numpy_records_decode_or_name_the_problem(record, where):
    request = small_request()
    request["observation"][where] = record  # a plain map: the decoder's object hook reads it as an array
    decode(pack(request))
