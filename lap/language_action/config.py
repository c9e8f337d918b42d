"""The `language_action` section: the text format, windows, idle filter, prompt and state tokens, and the
convention. Recorded in shard manifests and checkpoints (docs/language_actions.md)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from lap.sections import FieldError, Section


class LanguageActionConfig(Section):
    translation_step_cm: float = Field(1.0, gt=0)
    """Translation is printed in multiples of this many centimetres (reference: integer cm)."""
    rotation_step_deg: float = Field(10.0, gt=0)
    """Rotation is rounded to the nearest multiple of this (reference: 10; the paper's text: 1)."""
    clause_order: tuple[Literal["x", "y", "z", "roll", "pitch", "yaw"], ...] = ("x", "z", "y", "roll", "pitch", "yaw")
    """Order in which motion clauses are written; the gripper clause always comes last."""
    separator: str = ", "
    """Between clauses."""
    gripper_threshold: float = Field(0.5, ge=0, le=1)
    """Gripper values at or above this are written `open gripper`."""
    window_seconds: float | None = Field(1.0, gt=0)
    """Window of the language-action, in seconds at the dataset's own fps (reference: 1 s)."""
    window_steps: int | None = Field(None, gt=0)
    """Alternative to window_seconds: a fixed number of steps whatever the fps."""
    idle_translation_cm: float = Field(1.0, ge=0)
    """A sample is idle when its translation is below this (L2, cm) ..."""
    idle_rotation_deg: float = Field(10.0, ge=0)
    """... and its rotation below this (L2, degrees). Idle samples are masked from the CE loss."""
    state_bins: int = Field(256, ge=2)
    """Number of bins over [-1, 1] for the state tokens in the prompt."""
    prompt_state: bool = True
    """State tokens in the robot-sample prompt (reference: yes). false: "Task: ...; Answer: " at training (the
    loader drops them from the rows' prompts), evaluation and serving, so the policy must find the object in
    the images rather than follow its own arm (docs/experiments.md measures both). VQA prompts keep theirs."""
    default_alignment: Literal["flip_x", "identity"] = "flip_x"
    """End-effector alignment A when an embodiment declares none (flip_x = 180 degrees about x)."""
    convention: Literal["exact", "reference"] = "exact"
    """exact: the motions the texts and chunks name (docs/language_actions.md); reference: what lihzha/lap computes
    (its rotation formulas, per-dataset flips, end-of-episode gripper, measured-pose chunks, LIBERO's own deltas,
    DROID's keep ranges after windowing), so its released checkpoints read and write the same words. Recorded in
    shards, statistics and checkpoints; a checkpoint's convention wins over params.yaml's at serving, evaluation
    and fine-tuning, which refuse a disagreeing params file."""

    @model_validator(mode="after")
    def _one_window(self) -> LanguageActionConfig:
        if (self.window_seconds is None) == (self.window_steps is None):
            raise FieldError("window_seconds", "set exactly one of window_seconds and window_steps")
        return self

    @field_validator("clause_order")
    @classmethod
    def _all_axes_once(cls, order: tuple[str, ...]) -> tuple[str, ...]:
        if sorted(order) != sorted(("x", "y", "z", "roll", "pitch", "yaw")):
            raise ValueError("must name each of x, y, z, roll, pitch, yaw exactly once")
        return order

    @field_validator("separator")
    @classmethod
    def _parsable_separator(cls, sep: str) -> str:
        if not sep.strip() or "\x00" in sep:
            raise ValueError("must contain a non-space character (clauses contain spaces) and no NUL")
        return sep

    def disagreements(self, given: LanguageActionConfig, *, only_set: bool) -> list[str]:
        """`<key> <self's value> ... <given's value>` for each key `given` holds another value of: every key, or
        with only_set the keys `given` sets explicitly (a params file that leaves a key out takes self's)."""
        keys = given.model_fields_set if only_set else type(self).model_fields
        mine, theirs = self.model_dump(mode="json"), given.model_dump(mode="json")
        return [f"{k} {mine[k]!r} against {theirs[k]!r}" for k in type(self).model_fields if k in keys
                and mine[k] != theirs[k]]  # fmt: skip
