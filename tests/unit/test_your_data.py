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
    # All 6 episodes to train on leaves none to validate: the error says which value works and where to set it.
    with pytest.raises(ValueError, match=r"6 episodes; fine-tuning on 6 .*at most 5, e.g. \[5\] in params.yaml"):
        make_mixture_finetune_shards(
            params, name, None, 6, seed=0, checkpoint=checkpoint, build_dir=built, out_dir=tmp_path / "six",
            rows_per_group=32, base=tmp_path,
        )  # fmt: skip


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


# -- issue 28, item 9: adding your data for fine-tuning reruns neither the stats, the shards nor pre-training --------


def _dvc(repo: Path, *args: str) -> str:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "dvc", *args], cwd=repo, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"dvc {' '.join(args)}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    return done.stdout


def test_stats_and_shards_track_the_pretraining_mixture_only(repo_root, tmp_path):
    """A real DVC on the repository's dvc.yaml and params.yaml: the stats and shards stages, recorded as done, stay
    up to date when a fine-tuning entry, its mixture and its dataset under data/raw are added (the guide's step 4),
    and go stale when a key the pre-training mixture reads changes."""
    import shutil
    import subprocess

    repo = tmp_path / "repo"
    for name in ("lap", "pipelines"):
        shutil.copytree(repo_root / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", "params.yaml"):
        shutil.copy(repo_root / name, repo / name)
    done = (
        "data/sim/panda__lift/meta/info.json",
        "data/raw/README",
        "outputs/fetch/manifest.json",
        "outputs/stats/global.json",
        "outputs/shards/manifest.json",
    )
    for out in done:  # the stages' inputs and outputs after a run (data/raw: the fetch stage's, empty)
        (repo / out).parent.mkdir(parents=True, exist_ok=True)
        (repo / out).write_text("{}\n")
    for timing in ("outputs/stats_metrics.json", "outputs/shards_metrics.json"):  # beside the outputs
        (repo / timing).write_text('{"seconds": 1.0}\n')
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    _dvc(repo, "init", "-q")
    _dvc(repo, "commit", "-f", "-q", "stats", "shards")
    assert json.loads(_dvc(repo, "status", "--json", "stats", "shards")) == {}
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["data"]["entries"]["arm6_demo"] = {"format": "lerobot", "embodiment": "arm6_follower"}
    params["data"]["mixtures"]["arm6_demo"] = [{"name": "arm6_demo", "path": "data/raw/arm6", "entry": "arm6_demo"}]
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (repo / "data/raw/arm6/meta").mkdir(parents=True)
    (repo / "data/raw/arm6/meta/info.json").write_text("{}\n")
    assert json.loads(_dvc(repo, "status", "--json", "stats", "shards")) == {}
    for key, value in (("split_seed", 1), ("mixture", "sim-tasks")):  # what the pre-training mixture reads
        changed = yaml.safe_load((repo / "params.yaml").read_text())
        changed["data"][key] = value
        (repo / "params.yaml").write_text(yaml.safe_dump(changed, sort_keys=False))
        assert set(json.loads(_dvc(repo, "status", "--json", "stats", "shards"))) == {"stats", "shards"}, key
        (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_rebuilt_unchanged_shard_set_is_byte_identical_output_and_timed_beside_it(tmp_path_factory, tmp_path):
    """The stats and shards stages run twice on the same inputs: each writes the same bytes to every file of its
    output (the manifests and the shards' copy of the statistics included: DVC hashes the directories); their
    wall times go to <out_dir>_metrics.json, which the summaries, `lap shards inspect` and the report's stage
    times read."""
    from lap.config import LanguageActionConfig
    from lap.data.shards.build import build_shards
    from lap.data.shards.report import inspect_shards
    from lap.data.shards.stats import run_stats, summary_lines
    from lap.eval.stages import stage_seconds
    from lap.files import timings_path
    from tests.helpers.shards import cached_build, configs, train_text_tokenizer

    root, _, _ = cached_build(tmp_path_factory)
    data, stats, cfg = configs(root, tmp_path)
    stats_out = Path(stats.out_dir)
    counted = run_stats(data, stats)
    stats_before = _tree(stats_out)
    first = build_shards(data, cfg, LanguageActionConfig(), text_tokenizer_trainer=train_text_tokenizer)
    before = _tree(tmp_path / "shards")
    timing = json.loads(timings_path(tmp_path / "shards").read_text())
    assert timings_path(tmp_path / "shards") == tmp_path / "shards_metrics.json"
    assert timing["seconds"] > 0 and timing["rows_per_second"] > 0 and first["seconds"] == timing["seconds"]
    assert not {"seconds", "rows_per_second"} & set(json.loads(before["manifest.json"]))
    assert "seconds" not in json.loads(stats_before["manifest.json"])
    assert json.loads(timings_path(stats_out).read_text())["seconds"] == counted["seconds"] > 0
    assert summary_lines(counted)[-1].endswith(f"; {counted['seconds']:.1f} s")
    run_stats(data, stats)  # both stages rerun (e.g. after a code change), on the same inputs
    build_shards(data, cfg, LanguageActionConfig(), text_tokenizer_trainer=train_text_tokenizer)
    assert _tree(stats_out) == stats_before
    assert _tree(tmp_path / "shards") == before
    assert " rows/s)" in inspect_shards(tmp_path / "shards", num_samples=1, png=tmp_path / "sheet.png")
    params = Params.model_validate(
        {"shards": {"out_dir": str(tmp_path / "shards")}, "stats": {"out_dir": str(stats_out)}}
    )
    times = stage_seconds(params)
    assert times["shards"] == round(json.loads(timings_path(tmp_path / "shards").read_text())["seconds"], 1)
    assert times["stats"] == round(json.loads(timings_path(stats_out).read_text())["seconds"], 1)  # the rerun's


# -- issue 28, item 10: --suggest proposes the tool centre point and warns about travel no arm makes -----------------


def _flange_urdf(scale: float = 1.0) -> str:
    """The test arm with a flange body (the name --suggest picks) and two fingertip bodies 10 cm out on prismatic
    joints; `scale` multiplies every origin (1000: a model exported in millimetres)."""
    import re

    from tests.helpers.robot_models import arm6_urdf

    text = re.sub(r"<visual>.*?</visual>", "", arm6_urdf()).replace("tool0", "flange")
    tips = "".join(
        f'  <link name="{side}_fingertip"/>\n  <joint name="{side}_finger" type="prismatic"><parent link="flange"/>'
        f'<child link="{side}_fingertip"/><origin xyz="{y} 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>'
        '<limit lower="-0.04" upper="0.04" effort="10" velocity="1"/></joint>\n'
        for side, y in (("left", 0.04), ("right", -0.04))
    )
    text = text.replace("</robot>", tips + "</robot>")
    return re.sub(
        r'xyz="([-0-9. e]+)"(?=\s*rpy)',
        lambda m: 'xyz="' + " ".join(str(float(v) * scale) for v in m.group(1).split()) + '"',
        text,
    )


def test_suggest_proposes_the_fingertips_centre_instead_of_the_flange(layouts, tmp_path):
    root, paths = layouts
    model = tmp_path / "arm6_flange.urdf"
    model.write_text(_flange_urdf())
    proposal = suggest_entry(paths["arm6_demo"], name="arm6_demo", model=model)
    spec = proposal.fields["kinematics"]
    assert spec["ee_body"] == "flange"
    np.testing.assert_allclose(spec["tcp_offset"], [0.0, 0.0, 0.1], atol=1e-9)
    text = render(proposal, paths["arm6_demo"])
    assert "fingertip bodies 'left_fingertip', 'right_fingertip'" in text and "tcp_offset: [0.0, 0.0, 0.1]" in text
    assert "instead of the body 'flange'" in text and "flange is a guess" not in text
    assert any("6 of 6 sampled episodes standardize" in c for c in proposal.checks), proposal.checks
    assert not any(c.startswith("WARNING") for c in proposal.checks)
    # The proposed entry puts the end effector 10 cm out along the flange's z axis.
    entry = load_entries(yaml.safe_load(text), source="suggestion")["arm6_demo"]
    raw = lerobot_raw(LeRobotDataset(paths["arm6_demo"]), 0, videos=False)
    tcp = standardize_episode(entry, raw, with_images=False)
    flange = standardize_episode(
        entry.model_copy(update={"kinematics": entry.kinematics.model_copy(update={"tcp_offset": (0, 0, 0)})}),
        raw,
        with_images=False,
    )
    np.testing.assert_allclose(tcp.ee_pos, flange.ee_pos + flange.ee_rot @ np.array([0.0, 0.0, 0.1]), atol=1e-9)


def test_suggest_proposes_a_site_welded_to_the_flange(layouts, tmp_path):
    import mujoco

    root, paths = layouts
    urdf = tmp_path / "arm6_flange.urdf"
    urdf.write_text(_flange_urdf())
    spec = mujoco.MjSpec.from_file(str(urdf))
    spec.compiler.fusestatic = False  # keep the flange a body of its own
    spec.compiler.boundmass, spec.compiler.boundinertia = 1e-3, 1e-6
    spec.body("flange").add_site(name="pinch", pos=[0.0, 0.0, 0.12])
    spec.compile()
    model = tmp_path / "arm6_flange.xml"
    model.write_text(spec.to_xml())
    proposal = suggest_entry(paths["arm6_demo"], name="arm6_demo", model=model)
    kin = proposal.fields["kinematics"]
    assert kin.get("ee_site") == "pinch" and "ee_body" not in kin and "tcp_offset" not in kin, kin
    assert "site 'pinch', fixed 12.0 cm from 'flange'" in render(proposal, paths["arm6_demo"])


def test_suggest_warns_when_the_end_effector_moves_metres_per_second(layouts, tmp_path):
    root, paths = layouts
    model = tmp_path / "arm6_mm.urdf"
    model.write_text(_flange_urdf(scale=1000.0))  # a model in millimetres read as metres
    proposal = suggest_entry(paths["arm6_demo"], name="arm6_demo", model=model)
    warnings = [c for c in proposal.checks if c.startswith("WARNING")]
    assert len(warnings) == 1 and "m/s on average" in warnings[0] and "a unit or column error" in warnings[0]
    assert "WARNING: the end effector moves" in render(proposal, paths["arm6_demo"])
    assert any("more than 1.5 m/s" in d for d in proposal.decide)


def test_suggest_write_adds_the_entry_and_its_mixture_keeping_every_other_line(layouts, repo_root, tmp_path):
    import difflib

    from click.testing import CliRunner

    from lap.cli import main
    from lap.config import load_params

    root, paths = layouts
    params_file = tmp_path / "params.yaml"
    before = (repo_root / "params.yaml").read_text()
    params_file.write_text(before)
    args = ["inspect", str(paths["arm6_demo"]), "--suggest", "--model", str(root / "arm6.urdf"), "--name", "arm6_demo"]
    result = CliRunner().invoke(main, [*args, "--write", "--params", str(params_file)])
    assert result.exit_code == 0, result.output
    assert f"wrote data.entries.arm6_demo and data.mixtures.arm6_demo to {params_file}" in result.output
    after = params_file.read_text()
    diff = [d for d in difflib.ndiff(before.splitlines(), after.splitlines()) if d[:1] in "+-"]
    removed = [d for d in diff if d.startswith("- ")]
    assert len(removed) == 1 and removed[0].startswith("-   entries: {}  "), removed  # `{}` became a block
    assert "# your own standardization entries by name" in after.split("entries:", 1)[1].splitlines()[0]
    params = load_params(params_file)
    expected = load_entries(yaml.safe_load(result.output.split("\nwrote ")[0]), source="suggestion")["arm6_demo"]
    assert params.data.entries["arm6_demo"] == expected
    (source,) = params.data.mixtures["arm6_demo"]
    assert (source.path, source.entry, source.weight) == (str(paths["arm6_demo"]), "arm6_demo", 1.0)
    assert params.data.mixture == "sim"  # the pre-training mixture is left as it was
    again = CliRunner().invoke(main, [*args, "--write", "--params", str(params_file)])
    assert again.exit_code == 2 and f"{params_file}: data.entries.arm6_demo exists already" in again.output
    assert params_file.read_text() == after
    # A params file whose data section has no entries key yet gets one; the mixture goes first under mixtures.
    small = tmp_path / "small.yaml"
    small.write_text(
        "# mine\ndata:\n  mixture: sim   # pre-training\n  mixtures:\n    sim:\n"
        "      - {name: sim, path: data/sim, entry: sim}\n"
    )
    result = CliRunner().invoke(main, [*args[:-1], "mine", "--write", "--params", str(small)])
    assert result.exit_code == 0, result.output
    doc = yaml.safe_load(small.read_text())
    assert set(doc["data"]["entries"]) == {"mine"} and set(doc["data"]["mixtures"]) == {"sim", "mine"}
    assert small.read_text().startswith("# mine\ndata:\n  mixture: sim   # pre-training\n")
