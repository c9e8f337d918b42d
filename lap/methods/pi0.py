"""pi0: flow matching only; the VLM gets no cross-entropy and no knowledge insulation."""

from __future__ import annotations

from lap.language_action.targets import TargetFormat
from lap.methods.method import Method


class NoTarget(TargetFormat):
    """pi0: flow matching only; the prompt is still the LAP prompt (as the reference's pi0_replicated)."""

    name, kind = "none", "none"


METHOD = Method(
    name="pi0",
    summary="expert only",
    vlm_target="none",
    make_target=lambda inputs: NoTarget(),
    find_unused_parameters=True,  # the LM head gets no gradient
)
