"""Sample building: chunks, windows, frame draws, prompts, idle flags, VQA items, images and the row format."""

from __future__ import annotations

import numpy as np
import pytest

from lap.config import LanguageActionConfig
from lap.data.rows import decode_jpeg, encode_jpeg, resize_and_encode, resize_with_pad, row_to_sample, samples_to_table
from lap.data.shards.samples import SampleSpec, episode_chunks, episode_samples, episode_state, row_unit
from lap.language_action import (
    FLIP_X,
    NormStats,
    RunningStats,
    euler_to_matrix,
    matmul33,
    motion_to_text,
    normalize,
    state_tokens,
    window_motion,
)
from lap.types import Episode

T, FPS = 50, 10.0


def _episode(*, wrist: bool = True, instructions: tuple[str, ...] = ()) -> Episode:
    """1 cm per step forward for 30 steps, then still; gripper closes at step 15; yawed 90 degrees."""
    t = np.arange(T)
    pos = np.stack([0.4 + 0.01 * np.minimum(t, 30), np.zeros(T), np.full(T, 0.3)], -1)
    rot = np.repeat(matmul33(euler_to_matrix(np.array([0.0, 0.0, np.pi / 2])), FLIP_X)[None], T, 0)
    frames = np.zeros((T, 24, 32, 3), np.uint8)
    frames[:, :, :, 0] = (t * 5)[:, None, None]  # a per-step red level identifies the frame
    return Episode(
        dataset="sim",
        episode_id="arm__lift:0",
        embodiment="arm",
        fps=FPS,
        instruction="pick up the cube.",
        ee_pos=pos,
        ee_rot=rot,
        gripper=np.where(t < 15, 1.0, 0.0),
        image_primary=frames,
        image_wrist=frames[:, ::-1].copy() if wrist else None,
        instructions=instructions,
    )


def _norm(ep: Episode) -> NormStats:
    state = RunningStats(10, name="state").update(episode_state(ep))
    actions = RunningStats(7, name="actions").update(episode_chunks(ep, 16).reshape(-1, 7))
    return NormStats.from_running({"state": state, "actions": actions})


def _spec(**kw) -> SampleSpec:
    base = dict(
        horizon=16,
        image_size=16,
        jpeg_quality=95,
        ee_frame_prob=0.5,
        ee_frame_needs_wrist=True,
        use_paraphrases=True,
        vqa_rate=0.0,
        vqa_wrist_prob=0.2,
        seed=0,
        lang=LanguageActionConfig(),
    )
    return SampleSpec(**{**base, **kw})


def test_rows_are_steps_times_copies_with_their_chunks_states_and_prompts():
    ep = _episode()
    norm = _norm(ep)
    copies = np.zeros(T, np.int64)
    copies[[0, 3, 40]] = [1, 2, 1]
    samples = episode_samples(ep, source="src", copies=copies, spec=_spec(), norm=norm)
    assert [(s.t, s.copy) for s in samples] == [(0, 0), (3, 0), (3, 1), (40, 0)]
    chunks = normalize(episode_chunks(ep, 16), norm["actions"])
    states = normalize(episode_state(ep), norm["state"])
    for s in samples:
        np.testing.assert_allclose(s.actions, chunks[s.t], atol=1e-6)
        np.testing.assert_allclose(s.state, states[s.t], atol=1e-6)
        np.testing.assert_allclose(s.raw_state, episode_state(ep)[s.t], atol=1e-6)
        frame_phrase = "end-effector frame" if s.frame == "end_effector" else "robot base frame"
        assert s.prompt == (
            f"Task: pick up the cube, predict the robot's action in the {frame_phrase}; "
            f"State: {state_tokens(states[s.t])}; Answer: "
        )
        assert (s.dataset, s.embodiment, s.episode_id, s.fps, s.is_vqa) == ("src", "arm", "arm__lift:0", FPS, False)


