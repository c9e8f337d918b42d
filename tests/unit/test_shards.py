"""The stats and shards stages in process: mixture plan, conservation, shuffle, splits, stats, tokenizers, inspect."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from PIL import Image

from lap.cli import main as cli
from lap.config import DataConfig, LanguageActionConfig, SourceConfig
from lap.data.readers.standardize import iter_episodes
from lap.data.shards.build import bucket_of, build_shards, load_manifest
from lap.data.shards.mixture import plan_mixture
from lap.data.shards.samples import episode_chunks, episode_state
from lap.data.shards.stats import load_stats_manifest, run_stats
from lap.files import sha256_file
from lap.language_action import NormStats, normalize
from lap.methods.pi05_fast import FastTokens
from tests.helpers.shards import PARTS, WEIGHTS, cached_build, configs


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return cached_build(tmp_path_factory)


def _rows(out: Path, split: str, columns=("dataset", "episode_id", "t", "copy", "is_vqa", "key")) -> list[dict]:
    manifest = load_manifest(out / "shards")
    rows = []
    for record in manifest["splits"][split]["files"]:
        rows.extend(pq.read_table(out / "shards" / record["path"], columns=list(columns)).to_pylist())
    return rows


def _mixture(weights: dict[str, float], **kw) -> DataConfig:
    sources = tuple(SourceConfig(name=n, path=f"/nowhere/{n}", entry="sim", weight=w) for n, w in weights.items())
    return DataConfig(mixtures={"m": sources}, mixture="m", **kw)


# -- the mixture plan --------------------------------------------------------------------------------


def test_plan_copies_telescope_to_exact_row_counts():
    steps = {"a": 1000, "b": 3000, "c": 777}
    plans = plan_mixture(
        _mixture({"a": 1.0, "b": 2.0, "c": 0.5}, balance_weights=False), steps, num_samples=None, seed=3
    )
    assert max(p.rate for p in plans.values()) == 1.0  # as many rows as possible without repeating a step
    total = sum(p.rows for p in plans.values())
    for name, p in plans.items():
        cuts = [0, 13, 400, 401, steps[name]]  # any episode boundaries give the same total
        copies = np.concatenate([p.copies(lo, hi - lo) for lo, hi in zip(cuts, cuts[1:], strict=False)])
        assert copies.sum() == p.rows and set(np.unique(copies)) <= {0, 1}
        assert abs(p.rows / total - p.target) < 2 / total
    assert plans["a"].target == pytest.approx(1 / 3.5)


def test_plan_balances_by_size_and_repeats_when_asked():
    steps = {"a": 1000, "b": 3000}
    balanced = plan_mixture(_mixture({"a": 1.0, "b": 1.0}), steps, num_samples=None, seed=0)
    assert balanced["a"].target == pytest.approx(0.25) and balanced["a"].rate == balanced["b"].rate == 1.0
    big = plan_mixture(_mixture({"a": 1.0, "b": 1.0}, balance_weights=False), steps, num_samples=10_000, seed=0)
    assert big["a"].rate == 5.0 and big["a"].rows == 5000 and abs(big["b"].rows - 5000) <= 1
    assert set(big["b"].copies(0, 3000)) <= {1, 2}
    zero = plan_mixture(_mixture({"a": 1.0, "b": 0.0}), steps, num_samples=None, seed=0)
    assert zero["b"].rows == 0 and zero["a"].rows == 1000
    with pytest.raises(ValueError, match="source 'b' has weight 1 but no training steps"):
        plan_mixture(_mixture({"a": 1.0, "b": 1.0}), {"a": 10}, num_samples=None, seed=0)


def test_buckets_are_key_ranges():
    keys = np.sort(np.random.default_rng(0).integers(0, 2**64, 10_000, dtype=np.uint64))
    b = bucket_of(keys, 37)
    assert (np.diff(b) >= 0).all() and b.min() == 0 and b.max() == 36
    assert np.bincount(b).min() > 200  # about 270 each


# -- the built shards --------------------------------------------------------------------------------


def test_every_input_step_is_accounted_for(built):
    root, out, lengths = built
    manifest = load_manifest(out / "shards")
    by_source: dict[str, list[tuple[str, int, bool]]] = collections.defaultdict(list)
    for p in PARTS:
        for i, n in enumerate(lengths[str(root / p.source / f"{p.embodiment}__lift")]):
            by_source[p.source].append((f"{p.embodiment}__lift:{i}", n, p.held_out, i in p.corrupt))
    robot = {split: [r for r in _rows(out, split) if not r["is_vqa"]] for split in manifest["splits"]}
    for name, episodes in by_source.items():
        st = manifest["sources"][name]["steps"]
        assert st["seen"] == sum(n for _, n, _, _ in episodes)
        assert st["skipped"] == ({"invalid": sum(n for _, n, _, bad in episodes if bad)} if name == "c" else {})
        assert st["held_out"] == sum(n for _, n, held, _ in episodes if held)
        assert st["seen"] == sum(st["skipped"].values()) + st["held_out"] + st["val"] + st["train"]
        assert st["train"] == st["train_selected"] + st["excluded_by_mixture"]
        for split in ("train", "val", "eval/ur5e"):
            mine = [r for r in robot[split] if r["dataset"] == name]
            assert len(mine) == manifest["sources"][name]["rows"].get(split, 0)
            assert len({(r["episode_id"], r["t"], r["copy"]) for r in mine}) == len(mine)  # no duplicates
        val = {(r["episode_id"], r["t"]) for r in robot["val"] if r["dataset"] == name}
        assert len(val) == st["val"]  # every validation step once
        selected = {(r["episode_id"], r["t"]) for r in robot["train"] if r["dataset"] == name}
        assert len(selected) == st["train_selected"]
        assert not {e for e, _ in val} & {e for e, _ in selected}  # the split is by episode
    held = {(r["episode_id"], r["t"]) for r in robot["eval/ur5e"]}
    assert len(held) == sum(
        n for p in PARTS if p.held_out for n in lengths[str(root / p.source / f"{p.embodiment}__lift")]
    )
    for split, entry in manifest["splits"].items():
        rows = _rows(out, split)
        assert entry["rows"] == len(rows) and entry["vqa_rows"] == sum(r["is_vqa"] for r in rows)
        assert len({r["key"] for r in rows}) == len(rows)


def test_mixture_is_realized_within_one_percent(built):
    _, out, _ = built
    train = [r for r in _rows(out, "train") if not r["is_vqa"]]
    counts = collections.Counter(r["dataset"] for r in train)
    total = sum(WEIGHTS.values())
    for name, weight in WEIGHTS.items():
        assert abs(counts[name] / len(train) - weight / total) < 0.01
    manifest = load_manifest(out / "shards")
    assert {n: m["rows"] for n, m in manifest["mixture"].items()} == dict(counts)


def test_shuffle_mixes_episodes_like_a_uniform_permutation(built):
    _, out, _ = built
    rows = _rows(out, "train")
    episode = [f"{r['dataset']}/{r['episode_id']}" for r in rows]
    n = len(episode)
    sizes = np.array(list(collections.Counter(episode).values()))
    p = (sizes * (sizes - 1)).sum() / (n * (n - 1))  # P(two given positions share an episode)
    observed = sum(a == b for a, b in zip(episode, episode[1:], strict=False))
    expected, sigma = (n - 1) * p, np.sqrt((n - 1) * p * (1 - p))
    assert abs(observed - expected) < 4 * sigma, (observed, expected, sigma)
    # ... and no source drifts towards either end of the order.
    for name in WEIGHTS:
        pos = np.array([i for i, r in enumerate(rows) if r["dataset"] == name]) / (n - 1)
        assert abs(pos.mean() - 0.5) < 4 * np.sqrt(1 / 12 / len(pos))
    keys = [r["key"] for r in rows]
    assert keys == sorted(keys)


def test_files_checksums_and_row_groups_match_the_manifest(built):
    _, out, _ = built
    manifest = load_manifest(out / "shards")
    cfg = manifest["params"]["shards"]
    for entry in manifest["splits"].values():
        for record in entry["files"]:
            path = out / "shards" / record["path"]
            assert sha256_file(path) == record["sha256"] and path.stat().st_size == record["bytes"]
            meta = pq.ParquetFile(path).metadata
            assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [
                g[0] for g in record["row_groups"]
            ]
            assert all(g[0] == cfg["rows_per_group"] for g in record["row_groups"][:-1])
    assert not Path(cfg["out_dir"] + ".work").exists()  # the resume state is removed once done


def test_stats_match_exact_quantiles_and_ship_with_the_shards(built):
    root, out, _ = built
    data, _, _ = configs(root, out)
    manifest = load_stats_manifest(out / "stats", data)
    per = {}
    for name in WEIGHTS:
        eps = [
            e
            for e in iter_episodes(root / name, "sim", with_images=False, skip_policy=_lenient())
            if not e.metadata["held_out"]
        ]
        state = np.concatenate([episode_state(e) for e in eps])
        chunks = np.concatenate([episode_chunks(e, 16).reshape(-1, 7) for e in eps])
        per[name] = stats = NormStats.load(out / "stats" / f"{name}.json")
        for key, x in (("state", state), ("actions", chunks)):
            tol = stats[key].quantile_error + 1e-12
            assert (np.abs(stats[key].q01 - np.quantile(x, 0.01, axis=0)) <= tol).all()
            assert (np.abs(stats[key].q99 - np.quantile(x, 0.99, axis=0)) <= tol).all()
            assert stats[key].count == len(x)
    glob = NormStats.load(out / "shards" / "stats" / "global.json")
    np.testing.assert_array_equal(glob["state"].q01, np.min([s["state"].q01 for s in per.values()], 0))
    np.testing.assert_array_equal(glob["actions"].q99, np.max([s["actions"].q99 for s in per.values()], 0))
    assert (out / "shards" / "stats" / "held_out" / "ur5e.json").is_file() and "ur5e" in manifest["held_out"]
    row = pq.read_table(out / "shards" / "train" / "shard-00000.parquet").slice(0, 1).to_pylist()[0]
    np.testing.assert_allclose(
        row["state"], normalize(np.asarray(row["raw_state"], np.float64), glob["state"]), atol=1e-5
    )
    ep_rows = pq.read_table(out / "stats" / "episodes.parquet").to_pylist()
    assert not any(r["embodiment"] == "ur5e" and r["split"] != "eval/ur5e" for r in ep_rows)


def _lenient():
    from lap.data.readers.sources import SkipPolicy

    return SkipPolicy(skip_invalid=True, max_skip_fraction=1.0)


def test_tokenizers_are_fitted_on_training_data(built):
    _, out, _ = built
    fast = FastTokens.load(out / "shards" / "tokenizers" / "fast")
    row = pq.read_table(out / "shards" / "train" / "shard-00000.parquet", columns=["actions"]).slice(0, 5).to_pylist()
    for r in row:
        chunk = np.asarray(r["actions"], np.float64).reshape(16, 7)
        assert np.abs(fast.decode(fast.encode(chunk)) - chunk).max() <= fast.max_error + 1e-9
    from lap.model.tokenizer import load_tokenizer

    text = load_tokenizer(out / "shards" / "tokenizers" / "text")
    assert (text.vocab_size, text.num_reserved) == (2048, 128 + 512)
    prompt = pq.read_table(out / "shards" / "train" / "shard-00000.parquet", columns=["prompt"]).column(0)[0].as_py()
    assert text.decode(text.encode(prompt)) == prompt


def test_stale_stats_are_refused(built):
    root, out, _ = built
    data, _, _ = configs(root, out)
    with pytest.raises(ValueError, match="different `data` section"):
        load_stats_manifest(out / "stats", data.model_copy(update={"val_fraction": 0.3}))


def test_inspect_prints_summary_samples_and_writes_a_contact_sheet(built, tmp_path):
    _, out, _ = built
    png = tmp_path / "sheet.png"
    res = CliRunner().invoke(cli, ["shards", "inspect", str(out / "shards"), "-n", "3", "--png", str(png)])
    assert res.exit_code == 0, res.output
    assert "mixture (training rows):" in res.output and "target:" in res.output and "prompt: Task:" in res.output
    assert Image.open(png).size == (40 + 2 * 96, 3 * 96)
    bad = CliRunner().invoke(cli, ["shards", "inspect", str(tmp_path)])
    assert bad.exit_code == 2 and "manifest.json: missing" in bad.output
    assert json.loads((out / "shards_metrics.json").read_text())["rows_per_second"] > 0  # beside the output
    assert " rows/s)" in res.output


def test_stage_outputs_replace_their_own_files_only(built, tmp_path):
    root, _, _ = built
    data, stats, cfg = configs(root, tmp_path)
    old = tmp_path / "stats"
    old.mkdir()
    (old / "manifest.json").write_text("{}")
    (old / "dropped_source.json").write_text("{}")
    run_stats(data, stats)
    assert not (old / "dropped_source.json").exists() and (old / "global.json").is_file()
    assert not (tmp_path / "stats.partial").exists()
    (tmp_path / "shards").mkdir()
    (tmp_path / "shards" / "precious.txt").write_text("not ours")
    with pytest.raises(ValueError, match=r"refusing to clear the shards output directory: it holds \['precious.txt'\]"):
        build_shards(data, cfg, LanguageActionConfig())
    assert (tmp_path / "shards" / "precious.txt").is_file()


def test_a_resumed_build_removes_the_temporary_files_of_the_killed_run(tmp_path):
    from lap.config import ShardsConfig
    from lap.data.shards.build import _prepare_dirs
    from lap.files import atomic_write_json

    cfg = ShardsConfig(out_dir=str(tmp_path / "shards"))
    work = _prepare_dirs(cfg, "fp")
    (work / "blocks").mkdir()
    atomic_write_json(work / "blocks" / "b.json", {"done": True})
    # What kill -9 leaves mid-write: the manifest's and a marker's atomic_write_json files, a shard's .partial.
    stray = [tmp_path / "shards" / ".manifest.json.tmp-4242", work / "blocks" / ".b2.json.tmp-77"]
    stray.append(tmp_path / "shards" / "train" / ".shard-00000.parquet.partial")
    for path in stray:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"half")
    assert _prepare_dirs(cfg, "fp") == work  # same parameters: a resume
    assert not [p for p in stray if p.exists()]
    assert (work / "blocks" / "b.json").is_file() and (work / "fingerprint.json").is_file()


def test_reference_convention_is_recorded_and_stats_of_the_other_one_are_refused(built, tmp_path):
    root, out, _ = built
    data, stats, cfg = configs(root, tmp_path)
    with pytest.raises(ValueError, match="statistics of language_action.convention 'exact'"):
        load_stats_manifest(out / "stats", data, "reference")
    lang = LanguageActionConfig(convention="reference")
    assert run_stats(data, stats, convention="reference")["language_action_convention"] == "reference"
    manifest = build_shards(data, cfg, lang)
    assert manifest["language_action_convention"] == "reference"
    from lap.data.shards.samples import episode_motions
    from lap.language_action import motion_to_text, window_steps_for

    episodes = {e.episode_id: e for e in iter_episodes(root / "a", "sim")}
    rows = _rows(tmp_path, "train", ("dataset", "episode_id", "t", "frame", "target_text", "actions", "is_vqa"))
    checked = 0
    for row in rows:
        ep = episodes.get(row["episode_id"])
        if row["dataset"] != "a" or row["is_vqa"] or ep is None:
            continue
        motion = episode_motions(ep, window_steps_for(ep.fps, lang), row["frame"], "reference")[row["t"]]
        assert motion_to_text(motion[None], lang)[0] == row["target_text"]
        checked += 1
    assert checked > 10
    global_stats = NormStats.load(tmp_path / "stats" / "global.json")  # reference chunks: the measured poses
    ep = next(iter(episodes.values()))
    chunk = normalize(episode_chunks(ep, data.action_horizon, "reference"), global_stats["actions"])
    assert not np.allclose(chunk, normalize(episode_chunks(ep, data.action_horizon), global_stats["actions"]))
