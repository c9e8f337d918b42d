"""Language-action text: encode a net motion plus gripper as words, parse it back, detect idle samples.

Grammar (defaults = the reference's `verbose_eef_with_rotation` format; every knob is in
LanguageActionConfig):

    text    := clause (SEP clause)* SEP gripper | gripper          SEP = ", "
    clause  := "move " (forward|back|up|down|left|right) " " N " cm"
             | "tilt " (left|right|back|forward) " " N " degrees"
             | "rotate " (counterclockwise|clockwise) " " N " degrees"
    gripper := "open gripper" | "close gripper"

- Axes: +x forward / -x back, +z up / -z down, +y left / -y right; +roll tilt left, +pitch tilt back,
  +yaw rotate counterclockwise (angles are the extrinsic-xyz Euler angles of dR).
- Magnitudes: |dp| in cm and |angle| in degrees, rounded half-to-even (Python `round`, as the
  reference) to a multiple of translation_step_cm / rotation_step_deg; a clause whose rounded value is 0
  is omitted. Motion clauses follow `clause_order` (default x, z, y, roll, pitch, yaw).
- The gripper clause is always written last: "open gripper" when g >= gripper_threshold.

The parser also accepts the reference's variants: "move backward", "tilt up" (= tilt forward, -pitch),
"tilt down" (= tilt back, +pitch), "degree", "set gripper to X", any case, repeated clauses (summed).
"""

from __future__ import annotations

import functools
import re

import numpy as np

from lap.language_action.config import LanguageActionConfig
from lap.language_action.geometry import CHUNK, component_major, validate_finite, validate_rotation
from lap.language_action.motion import motion_vector

_AXES = ("x", "y", "z", "roll", "pitch", "yaw")
_WORDS = {  # axis: (positive words, negative words)
    "x": ("move forward", "move back"),
    "y": ("move left", "move right"),
    "z": ("move up", "move down"),
    "roll": ("tilt left", "tilt right"),
    "pitch": ("tilt back", "tilt forward"),
    "yaw": ("rotate counterclockwise", "rotate clockwise"),
}
_RECORD_END = "\x00"  # joins the batch into one string that is split once; never part of a clause
_TABLE_MAX_STEPS = 4096  # magnitudes beyond this many steps are formatted one by one
_DEFAULT_CFG = LanguageActionConfig()
_GRIPPER_CLAUSES = np.array(["close gripper" + _RECORD_END, "open gripper" + _RECORD_END], dtype=object)


# --------------------------------------------------------------------------------------------------
# Quantization: the numbers a text states
# --------------------------------------------------------------------------------------------------


def round_steps(magnitude: np.ndarray, step: float) -> np.ndarray:
    """Number of `step`s in `magnitude` (cm or degrees), rounded half to even like Python's round."""
    return np.rint(np.asarray(magnitude, dtype=np.float64) / step)


def _steps(motion: np.ndarray, cfg: LanguageActionConfig) -> np.ndarray:
    """[6, ...] signed integer step counts (translation in cm steps, rotation in degree steps), axis first."""
    v = np.ascontiguousarray(np.moveaxis(motion[..., :6], -1, 0))  # axis-major: each row is contiguous
    mag = np.abs(v)
    mag[:3] *= 100.0  # reference order: |d| * 100, then round
    np.degrees(mag[3:], out=mag[3:])
    mag[:3] = round_steps(mag[:3], cfg.translation_step_cm)
    mag[3:] = round_steps(mag[3:], cfg.rotation_step_deg)
    return np.copysign(mag, v).astype(np.int64)


def quantize_motion(motion: np.ndarray, cfg: LanguageActionConfig | None = None) -> np.ndarray:
    """[..., 7] the motion as its text states it: dp (m), euler (rad) rounded to the steps, gripper 0/1."""
    cfg = cfg or _DEFAULT_CFG
    motion = _check_motion(motion)
    k = np.moveaxis(_steps(motion, cfg), 0, -1).astype(np.float64)
    t = k[..., :3] * cfg.translation_step_cm / 100.0
    r = np.radians(k[..., 3:] * cfg.rotation_step_deg)
    g = (motion[..., 6] >= cfg.gripper_threshold).astype(np.float64)
    return np.concatenate([t, r, g[..., None]], axis=-1)


def is_idle(motion: np.ndarray, cfg: LanguageActionConfig | None = None) -> np.ndarray:
    """[...] bool: the text's translation L2 < idle_translation_cm and its rotation L2 < idle_rotation_deg.

    Computed on the rounded values the text states (the reference parses its own text back), so with the
    defaults a sample is idle exactly when its text has only the gripper clause.
    """
    cfg = cfg or _DEFAULT_CFG
    q = quantize_motion(motion, cfg)
    trans_cm = np.linalg.norm(q[..., :3], axis=-1) * 100.0
    rot_deg = np.degrees(np.linalg.norm(q[..., 3:6], axis=-1))
    return (trans_cm < cfg.idle_translation_cm) & (rot_deg < cfg.idle_rotation_deg)


