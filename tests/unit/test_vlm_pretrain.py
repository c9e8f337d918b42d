"""The vlm_pretrain stage: its corpus, its metric, its checkpoint's load path, its config, and the VLM origin every
method's checkpoint records."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from lap.config import Params, VlmPretrainConfig, apply_profile, load_params
from lap.model import build_model
from lap.model.weights import load_vlm_weights, save_vlm_weights, vlm_key_map, vlm_origin
from lap.sim import vl_corpus
from lap.train import checkpoint, launcher
from lap.train.session import complete_checkpoints
from tests.helpers.train import make_job, make_params

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_corpus_is_deterministic_and_its_held_out_scenes_are_new():
    train = vl_corpus.make_scenes("train", 300, seed=3, max_objects=4)
    assert train == vl_corpus.make_scenes("train", 300, seed=3, max_objects=4)
    assert train != vl_corpus.make_scenes("train", 300, seed=4, max_objects=4)
    held = vl_corpus.make_scenes("held_out", 100, seed=3, max_objects=4)
    seen = {
        vl_corpus.layout(s) for s in vl_corpus.make_scenes("train", vl_corpus.TRAIN_REFERENCE, seed=3, max_objects=4)
    }
    assert not {vl_corpus.layout(s) for s in held} & seen
    qs = vl_corpus.make_questions(train, seed=3, split="train")
    assert qs == vl_corpus.make_questions(train, seed=3, split="train")
    assert len(qs) == 300 * len(vl_corpus.QUESTION_TYPES)
    assert all(1 <= len(s) <= 4 and len({c.colour for c in s}) == len(s) for s in train)


def test_answers_follow_the_scene_geometry():
    scene = (vl_corpus.Cube("red", "small", 0.1, -0.15), vl_corpus.Cube("blue", "large", -0.1, 0.05))
    qs = {q.kind: q for q in vl_corpus.questions(scene, 0, np.random.default_rng(0))}
    assert qs["count"].answer == "2"
    assert qs["left"].answer == "blue" and qs["forward"].answer == "red"
    assert vl_corpus.where_words(scene[0]) == "front right" and vl_corpus.where_words(scene[1]) == "back"
    assert vl_corpus.where_numbers(scene[0]) == "x 0.10 y -0.15"
    named = next(c for c in scene if c.colour in qs["size"].question)
    assert qs["size"].answer == named.size and qs["where_numbers"].answer == vl_corpus.where_numbers(named)


def test_rendering_is_deterministic_and_shows_the_cubes():
    scenes = vl_corpus.make_scenes("train", 3, seed=0, max_objects=4)
    a = vl_corpus.render_scenes(scenes, image_size=64, max_objects=4)
    b = vl_corpus.render_scenes(scenes, image_size=64, max_objects=4)
    empty = vl_corpus.render_scenes([()], image_size=64, max_objects=4)
    assert a.shape == (3, 64, 64, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert all(np.abs(img.astype(int) - empty[0]).sum() > 0 for img in a)  # every scene draws something


def test_exact_match_and_the_majority_yardstick_on_fixed_answers():
    mk = vl_corpus.Question
    train = [mk(0, "count", "q", "2"), mk(1, "count", "q", "2"), mk(2, "count", "q", "3"), mk(0, "size", "q", "small")]
    assert vl_corpus.majority_answers(train) == {"count": "2", "size": "small"}
    held = [
        mk(0, "count", "q", "2"),
        mk(1, "count", "q", "3"),
        mk(0, "size", "q", "large"),
        mk(1, "size", "q", "small"),
    ]
    acc = vl_corpus.exact_match(held, ["2", " 3 ", "small", "small"])
    assert acc == {"count": 1.0, "size": 0.5, "all": 0.75}
    with pytest.raises(ValueError, match="3 predictions for 4 questions"):
        vl_corpus.exact_match(held, ["2", "3", "x"])


def test_the_config_section_and_the_vlm_profile():
    assert VlmPretrainConfig().runs == ()
    assert VlmPretrainConfig.run_seed("seed12") == 12
    with pytest.raises(ValueError, match="expected seed<N>"):
        VlmPretrainConfig(runs=("tiny",))
    with pytest.raises(ValueError, match="vlm_pretrain.num_step"):
        Params.model_validate({"vlm_pretrain": {"num_step": 3}})
    params = load_params("params.yaml")
    assert params.vlm_pretrain.runs == () and params.pretrain.vlm_weights is None
    vlm = apply_profile(params, "vlm")
    run_dir = f"{vlm.vlm_pretrain.out_dir}/{vlm.vlm_pretrain.runs[0]}"
    assert vlm.vlm_pretrain.pretrain_dep == run_dir and vlm.pretrain.vlm_weights == f"{run_dir}/vlm"
    stages = yaml.safe_load(open("dvc.yaml"))["stages"]
    for name in ("pretrain", "pretrain_seeds", "pretrain_scaling"):  # the default's value adds no dep
        assert (
            "${vlm_pretrain.pretrain_dep}" in stages[name]["deps"]
            and params.vlm_pretrain.pretrain_dep in stages[name]["deps"]
        )


def _vlm_params(model, names):
    params = dict(model.named_parameters())
    return {name: params[name].detach().clone() for name in names}


def test_a_saved_vlm_loads_into_a_method_with_an_expert_and_a_different_one_fails(tmp_path):
    torch.manual_seed(1)
    vlm = build_model("tiny", "cpu", variant="vla0")
    save_vlm_weights(vlm, tmp_path / "vlm", {"run": "seed0"})
    torch.manual_seed(2)
    lap = build_model("tiny", "cpu", variant="lap")
    extras = {n for n, _ in lap.named_parameters() if n.startswith("projector.keypoint")}  # no HF key: "lap." ones
    names = {name for name, _ in vlm_key_map(lap.config).values()} | extras
    assert extras and load_vlm_weights(lap, tmp_path / "vlm")["tensors"] == len(names)
    want, got = _vlm_params(vlm, names), _vlm_params(lap, names)
    assert all(torch.equal(want[k], got[k]) for k in names)
    origin = vlm_origin(tmp_path / "vlm")
    assert origin["source"] == "lap-vlm-pretrain" and len(origin["sha256"]) == 64
    assert vlm_origin(None) == {"source": "random"}
    wider = build_model(lap.config.model_copy(update={"vocab_size": lap.config.vocab_size * 2}), "cpu")
    with pytest.raises(ValueError, match="vocab_size"):
        load_vlm_weights(wider, tmp_path / "vlm")


def test_the_stage_writes_a_checkpoint_every_method_starts_from_and_records(tmp_path, shards):
    from pipelines import vlm_pretrain

    tiny = {"num_train_scenes": 6, "num_held_out_scenes": 3, "num_steps": 2, "batch_size": 4, "num_threads": 1}
    params = make_params(tmp_path, shards, vlm_pretrain={"shards_dir": str(shards), "out_dir": "vlm_out", **tiny})
    metrics = vlm_pretrain.run(params, run_name="seed0", base=tmp_path)
    on_disk = json.loads((tmp_path / "vlm_out" / "metrics" / "seed0.json").read_text())
    assert on_disk["held_out/accuracy"].keys() == on_disk["held_out/majority_accuracy"].keys()
    assert set(vl_corpus.QUESTION_TYPES) | {"all"} == set(metrics["held_out/accuracy"])
    assert on_disk["num_held_out_questions"] == 3 * len(vl_corpus.QUESTION_TYPES)
    assert len((tmp_path / "vlm_out" / "seed0" / "held_out.jsonl").read_text().splitlines()) == 24
    vlm_dir = tmp_path / "vlm_out" / "seed0" / "vlm"

    job = make_job(tmp_path, shards, num_steps=1, vlm_weights=str(vlm_dir))
    assert job.vlm_origin == {"source": "lap-vlm-pretrain", "path": str(vlm_dir), "sha256": on_disk["vlm_sha256"]}
    assert make_job(tmp_path, shards, num_steps=1).vlm_origin == {"source": "random"}
    relative = make_job(tmp_path, shards, num_steps=1, vlm_weights="vlm_out/seed0/vlm")  # the vlm profile's form
    assert relative.train.vlm_weights == str(vlm_dir) and relative.vlm_origin == job.vlm_origin
    assert job.run_key != make_job(tmp_path, shards, num_steps=1).run_key  # another VLM, another run
    launcher.fit(job)
    (ckpt,) = complete_checkpoints(job.run_dir)
    assert checkpoint.read_config(ckpt).vlm_origin == job.vlm_origin  # the checkpoint names the VLM it started from


@pytest.mark.slow
def test_a_short_cpu_run_beats_the_majority_answer(tmp_path, shards):
    from pipelines import vlm_pretrain

    params = make_params(tmp_path, shards, vlm_pretrain={"shards_dir": str(shards), "out_dir": "out", "num_threads": 2})
    metrics = vlm_pretrain.run(params, run_name="seed0", base=tmp_path)
    assert metrics["held_out/accuracy"]["all"] > metrics["held_out/majority_accuracy"]["all"] + 0.02
