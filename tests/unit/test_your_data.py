"""Your own robot data without writing code: three LeRobot layouts (a joint-only 6-DoF arm with its URDF, a
Franka with a flat pose state, a bimanual 14-D state), `lap inspect --suggest` proposing their entries, the
entries declared in params.yaml, and a short fine-tuning run from nothing but those entries (the stages'
functions called directly; tests/e2e/test_your_data_pipeline.py runs the commands)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lap.config import Params, deep_merge
from lap.data.readers.kinematics import chain_for
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import SkipCounter, lerobot_raw
from lap.data.readers.standardize import EpisodeError, iter_episodes, standardize_episode
from lap.data.readers.suggest import render, suggest_entry
from lap.data.table import load_entries
from tests.helpers import layouts as L
from tests.helpers.train import FAST_TRAIN, built_shards, make_job

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

pytest.importorskip("mujoco")

MODELS = {"arm6_demo": "arm6.urdf", "franka_flat": None, "aloha_right": "aloha.urdf"}


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("layouts")
    return root, L.write_all(root)


def _params(root, paths, **sections) -> Params:
    """params.yaml with the user's entries and one mixture per dataset: what docs/your-data.md has you write."""
    data = {
        "entries": L.entries(root),
        "mixtures": {"sim": [{"name": "sim", "path": "data/sim", "entry": "sim"}]}
        | {name: [{"name": name, "path": str(path), "entry": name}] for name, path in paths.items()},
    }
    return Params.model_validate(deep_merge({"data": data}, sections))


def _suggested(root, path, name):
    model = root / MODELS[name] if MODELS[name] else None
    proposal = suggest_entry(path, name=name, model=model)
    return proposal, load_entries(yaml.safe_load(render(proposal, path)), source="suggestion")[name]


@pytest.mark.parametrize("name", sorted(MODELS))
def test_suggest_proposes_the_entry_a_user_would_write(layouts, name):
    root, paths = layouts
    proposal, entry = _suggested(root, paths[name], name)
    expected = load_entries(L.entries(root), source="fixture")[name]
    for field in ("format", "primary_image", "wrist_image", "other_images", "arm", "instruction_keys"):
        assert getattr(entry, field) == getattr(expected, field), field
    assert entry.pose == expected.pose and (entry.kinematics is None) == (expected.kinematics is None)
    if expected.kinematics is not None:
        for field in ("model", "keys", "columns", "unit", "ee_body", "joints"):
            assert getattr(entry.kinematics, field) == getattr(expected.kinematics, field), field
    for field in ("key", "index", "transform"):
        assert getattr(entry.gripper, field) == getattr(expected.gripper, field), field
        assert getattr(entry.gripper_state, field) == getattr(expected.gripper_state, field), field
    decide = "\n".join(proposal.decide)
    assert "base_axes" in decide and ("quat_layout" in decide) is False  # the franka's names say xyzw
    assert any("6 of 6 sampled episodes standardize" in c for c in proposal.checks), proposal.checks
    # The suggested entry reads the episodes as the hand-written one does (alignment aside: A is a guess).
    ds = LeRobotDataset(paths[name])
    raw = lerobot_raw(ds, 0, videos=False)
    ours = standardize_episode(entry, raw, with_images=False)
    theirs = standardize_episode(expected, raw, with_images=False)
    np.testing.assert_allclose(ours.ee_pos, theirs.ee_pos, atol=1e-9)
    np.testing.assert_allclose(ours.ee_rot, theirs.ee_rot, atol=1e-9)


def test_suggest_says_what_it_cannot_decide_without_a_model(layouts):
    root, paths = layouts
    proposal = suggest_entry(paths["arm6_demo"])
    text = render(proposal, paths["arm6_demo"])
    assert "kinematics.model: the dataset stores joint positions only" in text
    assert "model: PATH/TO/YOUR_ARM.urdf" in text and "unit: deg" in text and "values up to" in text
    from click.testing import CliRunner

    from lap.cli import main

    result = CliRunner().invoke(main, ["inspect", str(paths["franka_flat"]), "--suggest", "--name", "mine"])
    assert result.exit_code == 0, result.output
    assert "\nmine:\n  format: lerobot" in result.output and "rotation: quat" in result.output