def _check_motion(motion: np.ndarray) -> np.ndarray:
    motion = validate_finite(motion, name="motion")
    if motion.shape[-1:] != (7,):
        raise ValueError(f"motion: expected shape [..., 7] (dp, euler xyz, gripper), got {list(motion.shape)}")
    return motion


# --------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------


def _decimals(step: float) -> int:
    """Decimal places needed to print multiples of `step` exactly (1 -> 0, 0.5 -> 1, 0.25 -> 2)."""
    for d in range(7):
        if abs(step * 10**d - round(step * 10**d)) < 1e-9:
            return d
    return 6


def _clause(axis: str, k: int, cfg: LanguageActionConfig) -> str:
    """One clause (with its trailing separator) for a nonzero signed step count k."""
    word = _WORDS[axis][0 if k > 0 else 1]
    rotation = axis in ("roll", "pitch", "yaw")
    step = cfg.rotation_step_deg if rotation else cfg.translation_step_cm
    value = f"{abs(k) * step:.{_decimals(step)}f}"
    return f"{word} {value} {'degrees' if rotation else 'cm'}{cfg.separator}"


@functools.lru_cache(maxsize=32)
def _clause_table(axis: str, size: int, cfg: LanguageActionConfig) -> np.ndarray:
    """object [2 * size + 1]: entry size + k is the clause for k steps ("" for k = 0)."""
    table = np.empty(2 * size + 1, dtype=object)
    table[:] = [_clause(axis, k, cfg) if k else "" for k in range(-size, size + 1)]
    return table


def _table_size(max_steps: int) -> int:
    return min(_TABLE_MAX_STEPS, max(64, 1 << int(max_steps).bit_length()))  # powers of two: few cache keys


def _clause_columns(k_6N: np.ndarray, cfg: LanguageActionConfig) -> list[np.ndarray]:
    """object [N] clause strings per axis, in clause order, for signed step counts k [6, N]."""
    max_steps = int(np.abs(k_6N).max(initial=0))
    size = _table_size(max_steps)
    idx_6N = np.clip(k_6N, -size, size) + size if max_steps > size else k_6N + size
    cols = []
    for axis in cfg.clause_order:
        a = _AXES.index(axis)
        col = _clause_table(axis, size, cfg)[idx_6N[a]]
        if max_steps > size:  # rare: magnitudes beyond the table are formatted one by one
            for i in np.flatnonzero(np.abs(k_6N[a]) > size):
                col[i] = _clause(axis, int(k_6N[a, i]), cfg)
        cols.append(col)
    return cols


def motion_to_text(motion: np.ndarray, cfg: LanguageActionConfig | None = None) -> list[str] | str:
    """[N, 7] motions -> N language-actions ([7] -> one string). Vectorized: clause strings come from
    tables of precomputed clauses per rounded value, and the batch is assembled with one join."""
    cfg = cfg or _DEFAULT_CFG
    motion = _check_motion(motion)
    single = motion.ndim == 1
    m = motion.reshape(-1, 7)
    texts: list[str] = []
    for i in range(0, len(m), CHUNK):  # chunked: the joined string and its pieces stay in cache
        texts.extend(_chunk_to_text(m[i : i + CHUNK], cfg))
    return texts[0] if single else texts


def _chunk_to_text(m: np.ndarray, cfg: LanguageActionConfig) -> list[str]:
    cols = _clause_columns(_steps(m, cfg), cfg)
    cols.append(_GRIPPER_CLAUSES[(m[:, 6] >= cfg.gripper_threshold).astype(np.int64)])
    return "".join(np.stack(cols, axis=1).ravel().tolist()).split(_RECORD_END)[:-1]


@functools.lru_cache(maxsize=16)
def _steps_config(rotation_step_deg: float, translation_step_cm: float) -> LanguageActionConfig:
    """The reference format with other step sizes (cached: describe_motion is also called per sample)."""
    if not (rotation_step_deg > 0 and translation_step_cm > 0):
        raise ValueError(
            f"rotation_step_deg and translation_step_cm must be > 0, got {rotation_step_deg!r}, {translation_step_cm!r}"
        )
    return _DEFAULT_CFG.model_copy(
        update={"rotation_step_deg": rotation_step_deg, "translation_step_cm": translation_step_cm}
    )


