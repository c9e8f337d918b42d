"""A request of the policy server, parsed and checked: camera images, the 10-D state, the prompt and the frame.

Accepted layouts (openpi / LAP names, and ours):

    {"observation": {"base_0_rgb": uint8 [H, W, 3], "left_wrist_0_rgb": uint8 [H, W, 3], "state": float [10]},
     "prompt": str, "frame_description": "end-effector frame" | "robot base frame" (optional),
     "noise_seed": int (optional), "decode_text": bool (optional),
     "rtc": {"prev_actions": float [K, 7], "prev_state": float [10], "delay_steps": int} (optional)}

openpi's flat keys ("observation/base_0_rgb", ...) are accepted as well, and our own names
(image_primary / primary / image, image_wrist / wrist / wrist_image; instruction for prompt;
frame for frame_description), and openpi's DROID camera names (exterior_image_1_left,
wrist_image_left; the LAP state must still be sent as `state`). The primary image is required,
the wrist image optional (missing: an invalid view, as for datasets without a wrist camera). The
state is physical: [p (m, base frame), first two columns of R, gripper (1 = open)]. Other keys
are ignored.

A joint-space server (serve.robot set, lap/serve/ik.py) takes the arm's joint state instead of `state`:

    {"observation": {..., "joint_position": float [J] (serve.robot.joints order; rad, m for slides),
                     "gripper": float (1 = open, 0 = closed)}, ...}

and computes the 10-D state by forward kinematics (a `state` sent as well is ignored). Joint positions past a
limit by more than serve.robot.joint_limit_tolerance are refused; closer ones are clipped into the range.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from lap.serve.ik import Arm
from lap.serve.protocol import RequestError, brief
from lap.types import STATE_DIM

PRIMARY_KEYS = ("base_0_rgb", "image_primary", "primary", "image", "exterior_image_1_left")
WRIST_KEYS = ("left_wrist_0_rgb", "image_wrist", "wrist", "wrist_image", "wrist_image_left")
FRAME_NAMES = {
    "base": "base",
    "base frame": "base",
    "robot base frame": "base",
    "end_effector": "end_effector",
    "end-effector": "end_effector",
    "end effector": "end_effector",
    "end-effector frame": "end_effector",
    "end effector frame": "end_effector",
}
"""frame_description values (case-insensitive) and the frame each names."""
MAX_RTC_ACTIONS = 1024
"""Longest rtc.prev_actions accepted by the parser (the policy then refuses more than its action horizon)."""
MAX_IMAGE_SIDE = 4096
MAX_PROMPT_CHARS = 2000
MAX_STATE_POSITION_M = 10.0
"""Largest |x|, |y|, |z| of the state's position (m, base frame): a units check (millimetres, 1e30), not a
safety limit. Where the arm may go is serve.safety's workspace box, applied to the chunk's targets."""
ROT6D_TOLERANCE = 1e-2
"""Largest entry of |C^T C - I| for the state's rotation columns C = [r1 r2] (3 x 2). Columns from float32 poses
are off by ~1e-7 and from poses rounded to 3 decimals by ~2e-3; all-zero or scaled columns are off by ~1."""
GRIPPER_TOLERANCE = 0.1
"""Slack on the state's gripper range [0, 1] (1 = open): openings normalized by a nominal stroke (LIBERO's
qpos / 0.04) come out a little past 1 or below 0; 7.5 or 1e30 is a units or column error."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Query:
    """One checked request."""

    image_primary: np.ndarray  # uint8 [H, W, 3]
    image_wrist: np.ndarray | None  # uint8 [H, W, 3]
    state: np.ndarray  # float64 [10] physical
    prompt: str
    frame: str  # "base" | "end_effector"
    noise_seed: int | None = None
    decode_text: bool | None = None  # None: the server's setting
    joint_position: np.ndarray | None = None  # float64 [J] inside the joint range; joint-space serving only
    rtc: Rtc | None = None  # real-time chunking: inpaint the chunk's start (docs/serving.md)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Rtc:
    """A request's real-time chunking field: the previous answer's unexecuted actions and their query's state."""

    prev_actions: np.ndarray  # float64 [K, 7]: the rest of the previous "actions", as returned (relative to prev_state)
    prev_state: np.ndarray  # float64 [10]: the state of the request that returned them
    delay_steps: int  # actions of prev_actions the robot executes while this request is answered (0 <= d <= K)


