"""The LAP policy adapter: the request goes through the training data path, cache on/off agree, options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lap.data.collate import Collator
from lap.language_action import normalize, state_tokens
from lap.methods.lap import LapText
from lap.serve.policy import serving_dtypes
from lap.serve.protocol import RequestError
from lap.serve.request import example_request, parse_request
from tests.helpers.serve import serve_config, tiny_policy

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


@pytest.fixture(scope="module")
def policy():
    return tiny_policy(serve_config())


def test_the_batch_is_the_loaders_collation_of_the_training_prompt(policy):
    req = example_request(policy.metadata, seed=0)
    req["frame_description"] = "end-effector frame"
    q = parse_request(req)
    batch = policy.to_batch(q)
    state_n = normalize(q.state, policy.norm["state"])
    task = "Task: pick up the red cube, predict the robot's action in the end-effector frame"
    prompt = f"{task}; State: {state_tokens(state_n)}; Answer: "
    assert policy.to_sample(q).prompt == prompt
    ids = batch.tokens[0][batch.token_valid[0]].tolist()
    assert ids == [policy.tokenizer.bos_id, *policy.tokenizer.encode(prompt)]  # BOS + prompt, no target
    # Padded to the next multiple of 16 past the prompt (an uncompiled server), never past max_token_len.
    assert not batch.target_mask.any() and batch.tokens.shape == (1, min(128, -(-len(ids) // 16) * 16))
    assert batch.images.shape == (1, 2, 64, 64, 3) and batch.image_valid.tolist() == [[True, True]]
    # The same sample collated by a training-side Collator gives the same tokens.
    training = Collator(policy.tokenizer, LapText(), max_token_len=policy.model.config.max_token_len)
    train_batch = training.collate([policy.to_sample(q)])
    n = len(ids)
    assert train_batch.tokens[0, :n].tolist() == ids


def test_a_policy_trained_without_state_tokens_is_served_without_them(policy):
    from lap.config import LanguageActionConfig
    from lap.serve.policy import LapPolicy

    lang = LanguageActionConfig(prompt_state=False)
    stateless = LapPolicy(policy.model, policy.tokenizer, policy.norm, cfg=serve_config(), lang=lang)
    q = parse_request(example_request(policy.metadata, seed=0))
    prompt = stateless.to_sample(q).prompt
    assert prompt == "Task: pick up the red cube, predict the robot's action in the robot base frame; Answer: "
    training = Collator(policy.tokenizer, LapText(), max_token_len=128, prompt_state=False)
    assert training.prompt(stateless.to_sample(q)) == prompt


def test_a_missing_wrist_image_is_an_invalid_view(policy):
    req = example_request(policy.metadata)
    del req["observation"]["left_wrist_0_rgb"]
    batch = policy.to_batch(parse_request(req))
    assert batch.image_valid.tolist() == [[True, False]] and not batch.images[0, 1].any()
    assert policy.infer(req)["actions"].shape == (16, 7)


def test_prefix_cache_on_and_off_give_the_same_chunk():
    on, off = tiny_policy(serve_config(use_cache=True)), tiny_policy(serve_config(use_cache=False))
    req = example_request(on.metadata, seed=1)
    np.testing.assert_allclose(on.infer(req)["actions"], off.infer(req)["actions"], rtol=0, atol=1e-5)


def test_batched_inference_matches_one_by_one(policy):
    reqs = [example_request(policy.metadata, seed=s) for s in range(3)]
    reqs.insert(1, {"prompt": "no observation"})
    out = policy.infer_batch(reqs)
    assert isinstance(out[1], RequestError) and "observation" in str(out[1])
    for req, got in zip([reqs[0], reqs[2], reqs[3]], [out[0], out[2], out[3]], strict=True):
        np.testing.assert_allclose(got["actions"], policy.infer(req)["actions"], rtol=0, atol=1e-5)
        assert got["policy_timing"]["batch_size"] == 3


def test_bfloat16_stays_close_to_float32():
    f32, bf16 = tiny_policy(serve_config(compute_dtype="float32")), tiny_policy(serve_config(compute_dtype="bfloat16"))
    assert bf16.metadata["compute_dtype"] == "bfloat16"
    req = example_request(f32.metadata, seed=2)
    a, b = f32.infer(req)["actions"], bf16.infer(req)["actions"]
    scale = np.abs(a).max()
    assert np.abs(a - b).max() < 0.1 * scale


def test_bfloat16_weights_stay_close_to_float32_and_imply_bf16_matmuls():
    f32 = tiny_policy(serve_config(compute_dtype="float32"))
    bf16 = tiny_policy(serve_config(weights_dtype="bfloat16"))  # what cuda's "auto" does, here on cpu
    assert {p.dtype for p in bf16.model.parameters()} == {torch.bfloat16}
    assert bf16.metadata["weights_dtype"] == "bfloat16" and bf16.metadata["compute_dtype"] == "bfloat16"
    assert f32.metadata["weights_dtype"] == "float32"
    req = example_request(f32.metadata, seed=2)
    a, b = f32.infer(req)["actions"], bf16.infer(req)["actions"]
    assert b.dtype == np.float32 and np.isfinite(b).all()
    assert np.abs(a - b).max() < 0.1 * np.abs(a).max()


def test_serving_dtypes_resolve_auto_per_device():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert serving_dtypes(serve_config(), cpu, "float32") == ("float32", "float32")
    assert serving_dtypes(serve_config(), cuda, "float32") == ("bfloat16", "bfloat16")
    assert serving_dtypes(serve_config(compute_dtype="float32"), cuda, "float32") == ("float32", "float32")
    assert serving_dtypes(serve_config(compute_dtype="bfloat16"), cpu, "float32") == ("bfloat16", "float32")
    assert serving_dtypes(serve_config(weights_dtype="bfloat16"), cpu, "float32") == ("bfloat16", "bfloat16")
    assert serving_dtypes(serve_config(weights_dtype="float32"), cuda, "float32") == ("bfloat16", "float32")
    with pytest.raises(ValueError, match="weights_dtype bfloat16 needs compute_dtype bfloat16"):
        serve_config(weights_dtype="bfloat16", compute_dtype="float32")


def test_decoded_text_is_returned_on_request_only_where_the_server_allows_it(policy):
    from lap.serve.policy import LapPolicy

    asked = {**example_request(policy.metadata), "decode_text": True}
    with pytest.raises(RequestError, match=r"decode_text: this server does not decode text on request \(serve"):
        policy.infer(asked)  # the default: a client cannot switch on the most expensive path
    assert "text" not in policy.infer({**asked, "decode_text": False})  # switching it off is always allowed
    allowing = LapPolicy(policy.model, policy.tokenizer, policy.norm, cfg=serve_config(allow_request_decode_text=True))
    out = allowing.infer(asked)
    assert isinstance(out["text"], str)
    assert ("text_motion" in out) != ("text_error" in out)  # random weights rarely write valid grammar
    assert "text" not in allowing.infer(example_request(policy.metadata))


def test_an_overlong_prompt_is_a_bad_request(policy):
    req = {**example_request(policy.metadata), "prompt": "pick " * 300}
    with pytest.raises(RequestError, match="prompt: .*exceed max_token_len 128"):
        policy.infer(req)


def test_decode_text_needs_a_language_action_variant(policy):
    from lap.serve.policy import LapPolicy

    model = policy.model
    for variant, cfg, match in (
        ("vla0", serve_config(decode_text=True), "decode_text needs a language-action variant"),
        ("pi0", serve_config(decode_text=True), "decode_text needs a language-action variant"),
    ):
        original = model.config
        model.config = original.model_copy(update={"variant": variant})
        try:
            with pytest.raises(ValueError, match=match):
                LapPolicy(model, policy.tokenizer, policy.norm, cfg=cfg)
        finally:
            model.config = original


def _vla0_policy():
    from lap.model import build_model, get_preset, train_tokenizer
    from lap.serve.policy import LapPolicy
    from lap.serve.untrained import NUM_RESERVED, example_norm_stats, example_texts

    cfg = get_preset("tiny").model_copy(update={"variant": "vla0", "action_horizon": 10, "max_token_len": 384})
    digits = [" ".join(str(i % 1001) for i in range(k, k + 70)) for k in range(0, 400, 7)]
    tokenizer = train_tokenizer(example_texts(seed=0) + digits, cfg.vocab_size, num_reserved=NUM_RESERVED)
    torch.manual_seed(0)
    model = build_model(cfg, "cpu", tokenizer=tokenizer).eval()
    return LapPolicy(model, tokenizer, example_norm_stats(), cfg=serve_config())


def test_vla0_chunks_are_its_decoded_answer_and_a_bad_answer_holds(monkeypatch):
    from lap.language_action import unnormalize
    from lap.methods.vla0 import Vla0Digits

    policy = _vla0_policy()
    req = example_request(policy.metadata, seed=0)
    q = parse_request(req)
    assert policy.to_sample(q).prompt == Vla0Digits().prompt(q.prompt)  # VLA-0's own prompt, no state tokens
    fmt = Vla0Digits()
    want = np.linspace(-0.9, 0.9, 70).reshape(10, 7)
    text = fmt.encode(want)
    answer = torch.tensor([[*policy.tokenizer.encode(text), policy.tokenizer.eos_id]])
    monkeypatch.setattr(policy.model, "generate", lambda batch, max_new_tokens: answer.expand(batch.batch_size, -1))
    out = policy.infer(req)
    expected = unnormalize(fmt.decode_text(text), policy.norm["actions"])
    assert out["text"] == text and "text_error" not in out and out["actions"].shape == (10, 7)
    np.testing.assert_allclose(out["actions"], expected, atol=1e-5)
    broken = torch.tensor([[*policy.tokenizer.encode("12 34 oops"), policy.tokenizer.eos_id]])
    monkeypatch.setattr(policy.model, "generate", lambda batch, max_new_tokens: broken)
    held = policy.infer(req)
    assert "expected 70 integers" in held["text_error"]
    assert not held["actions"][:, :6].any() and (held["actions"][:, 6] == np.float32(q.state[-1])).all()


def test_vla0_policy_runs_its_model_end_to_end():
    policy = _vla0_policy()
    out = policy.infer(example_request(policy.metadata, seed=0))
    assert out["actions"].shape == (10, 7) and np.isfinite(out["actions"]).all() and isinstance(out["text"], str)