def describe_motion(
    start_pose: np.ndarray,
    end_pose: np.ndarray,
    gripper: float | np.ndarray,
    *,
    frame: str = "base",
    alignment: np.ndarray | None = None,
    rotation_step_deg: float = 10,
    translation_step_cm: float = 1,
) -> str | list[str]:
    """The language-action for moving from `start_pose` to `end_pose` (4x4, base frame, metres).

    Batches [N, 4, 4] (with `gripper` scalar or [N], 1 = open) return a list. `frame` is "base" or
    "end_effector" (then `alignment` is A, default 180 degrees about x). Other format settings are the
    reference defaults; use `motion_to_text` with a LanguageActionConfig to change them.
    """
    cfg = _steps_config(float(rotation_step_deg), float(translation_step_cm))
    start = validate_finite(start_pose, name="start_pose")
    end = validate_finite(end_pose, name="end_pose")
    for name, T in (("start_pose", start), ("end_pose", end)):
        if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3):
            raise ValueError(f"{name}: expected shape [4, 4] or [N, 4, 4], got {list(T.shape)}")
    if start.ndim == 3:  # batches: component-major memory makes the element-wise 3x3 code contiguous
        start, end = component_major(start, 2), component_major(end, 2)
    R0 = validate_rotation(start[..., :3, :3], name="start_pose rotation")
    R1 = validate_rotation(end[..., :3, :3], name="end_pose rotation")
    g = validate_finite(gripper, name="gripper")
    motion = motion_vector(start[..., :3, 3], R0, end[..., :3, 3], R1, g, frame=frame, alignment=alignment)
    return motion_to_text(motion, cfg)


# --------------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------------

_NUM = r"(\d+(?:\.\d+)?)"
_MOVE = re.compile(rf"move (forward|backward|back|up|down|left|right) {_NUM} cm")
_TILT = re.compile(rf"tilt (left|right|back|forward|up|down) {_NUM} degrees?")
_ROTATE = re.compile(rf"rotate (counterclockwise|clockwise) {_NUM} degrees?")
_GRIPPER = re.compile(r"(open|close) gripper")
_SET_GRIPPER = re.compile(rf"set gripper to {_NUM}")
_SIGNED_AXIS = {  # word -> (index into [dx, dy, dz, droll, dpitch, dyaw], sign)
    "forward": (0, 1), "backward": (0, -1), "back": (0, -1), "left": (1, 1), "right": (1, -1),
    "up": (2, 1), "down": (2, -1),
}  # fmt: skip
_TILT_AXIS = {
    "left": (3, 1), "right": (3, -1), "back": (4, 1), "down": (4, 1), "forward": (4, -1), "up": (4, -1),
}  # fmt: skip
_EXPECTED = (
    "expected 'move <forward|back|up|down|left|right> N cm', 'tilt <left|right|back|forward> N degrees', "
    "'rotate <counterclockwise|clockwise> N degrees', 'open gripper', 'close gripper' or 'set gripper to X'"
)


def _split_clauses(text: str, separator: str) -> list[str]:
    core = separator.strip()
    if core:
        return re.split(rf"\s*{re.escape(core)}\s*", text.strip())
    return text.strip().split(separator)


def _gripper_value(clause: str) -> float | None:
    if m := _GRIPPER.fullmatch(clause):
        return 1.0 if m[1] == "open" else 0.0
    if m := _SET_GRIPPER.fullmatch(clause):
        return float(m[1])
    return None


def parse_motion(text: str, *, cfg: LanguageActionConfig | None = None) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(translation_m [3], euler_xyz_rad [3], gripper or None) stated by a language-action, in the frame
    it was written in. Raises ValueError naming the first clause that is not in the grammar."""
    cfg = cfg or _DEFAULT_CFG
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"language-action: expected a non-empty string, got {text!r}")
    delta = np.zeros(6)
    gripper: float | None = None
    for i, raw in enumerate(_split_clauses(text, cfg.separator)):
        clause = " ".join(raw.lower().split())
        if m := _MOVE.fullmatch(clause):
            axis, sign = _SIGNED_AXIS[m[1]]
            delta[axis] += sign * float(m[2]) / 100.0
        elif m := _TILT.fullmatch(clause):
            axis, sign = _TILT_AXIS[m[1]]
            delta[axis] += sign * np.radians(float(m[2]))
        elif m := _ROTATE.fullmatch(clause):
            delta[5] += (1 if m[1] == "counterclockwise" else -1) * np.radians(float(m[2]))
        elif (value := _gripper_value(clause)) is not None:
            if gripper is not None:
                raise ValueError(f"language-action clause {i + 1} {raw!r} in {text!r}: a second gripper clause")
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"language-action clause {i + 1} {raw!r} in {text!r}: gripper must be in [0, 1]")
            gripper = value
        else:
            raise ValueError(f"language-action clause {i + 1} {raw!r} in {text!r}: {_EXPECTED}")
    return delta[:3], delta[3:], gripper


def parse_motions(texts: list[str], *, cfg: LanguageActionConfig | None = None) -> np.ndarray:
    """[N, 7] motions of N language-actions (gripper NaN where a text has no gripper clause)."""
    out = np.empty((len(texts), 7))
    for n, text in enumerate(texts):
        t, r, g = parse_motion(text, cfg=cfg)
        out[n, :3], out[n, 3:6], out[n, 6] = t, r, np.nan if g is None else g
    return out