def _observation(request: Mapping[str, Any]) -> dict[str, Any]:
    nested = request.get("observation")
    if nested is not None and not isinstance(nested, Mapping):
        raise RequestError(f"observation: expected a map of camera images and state, got {type(nested).__name__}")
    obs = dict(nested or {})
    flat = {k: v for k, v in request.items() if isinstance(k, str) and k.startswith("observation/")}
    obs.update({k.split("/", 1)[1]: v for k, v in flat.items()})
    if not obs:
        raise RequestError("missing key 'observation' (a map with base_0_rgb, left_wrist_0_rgb and state)")
    return obs


def _first(obs: Mapping[str, Any], names: tuple[str, ...]) -> tuple[str, Any] | None:
    for name in names:
        if name in obs:
            return name, obs[name]
    return None


def _image(name: str, value: Any) -> np.ndarray:
    where = f"observation/{name}"
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{where}: expected a uint8 [H, W, 3] numpy array, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise RequestError(f"{where}: expected dtype uint8 (RGB 0..255), got {value.dtype}")
    if value.ndim != 3 or value.shape[2] != 3:
        raise RequestError(f"{where}: expected shape [H, W, 3] (RGB, channels last), got {list(value.shape)}")
    if not (1 <= value.shape[0] <= MAX_IMAGE_SIDE and 1 <= value.shape[1] <= MAX_IMAGE_SIDE):
        raise RequestError(f"{where}: image sides must lie in [1, {MAX_IMAGE_SIDE}], got {list(value.shape[:2])}")
    return value


def _state(value: Any) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise RequestError(f"observation/state: expected a float [{STATE_DIM}] numpy array, got {type(value).__name__}")
    if value.dtype.kind != "f":
        raise RequestError(f"observation/state: expected a float dtype, got {value.dtype}")
    if value.shape != (STATE_DIM,):
        raise RequestError(
            f"observation/state: expected shape [{STATE_DIM}] ([xyz, rot6d columns, gripper]), got {list(value.shape)}"
        )
    bad = ~np.isfinite(value)
    if bad.any():
        raise RequestError(f"observation/state: non-finite value {value[bad][0]} at index {int(np.argmax(bad))}")
    state = value.astype(np.float64)
    _check_pose(state)
    return state


def _check_pose(state: np.ndarray) -> None:
    """The position is in metres, the rotation columns are orthonormal (ROT6D_TOLERANCE) and the gripper lies in
    [0, 1] (GRIPPER_TOLERANCE)."""
    far = np.abs(state[:3]) > MAX_STATE_POSITION_M
    if far.any():
        k = int(np.argmax(far))
        raise RequestError(
            f"observation/state: position {state[k]:.4g} at index {k} is beyond +-{MAX_STATE_POSITION_M:g} m "
            "(metres in the robot base frame expected)"
        )
    columns_32 = state[3:9].reshape(2, 3).T  # [r1 r2]: the first two columns of R
    error = float(np.abs(columns_32.T @ columns_32 - np.eye(2)).max())
    if error > ROT6D_TOLERANCE:
        raise RequestError(
            f"observation/state: rotation part (indices 3-8, the first two columns of R) is not orthonormal: "
            f"max|C^T C - I| = {error:.3g} > {ROT6D_TOLERANCE:g}"
        )
    gripper = state[9]
    if not -GRIPPER_TOLERANCE <= gripper <= 1 + GRIPPER_TOLERANCE:
        raise RequestError(
            f"observation/state: gripper {gripper:.4g} at index 9 is outside [0, 1] (1 = open, 0 = closed; "
            f"accepted {-GRIPPER_TOLERANCE:g} .. {1 + GRIPPER_TOLERANCE:g})"
        )


