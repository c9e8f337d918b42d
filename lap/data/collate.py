"""Collation of shard rows into a Batch: the views, the prompt and target tokens, and the loss weights.

`Collator`: JPEG decode to uint8 views [primary, wrist] (VQA: [frame t, frame t + 2.5 s]),
tokens = BOS + prompt + target + EOS right-padded to max_token_len, target_mask on target + EOS. The
target depends on the method (lap.methods.registry.make_target_format): LAP text, FAST ids mapped to
vocab_size - 1 - 128 - id and followed by "|", VLA-0 digits, or none. ce_weight is 0 for idle samples
(LAP and FAST targets; CE only, the flow loss still uses them) and without a target; flow_weight is
0 for VQA samples. Sequences longer than max_token_len are cut at the end and counted, or rejected.
`collate_ray_batch` gives Ray Data users (`ray.data.read_parquet`) the same batches.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from lap.data.rows import decode_jpeg, row_to_sample
from lap.language_action import TargetFormat, drop_state, state_tokens
from lap.methods.lap import LapText
from lap.methods.pi05_fast import FastTokens
from lap.types import Batch, LASample, Tokenizer

logger = logging.getLogger(__name__)


FAST_OFFSET = 128
"""FAST id i becomes vocab_size - 1 - FAST_OFFSET - i (the reference's convention)."""
TARGET_CACHE_SIZE = 65536
"""Distinct target texts whose ids a Collator keeps (then it starts over)."""


# --------------------------------------------------------------------------------------------------
# Targets and tokenization
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Tokens:
    ids: list[int]
    num_target: int  # the last num_target ids (target + EOS) are supervised
    has_target: bool


class Collator:
    """Rows of a shard (mappings column -> value) -> a Batch; counts truncated sequences."""

    def __init__(
        self,
        tokenizer: Tokenizer,
        target_format: TargetFormat,
        *,
        max_token_len: int,
        action_horizon: int | None = None,
        state_bins: int = 256,
        truncation: str = "count",
        pad_multiple: int | None = None,
        prompt_state: bool = True,
    ) -> None:
        if truncation not in ("count", "error"):
            raise ValueError(f"truncation: expected 'count' or 'error', got {truncation!r}")
        if isinstance(target_format, FastTokens) and target_format.vocab_size + FAST_OFFSET > tokenizer.num_reserved:
            raise ValueError(
                f"FAST vocab {target_format.vocab_size} + {FAST_OFFSET} does not fit the tokenizer's "
                f"{tokenizer.num_reserved} reserved ids"
            )
        self.tokenizer, self.target_format = tokenizer, target_format
        self.max_token_len, self.action_horizon = max_token_len, action_horizon
        self.state_bins, self.truncation, self.prompt_state = state_bins, truncation, prompt_state
        if pad_multiple is not None and pad_multiple < 1:
            raise ValueError(f"pad_multiple: expected a positive integer or None, got {pad_multiple}")
        self.pad_multiple = pad_multiple
        self._custom_prompt = type(target_format).prompt is not TargetFormat.prompt
        self._separator = tokenizer.encode("|")
        self._target_cache: dict[str, list[int]] = {}
        self.num_samples = 0
        self.num_truncated = 0

    def prompt(self, s: LASample) -> str:
        if s.is_vqa:
            return s.prompt
        if not self._custom_prompt:  # the LAP prompt, written when the shard was built
            return s.prompt if self.prompt_state else drop_state(s.prompt)
        tokens = state_tokens(s.state, self.state_bins) if self.prompt_state else None
        return self.target_format.prompt(s.instruction, s.frame, tokens)

    def target_ids(self, s: LASample) -> list[int] | None:
        fmt, tok = self.target_format, self.tokenizer
        if s.is_vqa or fmt.kind == "text":
            return self._encode_target(s.target_text if s.is_vqa else fmt.target_text(s))
        if fmt.kind == "ids":
            top = tok.vocab_size - 1 - FAST_OFFSET
            return [top - i for i in fmt.target_ids(np.clip(s.actions, -1.0, 1.0))] + self._separator
        return None

    def _encode_target(self, text: str) -> list[int]:
        # Language-actions are few distinct strings (whole cm, 10-degree steps): encode each once per process.
        ids = self._target_cache.get(text)
        if ids is None:
            if len(self._target_cache) >= TARGET_CACHE_SIZE:
                self._target_cache.clear()
            ids = self._target_cache[text] = self.tokenizer.encode(text)
        return list(ids)

    def tokenize(self, s: LASample) -> Tokens:
        prompt = [self.tokenizer.bos_id, *self.tokenizer.encode(self.prompt(s))]
        target = self.target_ids(s)
        if target is None:
            return Tokens(prompt, 0, False)
        return Tokens(prompt + target + [self.tokenizer.eos_id], len(target) + 1, True)

    def ce_weight(self, s: LASample, tokens: Tokens) -> float:
        if not tokens.has_target:
            return 0.0
        idle_masks = isinstance(self.target_format, (LapText, FastTokens))  # the reference's sample_mask
        return 0.0 if (s.idle and idle_masks and not s.is_vqa) else 1.0

    def _fit(self, tokens: Tokens, s: LASample) -> tuple[list[int], int]:
        ids, L = tokens.ids, self.max_token_len
        if len(ids) <= L:
            return ids, tokens.num_target
        if self.truncation == "error":
            raise ValueError(
                f"{s.dataset} episode {s.episode_id} t={s.t}: {len(ids)} tokens exceed max_token_len {L} "
                "(raise it or set loader.truncation: count)"
            )
        self.num_truncated += 1
        return ids[:L], max(0, tokens.num_target - (len(ids) - L))

    def padded_length(self, longest: int) -> int:
        """L of a batch whose longest sequence has `longest` tokens: max_token_len (fixed shapes, for compiled
        models), or the longest rounded up to a multiple of pad_multiple (padding is masked everywhere, so the
        outputs on real tokens are the same; the compute on padding is saved)."""
        if self.pad_multiple is None:
            return self.max_token_len
        return min(self.max_token_len, -(-longest // self.pad_multiple) * self.pad_multiple)

    def _images(self, samples: Sequence[LASample], out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """uint8 [B, 2, H, W, 3] views (into `out` when given: every entry is written) and bool [B, 2] valid."""
        views = []
        for s in samples:
            second = s.image_primary_2 if s.is_vqa else s.image_wrist
            views.append((s.image_primary, second))
        first = decode_jpeg(views[0][0])
        if out is None:
            images = np.zeros((len(samples), 2, *first.shape), dtype=np.uint8)
        elif out.shape[2:] != first.shape:
            raise ValueError(f"images of shape {first.shape}, but the shards' manifest says {out.shape[2:]}")
        else:
            images = out[: len(samples)]
        valid = np.zeros((len(samples), 2), dtype=bool)
        for b, pair in enumerate(views):
            for v, data in enumerate(pair):
                if data is None:
                    if out is not None:
                        images[b, v] = 0  # a reused buffer holds an earlier batch
                    continue
                image = first if (b, v) == (0, 0) else decode_jpeg(data)
                if image.shape != first.shape:
                    s = samples[b]
                    raise ValueError(
                        f"{s.dataset} episode {s.episode_id} t={s.t}: image {image.shape} != {first.shape}"
                    )
                images[b, v], valid[b, v] = image, True
        return images, valid

    def collate(
        self, samples: Sequence[LASample], keys: Sequence[int] | None = None, *, images_out: np.ndarray | None = None
    ) -> Batch:
        """A Batch of these samples (CPU tensors); `keys` are their shard row ids (provenance). With
        `images_out` (uint8 [>= B, 2, H, W, 3]) the pixels are decoded into it and Batch.images is a view of it."""
        if not samples:
            raise ValueError("collate: no samples")
        fitted = []
        for s in samples:
            tok = self.tokenize(s)
            fitted.append((tok, *self._fit(tok, s)))
        B, L = len(samples), self.padded_length(max(len(ids) for _, ids, _ in fitted))
        tokens = np.full((B, L), self.tokenizer.pad_id, dtype=np.int64)
        token_valid, target_mask = np.zeros((B, L), bool), np.zeros((B, L), bool)
        ce = np.zeros(B, np.float32)
        for b, (s, (tok, ids, num_target)) in enumerate(zip(samples, fitted, strict=True)):
            tokens[b, : len(ids)], token_valid[b, : len(ids)] = ids, True
            target_mask[b, len(ids) - num_target : len(ids)] = num_target > 0
            ce[b] = self.ce_weight(s, tok) if num_target > 0 else 0.0
        self.num_samples += B
        images, valid = self._images(samples, images_out)
        actions = np.stack([s.actions for s in samples]).astype(np.float32)
        if self.action_horizon is not None:
            if self.action_horizon > actions.shape[1]:
                raise ValueError(f"action_horizon {self.action_horizon} exceeds the shards' {actions.shape[1]}")
            actions = actions[:, : self.action_horizon]
        is_vqa = np.array([s.is_vqa for s in samples])
        return Batch(
            images=torch.from_numpy(images),
            image_valid=torch.from_numpy(valid),
            tokens=torch.from_numpy(tokens),
            token_valid=torch.from_numpy(token_valid),
            target_mask=torch.from_numpy(target_mask),
            ce_weight=torch.from_numpy(ce),
            state=torch.from_numpy(np.stack([s.state for s in samples]).astype(np.float32)),
            actions=torch.from_numpy(actions),
            flow_weight=torch.from_numpy((~is_vqa).astype(np.float32)),
            is_vqa=torch.from_numpy(is_vqa),
            sample_key=torch.from_numpy(_as_int64(keys, B)),
        )

    def __call__(self, rows: Sequence[Mapping[str, Any]], *, images_out: np.ndarray | None = None) -> Batch:
        """Shard rows (column -> value mappings, e.g. Table.to_pylist()) -> a Batch."""
        keys = [int(r["key"]) for r in rows if "key" in r] or None
        return self.collate([row_to_sample(r) for r in rows], keys, images_out=images_out)


def _as_int64(keys: Sequence[int] | None, n: int) -> np.ndarray:
    """uint64 row ids bit-cast to int64 (torch has no uint64); -1 where unknown."""
    if keys is None:
        return np.full(n, -1, dtype=np.int64)
    return np.asarray(keys, dtype=np.uint64).view(np.int64)


def collate_ray_batch(batch: Mapping[str, np.ndarray], collator: Collator) -> Batch:
    """A Ray Data batch (`iter_batches(batch_format="numpy")` over the shard files) -> the same Batch."""
    names = list(batch)
    n = len(batch[names[0]])
    rows = [{name: _plain(batch[name][i]) for name in names} for i in range(n)]
    return collator(rows)


def _plain(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) and value.dtype != object else value
