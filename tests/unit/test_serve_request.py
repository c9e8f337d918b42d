"""Request parsing: accepted layouts and names, and an error naming the key for each kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from lap.serve.protocol import RequestError
from lap.serve.request import example_request, make_request, parse_request

IMG = np.zeros((48, 64, 3), np.uint8)
STATE = np.array([0.1, 0.2, 0.3, 1, 0, 0, 0, -1, 0, 1], dtype=np.float32)  # 180 degrees about x, open


def test_the_lap_layout_parses():
    q = parse_request(
        {
            "observation": {"base_0_rgb": IMG, "left_wrist_0_rgb": IMG + 1, "state": STATE},
            "prompt": "pick up the cup",
            "frame_description": "end-effector frame",
            "noise_seed": 5,
        }
    )
    assert q.image_primary.shape == (48, 64, 3) and q.image_wrist[0, 0, 0] == 1
    assert q.state.dtype == np.float64 and q.state[2] == pytest.approx(0.3)
    assert (q.prompt, q.frame, q.noise_seed, q.decode_text) == ("pick up the cup", "end_effector", 5, None)


def test_openpi_flat_keys_and_our_own_names_parse():
    flat = parse_request({"observation/image": IMG, "observation/state": STATE, "prompt": "x"})
    assert flat.image_wrist is None and flat.frame == "base"
    ours = parse_request(
        {
            "observation": {"image_primary": IMG, "image_wrist": IMG, "state": STATE},
            "instruction": "x",
            "frame": "base",
        },
        default_frame="end_effector",
    )
    assert ours.image_wrist is not None and ours.frame == "base"
    assert parse_request({"observation/image": IMG, "observation/state": STATE, "prompt": "x"},
                         default_frame="end_effector").frame == "end_effector"  # fmt: skip


def test_make_request_and_example_request_parse_back():
    q = parse_request(make_request(IMG, None, STATE, "lift", frame="end_effector", noise_seed=3))
    assert (q.frame, q.noise_seed, q.image_wrist) == ("end_effector", 3, None)
    q = parse_request(example_request({"image_size": 32}))
    assert q.image_primary.shape == (32, 32, 3) and q.image_wrist.shape == (32, 32, 3)


def base(**obs_updates):
    obs = {"base_0_rgb": IMG, "state": STATE, **obs_updates}
    return {"observation": {k: v for k, v in obs.items() if v is not None}, "prompt": "pick up the cup"}


@pytest.mark.parametrize(
    ("request_", "match"),
    [
        ([1, 2], "expected a map"),
        ({"prompt": "x"}, "missing key 'observation'"),
        ({"observation": [1], "prompt": "x"}, "observation: expected a map"),
        (base(base_0_rgb=None), "missing the primary camera image"),
        (base(state=None), "missing key 'state'"),
        ({"observation": base()["observation"]}, "missing key 'prompt'"),
        ({**base(), "prompt": "  "}, "prompt: expected a non-empty string"),
        ({**base(), "prompt": 3}, "prompt: expected a non-empty string"),
        ({**base(), "prompt": "x" * 3000}, "at most 2000"),
        (base(base_0_rgb=IMG.astype(np.float32)), r"observation/base_0_rgb: expected dtype uint8 .*float32"),
        (base(base_0_rgb=IMG[..., :1]), r"observation/base_0_rgb: expected shape \[H, W, 3\].*\[48, 64, 1\]"),
        (base(base_0_rgb=IMG.transpose(2, 0, 1)), r"expected shape \[H, W, 3\]"),
        (base(base_0_rgb=b"jpeg bytes"), "expected a uint8 \\[H, W, 3\\] numpy array, got bytes"),
        (base(left_wrist_0_rgb=IMG[0]), r"observation/left_wrist_0_rgb: expected shape"),
        (base(state=STATE[:9]), r"observation/state: expected shape \[10\].*got \[9\]"),
        (base(state=STATE.astype(np.int32)), "observation/state: expected a float dtype, got int32"),
        (base(state=[0.0] * 10), "observation/state: expected a float \\[10\\] numpy array, got list"),
        (base(state=np.where(np.arange(10) == 4, np.nan, STATE)), "observation/state: non-finite value nan at index 4"),
        (base(state=np.where(np.arange(10) == 2, np.inf, STATE)), "non-finite value inf at index 2"),
        ({**base(), "frame_description": "camera frame"}, "frame_description: expected one of"),
        ({**base(), "noise_seed": -1}, "noise_seed: expected an integer"),
        ({**base(), "noise_seed": 1.5}, "noise_seed: expected an integer"),
        ({**base(), "decode_text": "yes"}, "decode_text: expected true or false"),
    ],
)
def test_bad_requests_name_the_key_and_the_expectation(request_, match):
    with pytest.raises(RequestError, match=match):
        parse_request(request_)


def _with_state(state) -> dict:
    return base(state=np.asarray(state, dtype=np.float32))


@pytest.mark.parametrize(
    ("state", "match"),
    [
        (np.full(10, 1e30), r"position 1e\+30 at index 0 is beyond \+-10 m"),
        ([450.0, 0, 250, 1, 0, 0, 0, -1, 0, 1], r"position 450 at index 0 is beyond \+-10 m \(metres"),  # millimetres
        ([0.45, 0, 0.25, 0, 0, 0, 0, 0, 0, 1], r"rotation part .* not orthonormal: max\|C\^T C - I\| = 1 > 0.01"),
        ([0.45, 0, 0.25, 2, 0, 0, 0, -2, 0, 1], r".*not orthonormal: max\|C\^T C - I\| = 3"),  # scaled columns
        ([0.45, 0, 0.25, 1, 0, 0, 0.6, 0.8, 0, 1], r".*not orthonormal: max\|C\^T C - I\| = 0.6"),  # not perpendicular
        ([0.45, 0, 0.25, 1, 0, 0, 0, -1, 0, 1e30], r"gripper 1e\+30 at index 9 is outside \[0, 1\] \(1 = open"),
        ([0.45, 0, 0.25, 1, 0, 0, 0, -1, 0, -1e30], r"gripper -1e\+30 at index 9 is outside \[0, 1\]"),
        ([0.45, 0, 0.25, 1, 0, 0, 0, -1, 0, 7.5], r"gripper 7.5 at index 9 .*accepted -0.1 .. 1.1\)"),
        ([0.45, 0, 0.25, 1, 0, 0, 0, -1, 0, -0.2], r"gripper -0.2 at index 9 is outside"),
    ],
)
def test_implausible_states_are_bad_requests(state, match):
    with pytest.raises(RequestError, match=r"observation/state: " + match):
        parse_request(_with_state(state))


def test_states_of_real_clients_pass_the_pose_check():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    R = Rotation.random(2000, random_state=1).as_matrix()
    pos = rng.uniform(-2, 2, (2000, 3))
    for R_33, p in zip(R, pos, strict=True):
        rot6d = np.concatenate([R_33[:, 0], R_33[:, 1]])
        for state in (
            np.concatenate([p, rot6d, [0.5]]).astype(np.float32),  # a float32 pose
            np.round(np.concatenate([p, rot6d, [1.0]]), 3),  # a pose rounded to millimetres and 3 decimals
            np.concatenate([p, R_33.astype(np.float32).T[:2].reshape(-1), [0.0]]).astype(np.float32),
        ):
            parse_request(_with_state(state))
    parse_request(_with_state(np.array([9.99, -9.99, 0, 1, 0, 0, 0, 1, 0, 1])))  # the position bound is inclusive
    for gripper in (-0.09, 0.0, 0.5, 1.0, 1.04, 1.09):  # LIBERO's qpos / 0.04 runs a little past 1
        parse_request(_with_state(np.array([0.4, 0, 0.2, 1, 0, 0, 0, 1, 0, gripper])))


def test_a_float64_gripper_of_1e308_is_a_bad_request():
    state = np.array([0.45, 0, 0.25, 1, 0, 0, 0, -1, 0, 1e308])  # finite in float64, inf in float32
    with pytest.raises(RequestError, match=r"observation/state: gripper 1e\+308 at index 9 is outside \[0, 1\]"):
        parse_request(base(state=state))