def _float_array(name: str, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    where = f"observation/{name}"
    if isinstance(value, np.generic):
        value = np.asarray(value)
    elif isinstance(value, (float, int)) and not isinstance(value, bool) and shape == ():
        value = np.asarray(value, dtype=np.float64)
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
        raise RequestError(f"{where}: expected a float {list(shape)} numpy array ({what}), got {brief(value)}")
    if value.size == 1 and shape == ():
        value = value.reshape(())
    if value.shape != shape:
        raise RequestError(f"{where}: expected shape {list(shape)} ({what}), got {list(value.shape)}")
    bad = ~np.isfinite(np.atleast_1d(value))
    if bad.any():
        raise RequestError(f"{where}: non-finite value at index {int(np.argmax(bad))}")
    return value.astype(np.float64)


def _joint_state(obs: Mapping[str, Any], arm: Arm) -> tuple[np.ndarray, np.ndarray]:
    """(joint positions [J] clipped into the range, the 10-D state by forward kinematics)."""
    names = arm.limits.names
    for key in ("joint_position", "gripper"):
        if key not in obs:
            raise RequestError(
                f"observation: missing key {key!r} (this server runs in joint space: joint_position float "
                f"[{len(names)}] for {', '.join(names)}, and gripper, 1 = open)"
            )
    q_J = _float_array("joint_position", obs["joint_position"], (len(names),), ", ".join(names))
    gripper = float(_float_array("gripper", obs["gripper"], (), "1 = open, 0 = closed"))
    tol = arm.cfg.joint_limit_tolerance
    far = (q_J < arm.limits.lower - tol) | (q_J > arm.limits.upper + tol)
    if far.any():
        j = int(np.argmax(far))
        raise RequestError(
            f"observation/joint_position: joint {names[j]!r} at {q_J[j]:.4f} is outside its range "
            f"[{arm.limits.lower[j]:.4f}, {arm.limits.upper[j]:.4f}] by more than {tol:g}"
        )
    if not -GRIPPER_TOLERANCE <= gripper <= 1 + GRIPPER_TOLERANCE:
        raise RequestError(f"observation/gripper: {gripper:.4g} is outside [0, 1] (1 = open, 0 = closed)")
    q_J = arm.clip_start(q_J)
    return q_J, arm.state(q_J, gripper)


def _prompt(request: Mapping[str, Any]) -> str:
    found = _first(request, ("prompt", "instruction"))
    if found is None:
        raise RequestError("missing key 'prompt' (the task instruction)")
    name, value = found
    if not isinstance(value, str) or not value.strip():
        raise RequestError(f"{name}: expected a non-empty string, got {brief(value)}")
    if len(value) > MAX_PROMPT_CHARS:
        raise RequestError(f"{name}: {len(value)} characters, at most {MAX_PROMPT_CHARS} accepted")
    return value


def _frame(request: Mapping[str, Any], default: str) -> str:
    found = _first(request, ("frame_description", "frame"))
    if found is None or found[1] is None:
        return default
    name, value = found
    frame = FRAME_NAMES.get(value.strip().lower()) if isinstance(value, str) else None
    if frame is None:
        raise RequestError(f"{name}: expected one of {sorted(FRAME_NAMES)}, got {brief(value)}")
    return frame


def _optional(request: Mapping[str, Any], name: str, kind: type) -> Any:
    value = request.get(name)
    if value is None:
        return None
    if isinstance(value, np.generic):
        value = value.item()
    if kind is int and (not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**63):
        raise RequestError(f"{name}: expected an integer in [0, 2**63), got {brief(value)}")
    if kind is bool and not isinstance(value, bool):
        raise RequestError(f"{name}: expected true or false, got {brief(value)}")
    return value


def _rtc_floats(name: str, value: Any) -> np.ndarray:
    """A finite float64 array of a numpy array or nested lists of numbers."""
    try:
        array = np.asarray(value)
    except ValueError:
        array = np.asarray(None)
    if array.dtype.kind not in "fiu" or array.ndim > 2:
        raise RequestError(f"rtc/{name}: expected a float array, got {brief(value)}")
    if not np.isfinite(array).all():
        raise RequestError(f"rtc/{name}: non-finite values")
    return array.astype(np.float64)


def _rtc(request: Mapping[str, Any]) -> Rtc | None:
    value = request.get("rtc")
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise RequestError(f"rtc: expected a map with prev_actions, prev_state, delay_steps, got {brief(value)}")
    for key in ("prev_actions", "prev_state", "delay_steps"):
        if key not in value:
            raise RequestError(f"rtc: missing key {key!r} (prev_actions [K, 7], prev_state [10], delay_steps)")
    actions = _rtc_floats("prev_actions", value["prev_actions"])
    if actions.ndim != 2 or actions.shape[1] != 7 or not 1 <= actions.shape[0] <= MAX_RTC_ACTIONS:
        shape = list(actions.shape)
        raise RequestError(f"rtc/prev_actions: expected shape [K, 7], 1 <= K <= {MAX_RTC_ACTIONS}, got {shape}")
    prev_state = _rtc_floats("prev_state", value["prev_state"])
    if prev_state.shape != (STATE_DIM,):
        raise RequestError(f"rtc/prev_state: expected shape [{STATE_DIM}], got {list(prev_state.shape)}")
    try:
        _check_pose(prev_state)
    except RequestError as exc:
        raise RequestError(str(exc).replace("observation/state", "rtc/prev_state")) from None
    delay = _optional(value, "delay_steps", int)
    if delay is None or delay > actions.shape[0]:
        raise RequestError(f"rtc/delay_steps: expected an integer in [0, K = {actions.shape[0]}], got {brief(delay)}")
    return Rtc(prev_actions=actions, prev_state=prev_state, delay_steps=delay)


def parse_request(request: Any, *, default_frame: str = "base", arm: Arm | None = None) -> Query:
    """The checked Query; RequestError names the key and what was expected. arm: joint-space serving (the state
    comes from the observation's joint_position and gripper)."""
    if not isinstance(request, Mapping):
        raise RequestError(f"expected a map (msgpack dict) as the request, got {type(request).__name__}")
    obs = _observation(request)
    primary = _first(obs, PRIMARY_KEYS)
    if primary is None:
        raise RequestError(f"observation: missing the primary camera image (one of {', '.join(PRIMARY_KEYS)})")
    wrist = _first(obs, WRIST_KEYS)
    if arm is not None:
        joint_position, state = _joint_state(obs, arm)
    elif "state" not in obs:
        raise RequestError(f"observation: missing key 'state' (float [{STATE_DIM}]: xyz, rot6d columns, gripper)")
    else:
        joint_position, state = None, _state(obs["state"])
    return Query(
        image_primary=_image(*primary),
        image_wrist=None if wrist is None or wrist[1] is None else _image(*wrist),
        state=state,
        joint_position=joint_position,
        prompt=_prompt(request),
        frame=_frame(request, default_frame),
        noise_seed=_optional(request, "noise_seed", int),
        decode_text=_optional(request, "decode_text", bool),
        rtc=_rtc(request),
    )


def make_request(
    image_primary: np.ndarray,
    image_wrist: np.ndarray | None,
    state: np.ndarray,
    prompt: str,
    *,
    frame: str | None = None,
    noise_seed: int | None = None,
) -> dict[str, Any]:
    """A request in the LAP/openpi layout (what the sim adapter and `lap serve ping` send)."""
    obs: dict[str, Any] = {"base_0_rgb": image_primary, "state": np.asarray(state, dtype=np.float32)}
    if image_wrist is not None:
        obs["left_wrist_0_rgb"] = image_wrist
    request: dict[str, Any] = {"observation": obs, "prompt": prompt}
    if frame is not None:
        request["frame_description"] = {"base": "robot base frame", "end_effector": "end-effector frame"}[frame]
    if noise_seed is not None:
        request["noise_seed"] = int(noise_seed)
    return request


EXAMPLE_STATE = np.array([0.45, 0.0, 0.25, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0], dtype=np.float32)
"""A gripper 45 cm in front of the base, 25 cm up, pointing down (180 degrees about x), open."""


def example_request(metadata: Mapping[str, Any], *, seed: int = 0) -> dict[str, Any]:
    """A plausible request for a server's metadata (image size): noise images, EXAMPLE_STATE, a lift prompt.

    For warm-up and `lap serve ping`; the answer is never meant to be executed."""
    size = int(metadata.get("image_size", 224))
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    request = make_request(images[0], images[1], EXAMPLE_STATE, "pick up the red cube", noise_seed=seed)
    robot = metadata.get("robot")
    if robot is not None:  # a joint-space server: its example joint state, gripper open
        request["observation"]["joint_position"] = np.asarray(robot["example_joint_position"], dtype=np.float32)
        request["observation"]["gripper"] = 1.0
    return request
