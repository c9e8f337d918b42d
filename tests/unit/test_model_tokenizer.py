"""Tokenizers: the trained byte-level BPE, published tokenizer.json / tokenizer.model, and token classes."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from lap.model import build_model
from lap.model.losses import TokenClasses
from lap.model.synthetic import synthetic_batch
from lap.model.tokenizer import load_tokenizer, train_tokenizer
from lap.types import Tokenizer

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

CORPUS = [
    "Task: pick up the red cup, predict the robot's action in the end-effector frame; State: 131 92 180 127; Answer: ",
    "move forward 3 cm, move down 12 cm, move left 1 cm, rotate clockwise 10 degrees, close gripper",
    "move back 2 cm, move up 5 cm, tilt left 20 degrees, open gripper",
    "Task: open the drawer, predict the robot's action in the robot base frame; State: 0 255 17 64; Answer: ",
    "move right 7 cm, tilt forward 30 degrees, rotate counterclockwise 40 degrees, open gripper",
] * 20


@pytest.fixture(scope="module")
def trained():
    return train_tokenizer(CORPUS, 2048, num_reserved=128 + 512)


def test_trained_tokenizer_follows_the_protocol(trained):
    assert isinstance(trained, Tokenizer)
    assert (trained.pad_id, trained.eos_id, trained.bos_id) == (0, 1, 2)
    text = "move forward 13 cm, rotate counterclockwise 120 degrees, close gripper"
    ids = trained.encode(text)
    assert trained.decode(ids) == text
    assert max(ids) < trained.vocab_size - trained.num_reserved
    assert trained.decode([trained.bos_id, *ids, trained.eos_id, trained.pad_id]) == text


def test_digits_are_single_tokens(trained):
    pieces = trained.pieces()
    for number in ("13", "120", "255", "7"):
        ids = trained.encode(f"move up {number} cm")
        digits = [pieces[i] for i in ids if any(c.isdigit() for c in pieces[i])]
        assert digits == list(number)


def test_without_digit_splitting_frequent_numbers_are_whole_tokens(tmp_path):
    whole = train_tokenizer(CORPUS, 2048, num_reserved=128 + 512, split_digits=False)
    pieces = whole.pieces()
    for number in ("131", "255", "12"):
        ids = whole.encode(f"State: {number} 0")
        numbers = [pieces[i] for i in ids if any(c.isdigit() for c in pieces[i])]
        assert len(numbers) == 2 and numbers[0].strip("Ġ ") == number, numbers  # one token per number
    text = "move forward 13 cm, rotate counterclockwise 120 degrees, close gripper"
    assert whole.decode(whole.encode(text)) == text
    whole.save(tmp_path)  # the pre-tokenizer travels with the saved tokenizer
    assert load_tokenizer(tmp_path).encode("State: 131 92") == whole.encode("State: 131 92")


def test_reserved_ids_are_never_produced_and_decode_to_nothing(trained):
    limit = trained.vocab_size - trained.num_reserved
    noisy = "".join(chr(c) for c in range(32, 600)) + " \u00e9\u4e2d\U0001f916 12345"
    assert max(trained.encode(noisy)) < limit
    fast = [trained.vocab_size - 1 - 128 - f for f in (0, 5, 511)]  # FAST ids, the reference's mapping
    assert all(limit <= i < trained.vocab_size for i in fast)
    assert trained.decode(fast) == ""


def test_save_and_load_round_trip(trained, tmp_path):
    trained.save(tmp_path)
    loaded = load_tokenizer(tmp_path)
    assert (loaded.vocab_size, loaded.num_reserved) == (trained.vocab_size, trained.num_reserved)
    assert loaded.encode(CORPUS[1]) == trained.encode(CORPUS[1])


def test_published_tokenizer_json_takes_vocab_size_from_config(tmp_path):
    from tokenizers import Tokenizer as HFTokenizer
    from tokenizers import models, pre_tokenizers

    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3, "move": 4, "up": 5, "\u2581": 6}
    tok = HFTokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.add_special_tokens(["<pad>", "<eos>", "<bos>", "<unk>"])
    tok.save(str(tmp_path / "tokenizer.json"))
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "paligemma", "text_config": {"vocab_size": 64}}))
    loaded = load_tokenizer(tmp_path, num_reserved=16)
    assert (loaded.vocab_size, loaded.bos_id, loaded.eos_id) == (64, 2, 1)
    assert loaded.encode("move up") == [4, 5]
    with pytest.raises(ValueError, match="num_reserved 64"):
        load_tokenizer(tmp_path, num_reserved=64)


def test_sentencepiece_model_loads(tmp_path):
    spm = pytest.importorskip("sentencepiece")
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(CORPUS),
        model_prefix=str(tmp_path / "tokenizer"),
        vocab_size=120,
        model_type="bpe",
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        minloglevel=2,
    )
    loaded = load_tokenizer(tmp_path, vocab_size=200, num_reserved=64)
    text = "move forward 3 cm, close gripper"
    assert (loaded.pad_id, loaded.eos_id, loaded.bos_id) == (0, 1, 2)
    assert loaded.decode(loaded.encode(text)) == text
    assert len(loaded.pieces()) == 200
    loaded.save(tmp_path / "copy")
    assert load_tokenizer(tmp_path / "copy").encode(text) == loaded.encode(text)


def test_missing_tokenizer_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no tokenizer.json or tokenizer.model"):
        load_tokenizer(tmp_path)


def test_attached_tokenizer_gives_number_and_direction_accuracy(trained):
    classes = TokenClasses.from_pieces(trained.pieces())
    pieces = trained.pieces()
    assert classes.number[trained.encode("7")[0]] and not classes.number[trained.encode("move")[0]]
    assert all(classes.direction[i] for i in trained.encode(" forward back clockwise"))
    model = build_model("tiny", "cpu", tokenizer=trained)
    batch = synthetic_batch(model.config)
    answer = trained.encode(" move forward 3 cm, close gripper")
    tokens = torch.tensor([[trained.bos_id, *trained.encode("Task: open"), *answer, trained.eos_id]] * 2)
    target = torch.zeros_like(tokens, dtype=torch.bool)
    target[:, -len(answer) - 1 :] = True
    batch = dataclasses.replace(batch, tokens=tokens, token_valid=tokens >= 0, target_mask=target)
    _, metrics = model.compute_loss(batch)
    assert all(torch.isfinite(metrics[k]) for k in ("number_token_accuracy", "direction_token_accuracy"))
    assert pieces[model.eos_id] == "<eos>"
    with pytest.raises(ValueError, match="vocab_size 2048 != model vocab_size 4096"):
        build_model("small", "meta", tokenizer=trained)
