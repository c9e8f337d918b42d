"""What a method is: the record each lap/methods/<name>.py declares, and what its target format is built from.

A consumer never tests a method's name; it asks the method (lap.methods.registry.get(name)) a question:
does the VLM get cross-entropy on answer tokens, is there a flow-matching action expert, is knowledge
insulation on by default, which target format and how many answer tokens, does the collator add VQA rows,
does DDP need find_unused_parameters, how the policy turns the model's output into a chunk.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lap.language_action.config import LanguageActionConfig
from lap.language_action.targets import TargetFormat
from lap.types import ACTION_DIM, Batch, Tokenizer


@dataclasses.dataclass(frozen=True, kw_only=True)
class TargetInputs:
    """What a method's target format may be built from."""

    shards_dir: str | Path | None = None
    """The shards whose tokenizers/fast a FAST format loads (None: an untrained FastTokens)."""
    lang: LanguageActionConfig | None = None
    """The shards' language_action settings (LAP text decoding, the VLA-0 prompt's convention)."""
    horizon: int = 10
    """Steps of the chunk a digit format writes (the model's action_horizon)."""
    dim: int = ACTION_DIM
    """Dimensions of one action."""
    fast: TargetFormat | None = None
    """A checkpoint's own FAST tokenizer, used instead of the shards' when the method's target is FAST ids."""


AnswerChunks = Callable[[Any, Tokenizer, Batch, TargetFormat], tuple[np.ndarray, dict[int, str]]]
"""(model, tokenizer, batch, answer format) -> (normalized chunks [B, A, D] with NaN rows where an answer
does not decode, {row: answer text})."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Method:
    """One method: its facts, each read by one consumer (named in the field's doc)."""

    name: str
    """The name params.yaml, the CLI, run keys and manifests use (ModelConfig.variant)."""
    summary: str
    """One line: what the method trains."""
    vlm_target: Literal["text", "ids", "none"]
    """What the VLM is supervised with: answer text, answer token ids, or nothing (no cross-entropy)."""
    make_target: Callable[[TargetInputs], TargetFormat]
    """The VLM target format the collator writes (lap.methods.registry.make_target_format)."""
    has_expert: bool = True
    """A flow-matching action expert is trained (and samples the served chunk)."""
    answer_tokens: int = 0
    """Supervised answer tokens per sample (EOS included) the memory plan (lap.train.plan) assumes when not
    given: a LAP language-action of 3-4 clauses and the gripper, FAST tokens of a 16 x 7 chunk, 70 VLA-0
    integers with their spaces; 0 exactly when the VLM gets no cross-entropy (checked)."""
    vqa_rows: bool = False
    """The loader keeps the shards' VQA rows (co-training; lap.train.inputs)."""
    find_unused_parameters: bool = False
    """DDP's default (lap.train.parallel): true where a parameter gets no gradient (pi0's unused LM head)."""
    decodes_language_action: bool = False
    """The VLM's answer is a language-action text the policy may decode (serve.decode_text)."""
    answer_chunks: AnswerChunks | None = None
    """How the policy turns the model's output into a chunk: None samples the flow expert; else the greedy
    answer decoded by the method's target format (VLA-0's digits)."""
    pretrain_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Model keys the pretrain stage sets for this method by default (pretrain.model_overrides)."""
    reference_overrides: Mapping[str, Any] | None = None
    """Model keys language_action.convention reference requires of this method (the reference's replica)."""

    def __post_init__(self) -> None:
        if (self.answer_tokens > 0) != self.has_ce:
            raise ValueError(
                f"method {self.name!r}: answer_tokens {self.answer_tokens} with vlm_target {self.vlm_target!r} "
                "(expected > 0 exactly when the VLM gets cross-entropy)"
            )

    @property
    def has_ce(self) -> bool:
        """The VLM is supervised with cross-entropy on answer tokens."""
        return self.vlm_target != "none"

    @property
    def insulate_by_default(self) -> bool:
        """Knowledge insulation when model.knowledge_insulation is unset (ModelConfig.insulate): on where the VLM
        has a cross-entropy to keep and an expert whose gradient could erode it (the paper's LAP and pi0.5)."""
        return self.has_ce and self.has_expert
