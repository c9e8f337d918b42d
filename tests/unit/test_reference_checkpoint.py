"""Released-checkpoint conversion: parity with the reference model code, the full LAP-3B tree, error reports.

Fixtures (tests/fixtures/reference/, written by scripts/make_reference_fixtures.py with the reference's own
JAX code): a tiny random-weight orbax checkpoint, the reference outputs on fixed inputs, the LAP-3B leaf table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lap.model import openpi_weights
from lap.model.vla import build_model
from lap.train import checkpoint
from lap.train.convert import convert
from lap.types import Batch

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "reference"
TINY = FIXTURES / "tiny_ckpt"
SP_MODEL = FIXTURES / "tokenizer" / "tokenizer.model"
ATOL = 1e-4


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dst = tmp_path_factory.mktemp("convert") / "tiny-lap"
    convert(TINY, dst, tokenizer=SP_MODEL, action_horizon=8, max_token_len=24)
    return dst


@pytest.fixture(scope="module")
def outputs() -> dict[str, np.ndarray]:
    with np.load(FIXTURES / "tiny_outputs.npz") as f:
        return {k: f[k] for k in f.files}


def _batch(f: dict[str, np.ndarray]) -> Batch:
    B = f["tokens"].shape[0]
    return Batch(
        images=torch.from_numpy(f["images"]),
        image_valid=torch.from_numpy(f["image_valid"]),
        tokens=torch.from_numpy(f["tokens"].astype(np.int64)),
        token_valid=torch.from_numpy(f["token_valid"]),
        target_mask=torch.from_numpy(f["answer_mask"]),
        ce_weight=torch.ones(B),
        state=torch.from_numpy(f["state"]),
        actions=torch.zeros(B, *f["x_t"].shape[1:]),
        flow_weight=torch.ones(B),
    )


def test_converted_tiny_checkpoint_equals_the_reference_outputs(converted: Path, outputs: dict) -> None:
    policy = checkpoint.load_policy(converted)
    model, batch = policy.model, _batch(outputs)
    assert policy.config.language_action.convention == "reference"
    with torch.no_grad():
        hidden = model.vlm_hidden(batch).numpy()
        logits = model.logits(torch.from_numpy(hidden)).numpy()[:, -outputs["tokens"].shape[1] :]
        velocity = model.velocity(batch, torch.from_numpy(outputs["x_t"]), torch.from_numpy(outputs["time"]))
        chunk = model.sample_actions(batch, num_steps=10, noise=torch.from_numpy(outputs["noise"]))
        greedy = model.generate(batch, max_new_tokens=outputs["greedy_tokens"].shape[1]).numpy()
    valid = outputs["prefix_valid"]  # padding rows are never read (their values differ by design)
    errors = {
        "prefix hidden": np.abs(hidden - outputs["prefix_hidden"])[valid].max(),
        "text logits": np.abs(logits - outputs["text_logits"])[outputs["token_valid"]].max(),
        "velocity": np.abs(velocity.numpy() - outputs["velocity"]).max(),
        "10-step chunk": np.abs(chunk.numpy() - outputs["sampled_chunk"]).max(),
    }
    assert all(e < ATOL for e in errors.values()), errors
    for row, ref in zip(greedy, outputs["greedy_tokens"], strict=True):  # up to and including the first EOS
        stop = int(np.argmax(ref == 1)) + 1 if (ref == 1).any() else len(ref)
        assert row[:stop].tolist() == ref[:stop].tolist()


def test_converted_checkpoint_carries_stats_tokenizer_and_provenance(converted: Path) -> None:
    policy = checkpoint.load_policy(converted)
    stats = json.loads((TINY / "assets" / "oxe" / "norm_stats.json").read_text())["norm_stats"]
    np.testing.assert_allclose(policy.norm_stats["actions"].q99, stats["actions"]["q99"])
    np.testing.assert_allclose(policy.norm_stats["state"].q01, stats["state_eef_pose"]["q01"])
    assert policy.tokenizer.vocab_size == policy.model.config.vocab_size == 512
    record = json.loads((converted / "conversion.json").read_text())
    assert record["num_leaves"] == 51 and record["asset"] == "oxe" and record["preset"] is None


def test_full_lap3b_leaf_table_maps_completely_onto_the_lap3b_preset() -> None:
    doc = json.loads((FIXTURES / "lap3b_leaves.json").read_text())
    shapes = openpi_weights.leaf_table_shapes(doc)
    cfg = openpi_weights.infer_config(shapes, action_horizon=16)
    assert cfg.preset == "lap-3b"
    model = build_model(cfg, device="meta")
    expected = {k: v.shape for k, v in model.state_dict().items()}
    leaves = {p: torch.empty(s, device="meta") for p, s in shapes.items()}
    state = openpi_weights.convert_leaves(leaves, cfg, expected)
    assert set(state) == set(expected)
    assert sum(t.numel() for t in state.values()) == doc["num_parameters"] == model.num_parameters() == 3_353_382_647


def test_unmapped_missing_and_mismatched_leaves_are_listed_together() -> None:
    shapes = openpi_weights.leaf_table_shapes(json.loads((FIXTURES / "lap3b_leaves.json").read_text()))
    cfg = openpi_weights.infer_config(shapes, action_horizon=16)
    expected = {k: v.shape for k, v in build_model(cfg, device="meta").state_dict().items()}
    leaves = {p: torch.empty(s, device="meta") for p, s in shapes.items()}
    del leaves[("time_mlp_out", "bias")]
    leaves[("PaliGemma", "llm", "extra", "w")] = torch.empty(3, device="meta")
    leaves[("action_out_proj", "kernel")] = torch.empty(1024, 8, device="meta")
    with pytest.raises(ValueError) as err:
        openpi_weights.convert_leaves(leaves, cfg, expected)
    text = str(err.value)
    assert "1 unmapped leaves" in text and "PaliGemma/llm/extra/w" in text
    assert "1 missing leaves" in text and "time_mlp_out/bias" in text
    assert "shape mismatches" in text and "action_head.action_out.weight (8, 1024), model has (7, 1024)" in text


def test_convert_refuses_a_non_empty_destination_and_a_missing_tokenizer(tmp_path: Path) -> None:
    (tmp_path / "dst").mkdir()
    (tmp_path / "dst" / "x").write_text("")
    with pytest.raises(ValueError, match="not empty"):
        convert(TINY, tmp_path / "dst", tokenizer=SP_MODEL)
    with pytest.raises(ValueError, match="--tokenizer"):
        convert(TINY, tmp_path / "other")


def test_consumers_take_the_checkpoints_convention_and_refuse_a_disagreeing_params_file(converted: Path) -> None:
    from lap.config import LanguageActionConfig, ServeConfig
    from lap.serve.policy import LapPolicy

    job = checkpoint.read_config(converted)
    taken = checkpoint.checkpoint_language_action(job, LanguageActionConfig(), what="x")  # key left out
    assert taken.convention == "reference"
    agreeing = LanguageActionConfig(convention="reference")
    assert checkpoint.checkpoint_language_action(job, agreeing, what="x").convention == "reference"
    with pytest.raises(ValueError, match="trained with language_action convention 'reference' against 'exact'"):
        checkpoint.checkpoint_language_action(job, LanguageActionConfig(convention="exact"), what="serving")
    exact = LanguageActionConfig(convention="exact")
    with pytest.raises(ValueError, match="serving"):
        LapPolicy.from_checkpoint(converted, ServeConfig(device="cpu"), params_lang=exact)
    policy = LapPolicy.from_checkpoint(converted, ServeConfig(device="cpu", warmup=False))
    assert policy.lang.convention == "reference"