def test_entries_in_params_read_each_layout(layouts):
    root, paths = layouts
    params = _params(root, paths)
    arm6 = params.data.entries["arm6_demo"]
    counter = SkipCounter()
    episodes = list(iter_episodes(paths["arm6_demo"], arm6, counter=counter, with_images=False))
    assert counter.episodes_kept == 6 and episodes[0].embodiment == "arm6"
    state = LeRobotDataset(paths["arm6_demo"]).episode(0, videos=False)["observation.state"]
    p, _ = chain_for(arm6.kinematics).forward(np.radians(state[:, :6].astype(np.float64)))
    np.testing.assert_allclose(episodes[0].ee_pos, p, atol=1e-9)
    assert set(np.unique(episodes[0].gripper)) == {0.0, 1.0}
    franka = next(iter_episodes(paths["franka_flat"], params.data.entries["franka_flat"], with_images=False))
    stored = LeRobotDataset(paths["franka_flat"]).episode(0, videos=False)["observation.state"]
    np.testing.assert_allclose(franka.ee_pos, stored[:, :3], atol=1e-6)
    np.testing.assert_allclose(franka.gripper_state, stored[:, 7] / 0.08, atol=1e-6)
    right = next(iter_episodes(paths["aloha_right"], params.data.entries["aloha_right"]))
    assert right.image_wrist is not None and len(right) == len(right.image_primary)
    # Without an arm the reader refuses the two-arm state, naming the fix.
    both = params.data.entries["aloha_right"].model_copy(update={"arm": None})
    with pytest.raises(EpisodeError, match=r"observation.state holds the columns of 2 arms .*set `arm: left`"):
        next(iter_episodes(paths["aloha_right"], both, with_images=False))


SHORT_EMA = {"start_step": 1, "decay": 0.5}
"""An EMA whose horizon (~2 steps) fits the 2 steps after its start in a 3-step run."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A pre-trained checkpoint: 3 steps of the tiny preset on the fixture shards."""
    from lap.train import launcher

    root = tmp_path_factory.mktemp("pretrained")
    return Path(
        launcher.fit(
            make_job(root, built_shards(tmp_path_factory), num_steps=3, checkpoint_every=3, ema=SHORT_EMA)
        ).checkpoint
    )


@pytest.mark.parametrize("name", sorted(MODELS))
def test_finetune_from_nothing_but_a_params_entry(layouts, checkpoint, tmp_path, name):
    from lap.data.shards.finetune import make_mixture_finetune_shards
    from lap.train import driver
    from lap.train.checkpoint import TOKENIZER
    from pipelines.finetune import finetune_job

    root, paths = layouts
    local = {"executor": "local", "progress": False}
    train = deep_merge(FAST_TRAIN, {"num_steps": 3, "ema": SHORT_EMA, "ray": {"storage_path": str(tmp_path / "runs")}})
    params = _params(
        root, paths, stats=local, shards={**local, "fast_fit_rows": 500}, tracking={"enabled": False},
        finetune=deep_merge(train, {"mixture": name, "num_episodes": [4], "data_dir": str(tmp_path / "ft")}),
    )  # fmt: skip
    built, ft = tmp_path / "ft" / name, tmp_path / "ft" / f"{name}-4"

    def shards():
        return make_mixture_finetune_shards(
            params,
            name,
            None,
            4,
            seed=params.finetune.episode_seed,
            checkpoint=checkpoint,
            build_dir=built,
            out_dir=ft,
            rows_per_group=32,
            base=tmp_path,
        )

    data = shards()
    info = data["finetune"]
    assert info["mixture"] == name and len(info["train_episodes"]) == 4 and len(info["val_episodes"]) == 2
    steps = sum(LeRobotDataset(paths[name]).episode_meta(i)["length"] for i in range(6))
    assert data["splits"]["train"]["rows"] + data["splits"]["val"]["rows"] == steps  # every step once
    # Normalized with the dataset's own statistics; tokenized with the pre-trained checkpoint's tokenizer.
    assert (ft / "stats/global.json").read_text() == (built / "stats/global.json").read_text()
    assert json.loads((built / "stats/manifest.json").read_text())["global"]["sources"] == [name]
    text = (ft / "tokenizers/text/tokenizer.json").read_bytes()
    assert text == (checkpoint / TOKENIZER / "tokenizer.json").read_bytes()
    job = finetune_job(params, checkpoint, params.data.entries[name].embodiment, 4, ft, tmp_path)
    manifest = driver.run(job, tmp_path / "out" / f"lap-{name}-4.json", extra=info)
    assert manifest["step"] == 3 and np.isfinite(manifest["metrics"]["train/loss"])
    assert shards() == data  # up to date: nothing rebuilt


def test_inspect_reads_a_params_entry_and_exports_an_episode_for_describe(layouts, tmp_path):
    from click.testing import CliRunner

    from lap.cli import main

    root, paths = layouts
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump({"data": {"entries": L.entries(root)}}))
    track = tmp_path / "episode.npz"
    args = ["inspect", str(paths["arm6_demo"]), "--entry", "arm6_demo", "--params", str(params_file), "--actions", "1"]
    result = CliRunner().invoke(main, [*args, "--export", str(track)])
    assert result.exit_code == 0, result.output
    assert "standardization entry: arm6_demo, end-effector pose from forward kinematics of" in result.output
    assert "end_effector t=0" in result.output and f"wrote episode arm6:0 to {track}" in result.output
    described = CliRunner().invoke(main, ["describe", str(track), "--frame", "end_effector"])
    assert described.exit_code == 0 and "10 fps, window 10 steps, frame end_effector" in described.output
    unknown = CliRunner().invoke(main, ["inspect", str(paths["arm6_demo"]), "--entry", "arm6_demo"])
    assert unknown.exit_code == 2 and "no standardization entry 'arm6_demo'" in unknown.output
