"""The streaming loader: exact resume, rank sharding, per-epoch order, collation per target format, augmentation."""

from __future__ import annotations

import gc
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from lap.config import LoaderConfig
from lap.data.augment import augment_batch, drop_wrist, make_generator
from lap.data.collate import FAST_OFFSET, Collator, collate_ray_batch
from lap.data.loader import LoaderState, ShardLoader
from lap.data.shard_files import load_manifest
from lap.methods.pi05_fast import FastTokens
from lap.methods.registry import make_target_format
from lap.methods.vla0 import Vla0Digits

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


@pytest.fixture(scope="module")
def tokenizer(shards):
    from lap.model.tokenizer import load_tokenizer

    return load_tokenizer(shards / "tokenizers" / "text")


def _collator(tokenizer, shards, variant="lap", max_len=96):
    return Collator(tokenizer, make_target_format(variant, shards_dir=shards), max_token_len=max_len)


def _take(loader, n):
    out = []
    for batch in loader:
        out.append((loader.state, batch))
        if len(out) == n:
            break
    return out


def _train_rows(shards, vqa=False):
    manifest = load_manifest(shards)
    rows = []
    for record in manifest["splits"]["train"]["files"]:
        rows += pq.read_table(shards / record["path"]).to_pylist()
    return [r for r in rows if vqa or not r["is_vqa"]]


def test_resume_gives_exactly_the_batches_of_an_uninterrupted_run(shards, tokenizer):
    cfg = LoaderConfig(batch_size=64)
    run = _take(ShardLoader(shards, _collator(tokenizer, shards), cfg), 12)  # crosses an epoch boundary
    assert run[-1][0].epoch == 1 and run[0][0] == LoaderState(0, 64)
    for cut in (5, 8):
        state = LoaderState.from_dict(run[cut - 1][0].to_dict())
        resumed = _take(ShardLoader(shards, _collator(tokenizer, shards), cfg, state=state), 12 - cut)
        for (s1, b1), (s2, b2) in zip(run[cut:], resumed, strict=True):
            assert s1 == s2
            for field in ("sample_key", "tokens", "images", "image_valid", "actions", "ce_weight"):
                assert torch.equal(getattr(b1, field), getattr(b2, field)), field
    workers = ShardLoader(
        shards, _collator(tokenizer, shards), cfg.model_copy(update={"num_workers": 2}), state=run[2][0]
    )
    for (_, b1), (_, b2) in zip(run[3:9], _take(workers, 6), strict=True):
        assert torch.equal(b1.sample_key, b2.sample_key) and torch.equal(b1.images, b2.images)


class _CollectingCollator(Collator):
    """Runs the garbage collector in every call, i.e. inside the loader's worker processes."""

    def __call__(self, rows, **kwargs):
        gc.collect()
        return super().__call__(rows, **kwargs)


class _Finalized:
    """Appends the pid of the process that frees it to a file."""

    def __init__(self, path):
        self.path, self.cycle = path, self

    def __del__(self):
        with open(self.path, "a") as f:
            f.write(f"{os.getpid()}\n")


@pytest.mark.timeout(120)  # without the fix a worker blocks forever
def test_workers_never_free_objects_they_inherited_from_the_parent(shards, tokenizer, tmp_path):
    """A forked worker that freed a PyAV decoder of the parent's deadlocked (its threads are not copied)."""
    freed = tmp_path / "freed_by"
    collator = _CollectingCollator(tokenizer, make_target_format("lap", shards_dir=shards), max_token_len=96)
    cfg = LoaderConfig(batch_size=16, augment=False, num_workers=2)
    gc.disable()  # keep the cycle alive until the loader forks, as a busy process would
    try:
        _Finalized(freed)  # garbage at once: only a collection frees it
        assert len(_take(ShardLoader(shards, collator, cfg), 4)) == 4
    finally:
        gc.enable()
    gc.collect()
    assert freed.read_text().split() == [str(os.getpid())]