def test_window_is_one_second_and_the_text_follows_the_drawn_frame():
    ep = _episode()
    samples = episode_samples(ep, source="src", copies=np.ones(T, np.int64), spec=_spec(), norm=_norm(ep))
    base = window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, 10, "base")
    ee = window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, 10, "end_effector", alignment=ep.alignment)
    assert samples[0].frame == "base" and samples[0].target_text == "move forward 10 cm, open gripper"
    for s in samples:
        motion = ee[s.t] if s.frame == "end_effector" else base[s.t]
        np.testing.assert_allclose(s.motion, motion, atol=1e-6)
        assert s.target_text == motion_to_text(motion)
    ee_texts = [s.target_text for s in samples if s.frame == "end_effector" and s.t < 20]
    assert ee_texts and all(t.startswith("move right 10 cm") for t in ee_texts)  # yawed gripper: +x base is -y EE


def test_frame_draw_respects_probability_and_wrist_rule():
    ep, no_wrist = _episode(), _episode(wrist=False)
    ones = np.full(T, 20, np.int64)  # 1000 rows

    def draw(e: Episode, **kw) -> list[str]:
        return [s.frame for s in episode_samples(e, source="s", copies=ones, spec=_spec(**kw), norm=_norm(ep))]

    frames = draw(ep)
    assert abs(frames.count("end_effector") / len(frames) - 0.5) < 0.05
    assert set(draw(ep, ee_frame_prob=0.0)) == {"base"}
    assert set(draw(ep, ee_frame_prob=1.0)) == {"end_effector"}
    assert set(draw(no_wrist, ee_frame_prob=1.0)) == {"base"}  # the reference: no wrist camera, base frame
    assert set(draw(no_wrist, ee_frame_prob=1.0, ee_frame_needs_wrist=False)) == {"end_effector"}


def test_idle_flag_marks_windows_without_motion_clause():
    ep = _episode()
    samples = episode_samples(ep, source="s", copies=np.ones(T, np.int64), spec=_spec(), norm=_norm(ep))
    idle = {s.t for s in samples if s.idle}
    assert idle == set(range(30, T))  # still from step 30 on; the gripper clause alone is idle
    assert all(s.target_text == "close gripper" for s in samples if s.idle)


def test_draws_are_deterministic_and_paraphrases_are_used():
    ep = _episode(instructions=("grab the cube", "lift the cube"))
    run = lambda: episode_samples(ep, source="s", copies=np.full(T, 3, np.int64), spec=_spec(), norm=_norm(ep))  # noqa: E731
    first, second = run(), run()
    assert [(s.frame, s.instruction, s.image_primary) for s in first] == [
        (s.frame, s.instruction, s.image_primary) for s in second
    ]
    assert {s.instruction for s in first} == {"pick up the cube.", "grab the cube", "lift the cube"}
    other = episode_samples(ep, source="s", copies=np.full(T, 3, np.int64), spec=_spec(seed=1), norm=_norm(ep))
    assert [s.frame for s in other] != [s.frame for s in first]


def test_vqa_items_pair_frames_two_and_a_half_seconds_apart():
    ep = _episode()
    spec = _spec(vqa_rate=1.0, vqa_wrist_prob=0.0)
    samples = episode_samples(ep, source="s", copies=np.ones(T, np.int64), spec=spec, norm=_norm(ep))
    vqa = [s for s in samples if s.is_vqa]
    assert len(vqa) == T and not any(s.idle for s in vqa)
    for s in vqa:
        t2 = min(s.t + 25, T - 1)
        first, second = decode_jpeg(s.image_primary), decode_jpeg(s.image_primary_2)
        assert abs(int(first[8, 8, 0]) - 5 * s.t) <= 3 and abs(int(second[8, 8, 0]) - 5 * t2) <= 3
        assert s.image_wrist is None
        assert s.prompt.startswith("Task: ") and "; State: " in s.prompt and s.prompt.endswith("; Answer: ")
        frame = "base" if s.frame == "base" else "end_effector"
        motion = window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, 25, frame, alignment=ep.alignment)[s.t]
        assert s.target_text == motion_to_text(motion)
    wrist = episode_samples(
        ep, source="s", copies=np.ones(T, np.int64), spec=_spec(vqa_rate=1.0, vqa_wrist_prob=1.0), norm=_norm(ep)
    )
    s = next(s for s in wrist if s.is_vqa)
    assert s.image_primary == next(r for r in wrist if not r.is_vqa and r.t == s.t).image_wrist
    half = episode_samples(ep, source="s", copies=np.full(T, 10, np.int64), spec=_spec(vqa_rate=0.25), norm=_norm(ep))
    assert abs(sum(s.is_vqa for s in half) / (10 * T) - 0.25) < 0.05


