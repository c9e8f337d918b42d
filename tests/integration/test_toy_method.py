"""A method added in one module (here, registered by this test) trains through the driver, is evaluated offline
and is served: the registry is the only place that has to learn about it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lap.config import OfflineEvalConfig
from lap.eval.offline import evaluate_offline
from lap.methods import lap, registry
from lap.serve.client import PolicyClient
from lap.serve.policy import LapPolicy
from lap.serve.request import example_request
from lap.train import driver
from lap.train.checkpoint import load_policy
from tests.helpers.serve import running, serve_config
from tests.helpers.train import make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

TOY = dataclasses.replace(
    lap.METHOD,
    name="lap_light",
    summary="LAP with a lighter language loss (a test's method)",
    pretrain_overrides={"language_loss_weight": 0.3},
)


@pytest.fixture(scope="module")
def toy():
    registry.register(TOY)
    yield TOY
    registry.unregister(TOY.name)


@pytest.fixture(scope="module")
def trained(toy, shards, tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    params = make_params(root, shards)  # pretrain.model_overrides' default now carries the toy's lambda
    job = driver.pretrain_job(params, toy.name, base_dir=root)
    return driver.run(job, root / "outputs" / "lap_light-tiny.json")


def test_the_toy_method_trains_through_the_driver(trained, toy):
    assert trained["method"] == toy.name and trained["step"] == 4
    assert trained["run_key"].startswith("pretrain-lap_light-tiny-")
    assert np.isfinite(trained["metrics"]["train/loss"]) and trained["metrics"]["train/ce_loss"] > 0
    config = json.loads(load_policy(trained["checkpoint"]).config.model_dump_json())
    assert config["model"]["variant"] == toy.name and config["model"]["language_loss_weight"] == 0.3


def test_the_toy_method_is_evaluated_offline(trained, shards):
    policy = load_policy(trained["checkpoint"])
    cfg = OfflineEvalConfig(max_samples_per_split=8, batch_size=8, flow_steps=2, decode_samples=2, tsne_samples=4)
    result = evaluate_offline(policy, shards, cfg, policy.config.language_action, progress=False)
    assert result.groups and np.isfinite(result.seen["action_mse"]) and np.isfinite(result.seen["ce_loss"])


def test_the_toy_method_is_served(trained, toy):
    cfg = serve_config()
    policy = LapPolicy.from_checkpoint(trained["checkpoint"], cfg)
    request = example_request({"image_size": 80}, seed=0)
    with running(policy, cfg) as server, PolicyClient(server.url) as client:
        assert client.metadata["variant"] == toy.name
        served = client.infer(request)
    assert served["actions"].shape == (16, 7) and served["actions"].dtype == np.float32
    np.testing.assert_array_equal(served["actions"], policy.infer(request)["actions"])
