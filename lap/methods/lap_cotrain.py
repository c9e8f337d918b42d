"""LAP co-trained with VQA: LAP, plus the shards' VQA rows (VLM cross-entropy only, no flow loss)."""

from __future__ import annotations

import dataclasses

from lap.methods import lap

METHOD = dataclasses.replace(lap.METHOD, name="lap_cotrain", summary="lap plus VQA samples", vqa_rows=True)