def test_workers_batches_equal_in_process_ones_while_reusing_their_buffers(shards, tokenizer):
    """Workers decode into shared buffers (4 per worker here) that the batches use in place; consumed one at a
    time, 2 epochs reuse each buffer many times, and a slice kept from every batch keeps its buffer (and
    its pixels) until it is dropped."""
    cfg = LoaderConfig(batch_size=16, augment=False, vqa=True)
    fields = ("sample_key", "images", "image_valid", "tokens", "token_valid", "target_mask", "actions", "is_vqa")
    ours = list(ShardLoader(shards, _collator(tokenizer, shards), cfg, epochs=2, drop_last=False))
    loader = ShardLoader(
        shards, _collator(tokenizer, shards), cfg.model_copy(update={"num_workers": 2}), epochs=2, drop_last=False
    )
    count, kept = 0, []
    for b1, b2 in zip(ours, loader, strict=True):
        for field in fields:
            assert torch.equal(getattr(b1, field), getattr(b2, field)), field
        if count % 5 == 0:
            kept.append((count, b2.images[-1]))  # a view into the worker's buffer outlives its batch
        count += 1
    assert count == len(ours) > 4 * 3 and ours[-1].batch_size < 16  # a short last batch too
    for i, image in kept:
        assert torch.equal(image, ours[i].images[-1]), i


def test_a_consumer_that_keeps_every_batch_gets_them_all(shards, tokenizer):
    """list(loader) holds every buffer: the workers then send the pixels the slow way, never wait forever."""
    cfg = LoaderConfig(batch_size=16, augment=False)
    ours = list(ShardLoader(shards, _collator(tokenizer, shards), cfg, epochs=2, drop_last=False))
    theirs = list(ShardLoader(shards, _collator(tokenizer, shards), cfg.model_copy(update={"num_workers": 2}),
                              epochs=2, drop_last=False))  # fmt: skip
    assert len(theirs) == len(ours) > 2 * 4
    for b1, b2 in zip(ours, theirs, strict=True):
        assert torch.equal(b1.images, b2.images) and torch.equal(b1.tokens, b2.tokens)


def test_collating_into_a_used_buffer_blanks_missing_views(shards, tokenizer):
    rows = _train_rows(shards)[:3]
    rows[1] = rows[1] | {"image_wrist": None}
    collator = _collator(tokenizer, shards)
    fresh = collator(rows)
    used = np.full((4, *fresh.images.shape[1:]), 255, dtype=np.uint8)
    batch = collator(rows, images_out=used)
    assert torch.equal(batch.images, fresh.images) and torch.equal(batch.image_valid, fresh.image_valid)
    assert not batch.image_valid[1, 1] and int(batch.images[1, 1].max()) == 0


def test_ranks_read_disjoint_rows_that_cover_the_split(shards, tokenizer):
    cfg = LoaderConfig(batch_size=16, augment=False)
    everything = {int(np.uint64(r["key"]).view(np.int64)) for r in _train_rows(shards)}
    seen = []
    for rank in range(3):
        loader = ShardLoader(
            shards, _collator(tokenizer, shards), cfg, rank=rank, world_size=3, epochs=1, drop_last=False
        )
        seen.append([k for b in loader for k in b.sample_key.tolist()])
    assert sum(len(s) for s in seen) == len(everything) and set().union(*map(set, seen)) == everything
    steps = [
        len(list(ShardLoader(shards, _collator(tokenizer, shards), cfg, rank=r, world_size=3, epochs=1)))
        for r in range(3)
    ]
    assert len(set(steps)) == 1  # every rank takes the same number of steps ...
    assert 3 * 16 * steps[0] >= len(everything) - 3 * (32 + 16)  # ... losing at most a unit and a batch each


def test_order_depends_on_seed_and_epoch_only(shards, tokenizer):
    def keys(seed, epoch):
        cfg = LoaderConfig(batch_size=32, augment=False, seed=seed)
        loader = ShardLoader(shards, _collator(tokenizer, shards), cfg, state=LoaderState(epoch, 0), epochs=1)
        return [k for b in loader for k in b.sample_key.tolist()]

    assert keys(0, 0) == keys(0, 0)
    assert keys(0, 0) != keys(0, 1) and sorted(keys(0, 0)) != keys(0, 0)
    assert keys(0, 0) != keys(1, 0)


