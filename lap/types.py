"""The records that cross package boundaries: Episode (data), LASample (shards), Batch (model input).

Nothing else passes between `data/`, `model/` and `train/`. Each field documents its dtype and shape.
Legend: T steps in an episode, H image height, W image width, A action horizon, D action dim (7),
S state dim (10), B batch, V camera views, L tokens.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np

ACTION_DIM = 7
"""A flow-matching action: [dx, dy, dz, droll, dpitch, dyaw, gripper]."""
STATE_DIM = 10
"""The model state: [x, y, z, rot6d (first two columns of R), gripper]."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Episode:
    """One demonstration in canonical form, whatever its source format.

    Poses are absolute end-effector poses in the robot base frame (+x forward, +y left, +z up).
    """

    dataset: str  # name of the standardization table entry that produced it
    episode_id: str  # unique within the dataset
    embodiment: str  # robot (and gripper/camera variant) that recorded it
    fps: float  # control frequency, steps per second
    instruction: str  # natural-language task
    ee_pos: np.ndarray  # float64 [T, 3]     metres, base frame
    ee_rot: np.ndarray  # float64 [T, 3, 3]  rotation matrices, base frame
    gripper: np.ndarray  # float64 [T]        commanded gripper of each step: 1 = open, 0 = closed
    image_primary: np.ndarray | None = None  # uint8 [T, H, W, 3]   external camera
    image_wrist: np.ndarray | None = None  # uint8 [T, H, W, 3]   wrist camera, already upright
    alignment: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([1.0, -1.0, -1.0]))
    # float64 [3, 3]: A, aligning the gripper frame with the text axes (default 180 deg about x)
    joints: np.ndarray | None = None  # float64 [T, J]
    instructions: tuple[str, ...] = ()  # paraphrases / alternative annotations, if any
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    gripper_state: np.ndarray | None = None
    # float64 [T]: measured gripper opening (1 = open) where the dataset records one; `gripper` is the
    # commanded gripper where the dataset has a command (the reference's gripper action), else this.
    target_pos: np.ndarray | None = None  # float64 [T, 3]     commanded EE position sent at each step, base frame
    target_rot: np.ndarray | None = None  # float64 [T, 3, 3]  its rotation; both set or both None. Where a
    # dataset records its controller's absolute targets, the flow chunks describe them (lap.language_action.
    # action_chunk); the language-actions and the state always describe the measured pose.
    delta_actions: np.ndarray | None = None  # float64 [T, 6]  the dataset's own per-step delta action (LIBERO's
    # OSC deltas), read where `language_action.convention: reference` chunks them
    # (lap.language_action.reference_convention)

    def __len__(self) -> int:
        return int(self.ee_pos.shape[0])

    @property
    def has_wrist(self) -> bool:
        return self.image_wrist is not None

    @property
    def state_gripper(self) -> np.ndarray:
        """float64 [T]: the gripper for the state vector (measured where recorded, else commanded)."""
        return self.gripper if self.gripper_state is None else self.gripper_state


@dataclasses.dataclass(frozen=True, kw_only=True)
class LASample:
    """One training example as stored in a shard row (one step t of an episode, or one VQA item)."""

    dataset: str
    embodiment: str
    episode_id: str
    t: int  # step index within the episode
    fps: float
    instruction: str
    frame: str  # "base" or "end_effector": the frame the language-action is written in
    prompt: str  # full prompt text, state tokens included
    target_text: str  # language-action (or VQA answer) the VLM is supervised with
    motion: np.ndarray  # float32 [7]  net motion over the window in `frame`: dp (m), euler xyz (rad), gripper
    actions: np.ndarray  # float32 [A, D]  normalized cumulative-delta chunk
    state: np.ndarray  # float32 [S]  normalized 10-D state
    raw_state: np.ndarray  # float32 [S]  physical units
    idle: bool  # language-action has no motion clause: masks the CE loss only
    is_vqa: bool  # motion-prediction question (no flow target)
    image_primary: bytes  # JPEG
    image_wrist: bytes | None  # JPEG, None when the dataset has no wrist camera
    image_primary_2: bytes | None = None  # VQA second frame (t + 2.5 s), JPEG
    copy: int = 0  # which repeat of step t this row is (a mixture that oversamples a source writes steps twice)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Batch:
    """What the model consumes. All tensors share the leading batch axis B."""

    images: Any  # torch.uint8   [B, V, H, W, 3]   V camera views
    image_valid: Any  # torch.bool    [B, V]
    tokens: Any  # torch.int64   [B, L]            BOS + prompt + target + EOS, right-padded
    token_valid: Any  # torch.bool    [B, L]
    target_mask: Any  # torch.bool    [B, L]            tokens that are the supervised answer (incl. EOS)
    ce_weight: Any  # torch.float32 [B]               0 masks a sample's CE (idle or no target)
    state: Any  # torch.float32 [B, S]            normalized
    actions: Any  # torch.float32 [B, A, D]         normalized flow target
    flow_weight: Any  # torch.float32 [B]               0 for samples without a flow target (VQA)
    is_vqa: Any = None  # torch.bool    [B]               motion-prediction VQA sample (not augmented), if known
    sample_key: Any = None  # torch.int64   [B]               shard row id (its uint64 key, bit-cast), if known

    @property
    def batch_size(self) -> int:
        return int(self.tokens.shape[0])

    def to(self, device: Any) -> Batch:
        moved = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **{k: v.to(device) for k, v in moved.items() if v is not None})


@runtime_checkable
class Tokenizer(Protocol):
    """The text tokenizer interface shared by the loader (collation) and the model (decoding).

    `vocab_size` counts every id the model embeds. The top `num_reserved` ids are never produced by
    `encode`; discrete action tokens (FAST) map into them as `vocab_size - 1 - 128 - token`, the
    reference's convention (the 128 ids just below the top stay unused).
    """

    vocab_size: int
    bos_id: int
    eos_id: int
    pad_id: int
    num_reserved: int

    def encode(self, text: str) -> list[int]: ...

    def decode(self, ids: list[int]) -> str: ...
