"""Parity with Hugging Face: tiny random PaliGemma and Gemma3 load through weights.py; logits agree to 1e-4."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from lap.model import build_model
from lap.model.weights import load_vlm_weights, model_config_from_hf
from lap.types import Batch
from tests.helpers.model import randomize

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

transformers = pytest.importorskip("transformers")

NUM_IMAGE_TOKENS, IMAGE_TOKEN, VOCAB = 16, 299, 300


def _paligemma():
    cfg = transformers.PaliGemmaConfig(
        text_config={
            "model_type": "gemma",
            "hidden_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 1,
            "head_dim": 16,
            "intermediate_size": 128,
            "vocab_size": VOCAB,
        },
        vision_config={
            "model_type": "siglip_vision_model",
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "image_size": 32,
            "patch_size": 8,
            "projection_dim": 64,
            "vision_use_head": False,
        },
        image_token_index=IMAGE_TOKEN,
        projection_dim=64,
    )
    return transformers.PaliGemmaForConditionalGeneration(cfg).eval()


def _gemma3():
    # Sliding window 6 bites inside the 28-token sequence; linear RoPE scaling and a query scalar
    # other than head_dim exercise every Gemma3-specific path.
    cfg = transformers.Gemma3Config(
        text_config={
            "hidden_size": 64,
            "num_hidden_layers": 3,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "intermediate_size": 128,
            "vocab_size": VOCAB,
            "sliding_window": 6,
            "query_pre_attn_scalar": 12,
            "layer_types": ["sliding_attention", "full_attention", "sliding_attention"],
            "rope_parameters": {
                "full_attention": {"rope_type": "linear", "factor": 8.0, "rope_theta": 1e6},
                "sliding_attention": {"rope_type": "default", "rope_theta": 1e4},
            },
        },
        vision_config={
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "image_size": 32,
            "patch_size": 4,
            "vision_use_head": False,
        },
        mm_tokens_per_image=NUM_IMAGE_TOKENS,
        image_token_index=IMAGE_TOKEN,
    )
    return transformers.Gemma3ForConditionalGeneration(cfg).eval()


def _batch(answer_from: int) -> Batch:
    gen = torch.Generator().manual_seed(1)
    tokens = torch.randint(3, IMAGE_TOKEN, (2, 12), generator=gen)
    tokens[:, 0] = 2
    return Batch(
        images=torch.randint(0, 256, (2, 1, 32, 32, 3), generator=gen, dtype=torch.uint8),
        image_valid=torch.ones(2, 1, dtype=torch.bool),
        tokens=tokens,
        token_valid=torch.ones(2, 12, dtype=torch.bool),
        target_mask=torch.arange(12)[None].expand(2, 12) >= answer_from,
        ce_weight=torch.ones(2),
        state=torch.zeros(2, 10),
        actions=torch.zeros(2, 16, 7),
        flow_weight=torch.zeros(2),
    )


def _hf_logits(hf, batch: Batch, token_type_ids: torch.Tensor, **kwargs) -> torch.Tensor:
    ids = torch.cat([torch.full((2, NUM_IMAGE_TOKENS), IMAGE_TOKEN), batch.tokens], dim=1)
    pixels = batch.images[:, 0].permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.no_grad():
        return hf(input_ids=ids, pixel_values=pixels, token_type_ids=token_type_ids, **kwargs).logits


def _ours(directory, variant: str = "lap"):
    cfg = model_config_from_hf(directory, num_views=1, variant=variant)
    model = build_model(cfg, "cpu")
    load_vlm_weights(model, directory)
    return model


@pytest.fixture(scope="module")
def paligemma_dir(tmp_path_factory):
    hf = _paligemma()
    randomize(hf)  # HF zero-initialises norms and Gemma3's projector
    path = tmp_path_factory.mktemp("paligemma")
    hf.save_pretrained(path)
    return path, hf


@pytest.fixture(scope="module")
def gemma3_dir(tmp_path_factory):
    hf = _gemma3()
    randomize(hf)  # HF zero-initialises norms and Gemma3's projector
    path = tmp_path_factory.mktemp("gemma3")
    hf.save_pretrained(path, max_shard_size="100KB")  # sharded, with model.safetensors.index.json
    return path, hf


def test_paligemma_logits_match_transformers(paligemma_dir):
    path, hf = paligemma_dir
    model = _ours(path)
    batch = _batch(answer_from=7)  # images + BOS + 6 prompt tokens bidirectional, 5 answer tokens causal
    with torch.no_grad():
        ours = model.logits(model.vlm_hidden(batch))
    prefix = torch.cat([torch.zeros(2, NUM_IMAGE_TOKENS, dtype=torch.long), batch.target_mask.long()], dim=1)
    positions = torch.arange(NUM_IMAGE_TOKENS + 12)[None].expand(2, -1)  # ours count from 0, HF's PaliGemma from 1
    theirs = _hf_logits(hf, batch, prefix, position_ids=positions)
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)


def test_gemma3_logits_match_transformers(gemma3_dir):
    path, hf = gemma3_dir
    assert (path / "model.safetensors.index.json").is_file()
    model = _ours(path)
    batch = _batch(answer_from=0)  # Gemma3 text is causal; images bidirectional among themselves
    with torch.no_grad():
        ours = model.logits(model.vlm_hidden(batch))
    image_type = torch.cat([torch.ones(2, NUM_IMAGE_TOKENS, dtype=torch.long), torch.zeros(2, 12, dtype=torch.long)], 1)
    torch.testing.assert_close(ours, _hf_logits(hf, batch, image_type), atol=1e-4, rtol=1e-4)


def test_published_key_layout_loads_the_same(paligemma_dir, tmp_path):
    path, _ = paligemma_dir
    tensors = load_file(path / "model.safetensors")
    renamed = {}
    for key, value in tensors.items():  # transformers 4 / hub layout
        key = key.replace("vision_tower.", "vision_tower.vision_model.", 1)
        renamed[key] = value
    renamed["language_model.lm_head.weight"] = tensors["language_model.model.embed_tokens.weight"].clone()
    save_file(renamed, tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    a, b = _ours(path), _ours(tmp_path)
    for (name, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters(), strict=True):
        if not name.startswith(("layers.0.expert", "layers.1.expert", "expert_norm", "action_head")):
            assert torch.equal(pa, pb), name


def test_bad_checkpoints_are_reported_key_by_key(paligemma_dir, tmp_path):
    path, _ = paligemma_dir
    tensors = load_file(path / "model.safetensors")
    del tensors["language_model.model.layers.1.mlp.up_proj.weight"]
    tensors["language_model.model.layers.1.extra.weight"] = torch.zeros(3)
    tensors["multi_modal_projector.linear.bias"] = torch.zeros(5)
    save_file(tensors, tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    model = build_model(model_config_from_hf(path, num_views=1), "cpu")
    with pytest.raises(ValueError) as info:
        load_vlm_weights(model, tmp_path)
    text = str(info.value)
    assert "1 unexpected" in text and "language_model.model.layers.1.extra.weight" in text
    assert "1 missing" in text and "layers.1.vlm.mlp.up_proj.weight" in text
    assert "1 mismatched" in text and "multi_modal_projector.linear.bias (5,)" in text


def test_architecture_mismatch_names_the_fields(paligemma_dir):
    path, _ = paligemma_dir
    cfg = model_config_from_hf(path, num_views=1)
    other = build_model(type(cfg).model_validate({**cfg.model_dump(), "vocab_size": 400}), "cpu")
    with pytest.raises(ValueError, match=r"vocab_size: checkpoint 300, model 400"):
        load_vlm_weights(other, path)
    meta = build_model(cfg, "meta")
    with pytest.raises(ValueError, match="meta device"):
        load_vlm_weights(meta, path)


def test_unsupported_configs_are_refused(paligemma_dir, tmp_path):
    path, _ = paligemma_dir
    hf = json.loads((path / "config.json").read_text())
    hf["text_config"]["final_logit_softcapping"] = 30.0
    (tmp_path / "config.json").write_text(json.dumps(hf))
    with pytest.raises(ValueError, match="final_logit_softcapping"):
        model_config_from_hf(tmp_path)