def test_lap_collation_tokens_masks_and_weights(shards, tokenizer):
    rows = _train_rows(shards)[:64]
    batch = _collator(tokenizer, shards)(rows)
    assert batch.tokens.shape == (64, 96) and batch.images.shape == (64, 2, 64, 64, 3)
    assert batch.image_valid.all() and (batch.flow_weight == 1).all()
    for b, row in enumerate(rows):
        ids = batch.tokens[b][batch.token_valid[b]].tolist()
        mask = batch.target_mask[b][batch.token_valid[b]].tolist()
        assert ids[0] == tokenizer.bos_id and ids[-1] == tokenizer.eos_id and mask[-1]
        assert tokenizer.decode([i for i, m in zip(ids, mask, strict=True) if not m]) == row["prompt"]
        assert tokenizer.decode([i for i, m in zip(ids, mask, strict=True) if m]) == row["target_text"]
        assert batch.ce_weight[b] == (0.0 if row["idle"] else 1.0)
        np.testing.assert_allclose(batch.actions[b].numpy().ravel(), row["actions"], atol=1e-7)
    assert any(r["idle"] for r in rows) and (batch.tokens[~batch.token_valid] == tokenizer.pad_id).all()


def test_prompts_without_state_tokens(shards, tokenizer):
    rows = _train_rows(shards)[:16]
    for fmt in (make_target_format("lap", shards_dir=shards), make_target_format("pi05_fast", shards_dir=shards)):
        with_state = Collator(tokenizer, fmt, max_token_len=96)(rows)
        without = Collator(tokenizer, fmt, max_token_len=96, prompt_state=False)(rows)
        for b in range(len(rows)):
            prompt = tokenizer.decode(without.tokens[b][without.token_valid[b] & ~without.target_mask[b]].tolist())
            assert "State:" not in prompt and prompt.startswith("Task: ") and prompt.endswith("; Answer: ")
            full = tokenizer.decode(
                with_state.tokens[b][with_state.token_valid[b] & ~with_state.target_mask[b]].tolist()
            )
            assert "State:" in full and full.split("; State:")[0] == prompt.split("; Answer:")[0]
            target = without.tokens[b][without.target_mask[b]].tolist()
            assert target == with_state.tokens[b][with_state.target_mask[b]].tolist()  # only the prompt differs


def test_fast_vla0_and_none_targets(shards, tokenizer):
    rows = _train_rows(shards)[:16]
    fast = make_target_format("pi05_fast", shards_dir=shards)
    batch = Collator(tokenizer, fast, max_token_len=96)(rows)
    top = tokenizer.vocab_size - 1 - FAST_OFFSET
    separator = tokenizer.encode("|")
    for b, row in enumerate(rows):
        target = batch.tokens[b][batch.target_mask[b]].tolist()[: -1 - len(separator)]
        assert all(tokenizer.vocab_size - tokenizer.num_reserved <= i <= top for i in target)
        chunk = np.asarray(row["actions"], np.float64).reshape(16, 7)
        assert np.abs(fast.decode([top - i for i in target]) - chunk).max() <= fast.max_error + 1e-6
        assert batch.ce_weight[b] == (0.0 if row["idle"] else 1.0)
    vla0 = Collator(tokenizer, make_target_format("vla0", shards_dir=shards), max_token_len=390)(rows)
    for b, row in enumerate(rows):
        text = tokenizer.decode(vla0.tokens[b][vla0.target_mask[b]].tolist())
        chunk = np.asarray(row["actions"], np.float64).reshape(16, 7)[:10]
        assert np.abs(Vla0Digits().decode_text(text) - chunk).max() <= 1e-3 + 1e-6
        prompt = tokenizer.decode(vla0.tokens[b][vla0.token_valid[b] & ~vla0.target_mask[b]].tolist())
        assert prompt.startswith("Analyze the input image") and "State:" not in prompt
    assert (vla0.ce_weight == 1).all()  # the digits describe the chunk, not the (idle) language-action
    short = Collator(tokenizer, make_target_format("vla0", shards_dir=shards, horizon=5), max_token_len=256)(rows)
    for b, row in enumerate(rows):  # the model's action_horizon: its first 5 steps, 35 integers
        text = tokenizer.decode(short.tokens[b][short.target_mask[b]].tolist())
        chunk = np.asarray(row["actions"], np.float64).reshape(16, 7)[:5]
        assert np.abs(Vla0Digits(horizon=5).decode_text(text) - chunk).max() <= 1e-3 + 1e-6
    none = Collator(tokenizer, make_target_format("pi0", shards_dir=shards), max_token_len=96)(rows)
    assert (none.ce_weight == 0).all() and not none.target_mask.any() and (none.flow_weight == 1).all()
    with pytest.raises(ValueError, match="reserved ids"):
        Collator(tokenizer, FastTokens(vocab_size=1024), max_token_len=96)


