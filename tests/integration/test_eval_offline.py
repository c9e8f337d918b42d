"""The offline runner on real shards (built by the shards stage from generated sources) and a tiny model."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from lap.config import LanguageActionConfig, OfflineEvalConfig
from lap.data.collate import FAST_OFFSET
from lap.eval.offline import (
    Embeddings,
    evaluate_constant_chunk,
    evaluate_constant_text,
    evaluate_offline,
    offline_intervals,
    read_split,
)
from lap.language_action import NormStats
from lap.methods.pi05_fast import FastTokens
from lap.model import load_tokenizer
from lap.model.config import get_preset
from lap.model.vla import LapModel
from lap.types import Batch

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

LANG = LanguageActionConfig()
CFG = OfflineEvalConfig(max_samples_per_split=40, batch_size=16, flow_steps=2, decode_samples=6, tsne_samples=8)


@dataclasses.dataclass
class Bundle:
    model: Any
    tokenizer: Any
    norm_stats: NormStats
    fast_tokenizer: Any = None


class OracleModel(LapModel):
    """Returns the true chunk and writes the true answer: a perfect predictor through the real runner."""

    def sample_actions(self, batch: Batch, **_: Any) -> torch.Tensor:
        return batch.actions.float().clone()

    def generate(self, batch: Batch, *, max_new_tokens: int) -> torch.Tensor:
        answer = batch.target_mask & batch.token_valid
        rows = [batch.tokens[b][answer[b]] for b in range(batch.batch_size)]
        out = torch.full((len(rows), max(len(r) for r in rows)), self.pad_id, dtype=torch.long)
        for b, r in enumerate(rows):
            out[b, : len(r)] = r
        return out


class ZeroModel(LapModel):
    """Predicts the all-zero normalized chunk."""

    def sample_actions(self, batch: Batch, **_: Any) -> torch.Tensor:
        return torch.zeros_like(batch.actions, dtype=torch.float32)


def _bundle(shards, variant: str = "lap", cls: type = LapModel) -> Bundle:
    tok = load_tokenizer(shards / "tokenizers" / "text")
    cfg = get_preset("tiny").model_copy(update={"variant": variant, "vocab_size": tok.vocab_size})
    torch.manual_seed(0)
    with torch.device("cpu"):
        model = cls(cfg)
    model.attach_tokenizer(tok)
    fast = FastTokens.load(shards / "tokenizers" / "fast") if variant == "pi05_fast" else None
    return Bundle(model, tok, NormStats.load(shards / "stats" / "global.json"), fast)


def test_groups_cover_seen_and_unseen_and_are_deterministic(shards) -> None:
    bundle = _bundle(shards)
    first = evaluate_offline(bundle, shards, CFG, LANG, progress=False)
    second = evaluate_offline(bundle, shards, CFG, LANG, progress=False)
    assert first.to_dict() == second.to_dict()  # same noise, same times: the same numbers
    splits = {(g.split, g.embodiment) for g in first.groups}
    assert ("eval/ur5e", "ur5e") in splits and any(split == "val" for split, _ in splits)
    assert all(g.seen == (g.split == "val") for g in first.groups)
    for pooled in (first.seen, first.unseen):
        for name in ("flow_loss", "ce_loss", "token_accuracy", "action_l2", "translation_error_m", "decode_parsed"):
            assert pooled[name] is not None and np.isfinite(pooled[name]), name
    assert sum(g.num_samples for g in first.groups if g.seen) == CFG.max_samples_per_split
    assert set(first.skipped_vqa_rows) == {"val", "eval/ur5e"}
    emb = first.embeddings
    assert emb is not None and emb.vectors.shape[1] == bundle.model.config.vlm.width
    assert emb.seen.any() and (~emb.seen).any() and set(emb.embodiment[~emb.seen]) == {"ur5e"}


def test_perfect_predictor_scores_zero_error_and_exact_decoding(shards) -> None:
    result = evaluate_offline(_bundle(shards, cls=OracleModel), shards, CFG, LANG, progress=False)
    for pooled in (result.seen, result.unseen):
        for name in ("action_l2", "action_mse", "translation_error_m", "rotation_error_rad", "gripper_error"):
            assert pooled[name] == pytest.approx(0.0, abs=1e-6), name
        assert pooled["decode_parsed"] == 1.0 and pooled["decode_exact"] == 1.0
        assert pooled["decode_translation_error_m"] == pytest.approx(0.0, abs=1e-9)


def test_constant_predictor_scores_the_known_error(shards) -> None:
    result = evaluate_offline(_bundle(shards, cls=ZeroModel), shards, CFG, LANG, progress=False)
    samples, _ = read_split(shards, "eval/ur5e", CFG.max_samples_per_split)
    true = np.stack([s.actions for s in samples]).astype(np.float64)
    expected = np.linalg.norm(true, axis=-1).mean()  # |0 - a| per step, averaged over steps and samples
    assert result.unseen["action_l2"] == pytest.approx(expected, rel=1e-5)
    assert result.unseen["action_mse"] == pytest.approx((true**2).mean(), rel=1e-5)


def test_row_values_pair_with_the_yardsticks_and_give_intervals_over_episodes(shards) -> None:
    """The per-row values behind the intervals are the pooled metrics' rows, the yardsticks are scored on the same
    rows (decode: the same decoded rows), and a model that predicts the zero chunk differs from the zero-chunk
    yardstick by nothing, on every resample of episodes."""
    result = evaluate_offline(_bundle(shards, cls=ZeroModel), shards, CFG, LANG, progress=False)
    zero_chunk = np.zeros_like(read_split(shards, "val", 1)[0][0].actions)
    zero = evaluate_constant_chunk(zero_chunk, NormStats.load(shards / "stats" / "global.json"), shards, CFG)
    still = evaluate_constant_text("open gripper", shards, CFG, LANG)
    for which, pooled in (("seen", result.seen), ("unseen", result.unseen)):
        rows, groups = result.row_values[which], [g for g in result.groups if g.seen == (which == "seen")]
        assert rows.rows == zero.row_values[which].rows == still.row_values[which].rows
        assert len(rows.rows) == len(rows.episodes) == sum(g.num_samples for g in groups)
        assert rows.values["action_l2"].mean() == pytest.approx(pooled["action_l2"], rel=1e-9)
        decoded = np.isfinite(rows.values["decode_direction_accuracy"])
        assert decoded.sum() == sum(min(CFG.decode_samples, g.num_samples) for g in groups)
        assert np.array_equal(decoded, np.isfinite(still.row_values[which].values["decode_direction_accuracy"]))
    against = {"action_mse": {"zero_chunk": zero}, "decode_direction_accuracy": {"constant_text": still}}
    iv = offline_intervals(result, against, resamples=200, seed=0, confidence=0.9)
    assert (iv["confidence"], iv["resamples"], iv["unit"]) == (0.9, 200, "episode")
    mse = iv["unseen"]["action_mse"]
    assert mse["estimate"] == pytest.approx(result.unseen["action_mse"], rel=1e-9)
    assert mse["episodes"] == len(set(result.row_values["unseen"].episodes)) >= 2 and mse["low"] <= mse["high"]
    same = iv["differences"]["unseen"]["action_mse"]["zero_chunk"]
    assert max(abs(same[k]) for k in ("estimate", "low", "high")) < 1e-6
    assert set(iv["differences"]["unseen"]["decode_direction_accuracy"]) == {"constant_text"}
    with pytest.raises(ValueError, match="zero_chunk was scored on other rows than the method"):
        fewer = evaluate_constant_chunk(zero_chunk, NormStats.load(shards / "stats" / "global.json"), shards,
                                        CFG.model_copy(update={"max_samples_per_split": 20}))  # fmt: skip
        offline_intervals(result, {"action_mse": {"zero_chunk": fewer}}, resamples=200, seed=0, confidence=0.9)


@pytest.mark.parametrize("variant", ["pi0", "pi05_fast"])
def test_baselines_report_what_they_have(shards, variant: str, tmp_path) -> None:
    bundle = _bundle(shards, variant)
    result = evaluate_offline(bundle, shards, CFG, LANG, progress=False)
    assert result.unseen["action_l2"] is not None and result.unseen["flow_loss"] is not None
    assert "decode_exact" not in result.unseen  # no language-action text to decode
    if variant == "pi0":
        assert "ce_loss" not in result.unseen and result.embeddings is None
    else:
        assert result.unseen["ce_loss"] is not None and result.embeddings is not None
        assert bundle.fast_tokenizer.vocab_size + FAST_OFFSET <= bundle.tokenizer.num_reserved
        path = result.embeddings.save(tmp_path / "emb.npz")
        again = Embeddings.load(path)
        np.testing.assert_array_equal(again.vectors, result.embeddings.vectors)
        np.testing.assert_array_equal(again.embodiment, result.embeddings.embodiment)


def test_vla0_is_scored_on_its_decoded_digits(shards) -> None:
    bundle = _bundle(shards, "vla0", OracleModel)
    bundle.model.config = bundle.model.config.model_copy(update={"action_horizon": 10, "max_token_len": 384})
    result = evaluate_offline(bundle, shards, CFG, LANG, progress=False)
    zero = evaluate_offline(_bundle(shards, cls=ZeroModel), shards, CFG, LANG, progress=False)
    for pooled, baseline in ((result.seen, zero.seen), (result.unseen, zero.unseen)):
        assert pooled["decode_parsed"] == 1.0  # every answer is its 70 integers
        # the digits quantize to 1/500 and clip to [-1, 1]: far closer than predicting the mean chunk
        assert pooled["action_l2"] < 0.25 * baseline["action_l2"]
        assert "flow_loss" not in pooled and pooled["ce_loss"] is not None