@pytest.mark.parametrize("shape", [(96, 96), (256, 320), (180, 320), (224, 224), (48, 64), (300, 200), (7, 300)])
@pytest.mark.parametrize("quality", [75, 95])
def test_resize_and_encode_writes_the_bytes_of_resize_then_encode(shape, quality):
    """The shard builder's one-step path must not change a byte of the shards (their checksums are compared)."""
    rng = np.random.default_rng(sum(shape) + quality)
    smooth = np.linspace(0, 255, shape[1])[None, :, None] + np.linspace(0, 60, shape[0])[:, None, None]
    image = np.clip(smooth + rng.normal(0, 20, (*shape, 3)), 0, 255).astype(np.uint8)
    for size in (224, 64):
        assert resize_and_encode(image, size, quality) == encode_jpeg(resize_with_pad(image, size), quality)
    with pytest.raises(ValueError, match="expected uint8"):
        resize_and_encode(image[..., 0], 64, quality)


def test_resize_with_pad_keeps_aspect_and_centres():
    image = np.full((20, 40, 3), 200, np.uint8)
    out = resize_with_pad(image, 16)
    assert out.shape == (16, 16, 3)
    assert (out[:4] == 0).all() and (out[12:] == 0).all() and (out[4:12] == 200).all()
    assert resize_with_pad(np.zeros((16, 16, 3), np.uint8), 16).shape == (16, 16, 3)
    with pytest.raises(ValueError, match="expected uint8"):
        resize_with_pad(np.zeros((4, 4), np.uint8), 8)
    smooth = np.tile(np.linspace(0, 255, 32, dtype=np.uint8)[None, :, None], (32, 1, 3))
    assert np.abs(decode_jpeg(encode_jpeg(smooth, 95)).astype(int) - smooth).max() <= 4


def test_row_format_round_trips():
    ep = _episode()
    samples = episode_samples(ep, source="s", copies=np.ones(T, np.int64), spec=_spec(vqa_rate=0.3), norm=_norm(ep))
    keys = np.arange(len(samples), dtype=np.uint64) * np.uint64(2**60)
    table = samples_to_table(samples, keys, 16)
    assert table.num_rows == len(samples) and table.column("key").to_pylist() == keys.tolist()
    for s, row in zip(samples, table.to_pylist(), strict=True):
        back = row_to_sample(row, 16)
        for field in (
            "dataset",
            "episode_id",
            "t",
            "copy",
            "frame",
            "prompt",
            "target_text",
            "idle",
            "is_vqa",
            "image_primary",
            "image_wrist",
            "image_primary_2",
        ):
            assert getattr(back, field) == getattr(s, field)
        np.testing.assert_array_equal(back.actions, s.actions)
        np.testing.assert_array_equal(back.state, s.state)


def test_row_hash_is_uniform_and_purpose_separated():
    t = np.arange(20000)
    u = row_unit(123, t, np.zeros_like(t), 1)
    assert abs(u.mean() - 0.5) < 0.01 and 0 <= u.min() and u.max() < 1
    assert np.corrcoef(u, row_unit(123, t, np.zeros_like(t), 2))[0, 1] < 0.03
    np.testing.assert_array_equal(u, row_unit(123, t, np.zeros_like(t), 1))


def test_bad_copies_are_rejected():
    ep = _episode()
    with pytest.raises(ValueError, match=r"copies must be \[50\] non-negative"):
        episode_samples(ep, source="s", copies=np.ones(3, np.int64), spec=_spec(), norm=_norm(ep))