def test_vqa_rows_only_when_asked_and_never_augmented(shards, tokenizer):
    plain = LoaderConfig(batch_size=32)
    loader = ShardLoader(shards, _collator(tokenizer, shards), plain, epochs=1)
    assert not any(b.is_vqa.any() for b in loader)
    cfg = plain.model_copy(update={"vqa": True})
    augmented = next(iter(ShardLoader(shards, _collator(tokenizer, shards), cfg, epochs=1)))
    raw = next(iter(ShardLoader(shards, _collator(tokenizer, shards), cfg, epochs=1, augment=False)))
    vqa = raw.is_vqa
    assert vqa.any() and (~vqa).any() and (raw.flow_weight[vqa] == 0).all() and (raw.ce_weight[vqa] == 1).all()
    assert torch.equal(augmented.images[vqa], raw.images[vqa]) and raw.image_valid[vqa].all()
    assert not torch.equal(augmented.images[~vqa], raw.images[~vqa])


def test_truncation_is_counted_or_rejected(shards, tokenizer):
    rows = _train_rows(shards)[:8]
    collator = _collator(tokenizer, shards, max_len=20)
    batch = collator(rows)
    assert collator.num_truncated == 8 and batch.token_valid.all()
    assert not batch.target_mask.any() and (batch.ce_weight == 0).all()  # the whole target was cut
    strict = Collator(tokenizer, make_target_format("lap", shards_dir=shards), max_token_len=20, truncation="error")
    with pytest.raises(ValueError, match="tokens exceed max_token_len 20"):
        strict(rows)
    loader = ShardLoader(shards, _collator(tokenizer, shards, max_len=40), LoaderConfig(batch_size=16), epochs=1)
    batches = sum(1 for _ in loader)
    assert loader.num_truncated > 0 and batches > 0


def test_augmentation_is_seeded_and_wrist_dropout_follows_its_probabilities(shards, tokenizer):
    batch = _collator(tokenizer, shards)(_train_rows(shards)[:32])
    cfg = LoaderConfig()
    a = augment_batch(batch, cfg, make_generator("cpu", 7))
    b = augment_batch(batch, cfg, make_generator("cpu", 7))
    assert torch.equal(a.images, b.images) and not torch.equal(a.images, batch.images)
    assert a.images.dtype == torch.uint8 and a.images.shape == batch.images.shape
    robot = torch.ones(32, dtype=torch.bool)
    for keep, valid in ((0.0, False), (1.0, True)):
        drop = cfg.model_copy(update={"wrist_dropout_prob": 1.0, "keep_black_prob": keep})
        images, mask = drop_wrist(batch.images, batch.image_valid, robot, drop, make_generator("cpu", 0))
        assert (images[:, 1] == 0).all() and torch.equal(images[:, 0], batch.images[:, 0])
        assert (mask[:, 1] == valid).all() and mask[:, 0].all()
    few = cfg.model_copy(update={"keep_black_prob": 0.0})
    _, mask = drop_wrist(
        batch.images.repeat(40, 1, 1, 1, 1),
        batch.image_valid.repeat(40, 1),
        robot.repeat(40),
        few,
        make_generator("cpu", 1),
    )
    assert abs((~mask[:, 1]).float().mean().item() - 0.1) < 0.04


@pytest.mark.ray
def test_ray_data_batches_collate_like_the_loader(shards, tokenizer):
    ray = pytest.importorskip("ray")
    manifest = load_manifest(shards)
    path = str(shards / manifest["splits"]["train"]["files"][0]["path"])
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        ds = ray.data.read_parquet(path)
        batch = next(iter(ds.iter_batches(batch_size=16, batch_format="numpy")))
    finally:
        ray.shutdown()
    collator = _collator(tokenizer, shards)
    from_ray = collate_ray_batch(batch, collator)
    keys = [int(k) for k in batch["key"]]
    rows = {r["key"]: r for r in pq.read_table(path).to_pylist()}
    direct = collator([rows[k] for k in keys])
    for field in ("tokens", "target_mask", "images", "image_valid", "actions", "state", "ce_weight", "sample_key"):
        assert torch.equal(getattr(from_ray, field), getattr(direct, field)), field
