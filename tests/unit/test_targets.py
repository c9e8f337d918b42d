"""The methods' target formats (lap.methods): LAP text, VLA-0 digits, FAST tokens, none."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lap.methods.pi05_fast import FastTokens
from lap.methods.registry import make_target_format
from lap.methods.vla0 import Vla0Digits
from lap.types import LASample


def _sample(actions: np.ndarray, target_text: str = "move up 2 cm, open gripper") -> LASample:
    return LASample(
        dataset="sim", embodiment="panda", episode_id="ep0", t=3, fps=10.0, instruction="lift the cube",
        frame="base", prompt="", target_text=target_text, motion=np.zeros(7, np.float32),
        actions=actions.astype(np.float32), state=np.zeros(10, np.float32), raw_state=np.zeros(10, np.float32),
        idle=False, is_vqa=False, image_primary=b"", image_wrist=None,
    )  # fmt: skip


def _smooth_chunks(n: int, seed: int, horizon: int = 16) -> np.ndarray:
    """Normalized action chunks shaped like real ones: low-order polynomials in time plus a little noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    c = rng.normal(0, 0.4, (n, 1, 7)) + rng.normal(0, 0.6, (n, 1, 7)) * t + rng.normal(0, 0.4, (n, 1, 7)) * t**2
    return np.clip(c + rng.normal(0, 0.02, (n, horizon, 7)), -1, 1)


@pytest.fixture(scope="module")
def fast() -> FastTokens:
    return FastTokens().fit(_smooth_chunks(1500, seed=0))


# -- LAP and none ----------------------------------------------------------------------------------------


def test_lap_and_none():
    lap = make_target_format("lap")
    assert (lap.name, lap.kind) == ("lap", "text")
    assert lap.target_text(_sample(np.zeros((16, 7)))) == "move up 2 cm, open gripper"
    np.testing.assert_allclose(lap.decode_text("move up 2 cm, close gripper"), [0, 0, 0.02, 0, 0, 0, 0])
    assert lap.prompt("lift it", "base", "1 2").startswith(
        "Task: lift it, predict the robot's action in the robot base"
    )
    none = make_target_format("pi0")
    assert none.kind == "none" and "State: 3 4; Answer: " in none.prompt("x", "end_effector", "3 4")
    with pytest.raises(ValueError, match="'none' .* has no text target"):
        none.target_text(_sample(np.zeros((16, 7))))
    with pytest.raises(ValueError, match="'lap' .* has no token-id target"):
        lap.target_ids(np.zeros((16, 7)))
    with pytest.raises(ValueError, match="method: expected one of lap, pi05_fast, pi0, vla0, lap_cotrain, got 'rt2'"):
        make_target_format("rt2")


# -- VLA-0 -------------------------------------------------------------------------------------------------


def test_vla0_digits_hand_cases():
    v = make_target_format("vla0")
    chunk = np.zeros((10, 7))
    chunk[0, :4] = [-1.0, 1.0, 0.0015, 0.001]
    chunk[1, 0] = 3.0  # clipped to 1 as the reference does
    ints = v.encode(chunk).split()
    assert len(ints) == 70
    assert ints[:4] == ["0", "1000", "501", "500"]  # round((a + 1) / 2 * 1000): 500.75 -> 501, 500.4999 -> 500
    assert ints[4] == "500" and ints[7] == "1000"
    sample = _sample(np.concatenate([chunk, np.ones((6, 7))]))
    assert v.target_text(sample) == v.encode(sample.actions[:10])  # the first 10 of the sample's 16 steps
    np.testing.assert_allclose(v.decode_text(v.encode(chunk)), np.clip(chunk, -1, 1), atol=1e-3 + 1e-12)
    prompt = v.prompt("Pick up the cup.", "base", "1 2 3")
    assert (
        prompt.endswith("\nTask: Pick up the cup\n") and "70 integers (0-1000 each)" in prompt and "State" not in prompt
    )


def test_vla0_errors():
    v = Vla0Digits()
    with pytest.raises(ValueError, match="expected 70 integers, got 69"):
        v.decode_text(" ".join(["1"] * 69))
    with pytest.raises(ValueError, match=r"'1001' is not an integer in \[0, 1000\]"):
        v.decode_text(" ".join(["1"] * 69 + ["1001"]))
    with pytest.raises(ValueError, match=r"'x' is not an integer"):
        v.decode_text(" ".join(["1"] * 69 + ["x"]))
    with pytest.raises(ValueError, match="ep0/t=3 has a chunk of 4 steps, need 10"):
        v.target_text(_sample(np.zeros((4, 7))))
    with pytest.raises(ValueError, match=r"vla0 chunk: expected shape \[10, 7\]"):
        v.encode(np.zeros((10, 6)))


# -- FAST --------------------------------------------------------------------------------------------------


def test_fast_round_trip_on_held_out_chunks_within_the_bound(fast):
    held_out = _smooth_chunks(300, seed=1)
    assert fast.max_error == pytest.approx(0.5 * 4 / 10)
    worst, sq, num_tokens = 0.0, 0.0, 0
    for chunk in held_out:
        ids = fast.target_ids(chunk)
        assert all(0 <= i < fast.vocab_size for i in ids)
        err = fast.decode(ids, 16, 7) - chunk
        worst, sq, num_tokens = max(worst, np.abs(err).max()), sq + np.mean(err**2), num_tokens + len(ids)
    assert worst <= fast.max_error
    assert np.sqrt(sq / len(held_out)) <= 0.5 / fast.scale / np.sqrt(3) * 1.2  # uniform rounding: 0.5/scale/sqrt(3)
    assert num_tokens / len(held_out) < 16 * 7 / 3  # BPE compresses the 112 coefficients well


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), spiky=st.booleans())
def test_fast_bound_holds_for_any_normalized_chunk(fast, seed, spiky):
    rng = np.random.default_rng(seed)
    chunk = rng.uniform(-1, 1, (16, 7)) if spiky else _smooth_chunks(1, seed)[0]
    chunk[0, 0] = 1.0  # an extreme value: the alphabet still covers every coefficient
    out = fast.decode(fast.encode(chunk))
    assert np.abs(out - chunk).max() <= fast.max_error
    assert np.sqrt(np.mean((out - chunk) ** 2)) <= 0.5 / fast.scale


def test_fast_save_load_and_errors(fast, tmp_path):
    chunk = _smooth_chunks(1, seed=5)[0]
    fast.save(tmp_path / "tokenizers" / "fast")
    loaded = make_target_format("pi05_fast", shards_dir=tmp_path)  # the shards' tokenizers/fast
    assert loaded.encode(chunk) == fast.encode(chunk)
    np.testing.assert_array_equal(loaded.decode(fast.encode(chunk)), fast.decode(fast.encode(chunk)))
    with pytest.raises(ValueError, match="not trained"):
        FastTokens().encode(chunk)
    with pytest.raises(ValueError, match=r"expected normalized values in \[-1, 1\]"):
        fast.encode(chunk * 3)
    with pytest.raises(ValueError, match="is not in the vocabulary"):
        fast.decode([fast.vocab_size + 5])
    with pytest.raises(ValueError, match="decode to .* coefficients, expected 16 x 7"):
        fast.decode(fast.encode(chunk)[:-1])
    with pytest.raises(ValueError, match="missing fast.json"):
        FastTokens.load(tmp_path)
    with pytest.raises(ValueError, match="vocab_size 64 is smaller than the integer alphabet"):
        FastTokens(vocab_size=64)
