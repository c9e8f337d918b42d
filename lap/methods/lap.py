"""LAP: the VLM writes the language-action text of the chunk (cross-entropy), the flow expert writes the chunk,
knowledge insulation on."""

from __future__ import annotations

import numpy as np

from lap.language_action.config import LanguageActionConfig
from lap.language_action.targets import TargetFormat
from lap.language_action.text import parse_motion
from lap.methods.method import Method
from lap.types import LASample


class LapText(TargetFormat):
    """The language-action written when the shard was built (sample.target_text)."""

    name, kind = "lap", "text"

    def __init__(self, cfg: LanguageActionConfig | None = None) -> None:
        self.cfg = cfg or LanguageActionConfig()

    def target_text(self, sample: LASample) -> str:
        return sample.target_text

    def decode_text(self, text: str) -> np.ndarray:
        """[7] motion the text states (gripper NaN when the text has no gripper clause)."""
        t, r, g = parse_motion(text, cfg=self.cfg)
        return np.concatenate([t, r, [np.nan if g is None else g]])


METHOD = Method(
    name="lap",
    summary="language-action CE + expert + KI",
    vlm_target="text",
    answer_tokens=32,
    make_target=lambda inputs: LapText(inputs.lang),
    decodes_language_action=True,
)
