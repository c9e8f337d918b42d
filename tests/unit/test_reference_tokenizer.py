"""The PaliGemma SentencePiece path against the reference tokenizer's own ids (tests/fixtures/reference/tokenizer).

The reference's PaligemmaTokenizer.tokenize / FASTTokenizer.tokenize_fast ran on a small SentencePiece model
that the fixture generator trained; the same model loads here from a local file, as the published one does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lap.data.collate import Collator
from lap.data.rows import encode_jpeg
from lap.language_action import build_prompt, state_tokens
from lap.methods.lap import LapText
from lap.model.tokenizer import load_tokenizer
from lap.types import LASample

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "reference" / "tokenizer"
FRAMES = {"robot base frame": "base", "end-effector frame": "end_effector"}


@pytest.fixture(scope="module")
def doc() -> dict:
    return json.loads((FIXTURE / "reference_tokens.json").read_text())


@pytest.fixture(scope="module")
def tokenizer():  # noqa: ANN201
    return load_tokenizer(FIXTURE, num_reserved=0)


def _sample(instruction: str, frame: str, state: list[float], answer: str | None) -> LASample:
    prompt = build_prompt(instruction, frame, state_tokens(np.asarray(state)), convention="reference")
    return LASample(
        dataset="d", embodiment="e", episode_id="0", t=0, fps=10.0, instruction=instruction, frame=frame,
        prompt=prompt, target_text=answer or "", motion=np.zeros(7, np.float32), actions=np.zeros((16, 7), np.float32),
        state=np.asarray(state, np.float32), raw_state=np.zeros(10, np.float32), idle=False, is_vqa=False,
        image_primary=encode_jpeg(np.zeros((8, 8, 3), np.uint8), 90), image_wrist=None,
    )  # fmt: skip


def test_prompt_strings_equal_the_references(doc: dict) -> None:
    for case in doc["cases"]:
        frame = FRAMES[case["frame"]]
        ours = build_prompt(case["instruction"], frame, state_tokens(np.asarray(case["state"])), convention="reference")
        assert ours == case["prompt"]


def test_prompt_and_answer_ids_and_masks_equal_the_references(doc: dict, tokenizer) -> None:  # noqa: ANN001
    assert tokenizer.vocab_size == doc["vocab_size"] == 512
    assert (tokenizer.pad_id, tokenizer.eos_id, tokenizer.bos_id) == (0, 1, 2)
    collator = Collator(tokenizer, LapText(), max_token_len=doc["max_len"])
    for case in doc["cases"]:
        s = _sample(case["instruction"], FRAMES[case["frame"]], case["state"], case["answer"])
        if case["answer"] is None:  # inference: BOS + prompt, no answer
            ids = [tokenizer.bos_id, *tokenizer.encode(s.prompt)]
            n = len(ids)
            assert ids == case["tokens"][:n] and not any(case["tokens"][n:]) and sum(case["token_valid"]) == n
            continue
        batch = collator.collate([s])
        assert batch.tokens[0].tolist() == case["tokens"]
        assert batch.token_valid[0].tolist() == case["token_valid"]
        assert batch.target_mask[0].tolist() == case["answer_mask"]


def test_fast_ids_map_to_the_top_of_the_vocabulary_then_separator_and_eos(doc: dict, tokenizer) -> None:  # noqa: ANN001
    fast = doc["fast"]
    prompt = build_prompt(fast["instruction"], FRAMES[fast["frame"]], state_tokens(np.asarray(fast["state"])),
                          convention="reference")  # fmt: skip
    ids = [tokenizer.bos_id, *tokenizer.encode(prompt)]
    top = tokenizer.vocab_size - 1 - 128
    ids += [top - i for i in fast["fast_ids"]] + tokenizer.encode("|") + [tokenizer.eos_id]
    assert ids == fast["tokens"][: len(ids)] and not any(fast["tokens"][len(ids) :])
    answer = [False] * (len(ids) - len(fast["fast_ids"]) - len(tokenizer.encode("|")) - 1)
    assert fast["answer_mask"][: len(ids)] == answer + [True] * (len(ids) - len(answer))
