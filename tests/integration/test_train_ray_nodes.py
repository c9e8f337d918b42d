"""Two Ray nodes on one machine (a head and a second raylet, each with one CPU and a resource of its own):
Ray Train places one FSDP2 worker on each, the second node is killed mid-run, a replacement node joins
(as an autoscaler would bring one), and the run resumes from its last checkpoint on the shared storage
path into the same MLflow run. ~1-3 min on a busy 2-core machine."""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from pathlib import Path

import pytest

from lap import tracking
from lap.train import checkpoint, driver
from lap.train.session import complete_checkpoints
from tests.helpers.train import make_params

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

NUM_STEPS = 12


@pytest.fixture
def cluster(monkeypatch):
    """Two nodes in a private Ray temp dir, torn down after the test.

    Cluster writes the head's address to <ray temp dir>/ray_current_cluster, where any other process's plain
    ray.init() would find it and connect: RAY_TMPDIR points that at a directory of this test's own (under /tmp:
    Unix socket paths stay short), removed at the end."""
    import ray
    from ray.cluster_utils import Cluster

    private = Path(tempfile.mkdtemp(prefix="lapnodes-", dir="/tmp"))
    monkeypatch.setenv("RAY_TMPDIR", str(private))
    head = {"num_cpus": 1, "resources": {"head_node": 1}, "temp_dir": str(private / "ray")}
    nodes = Cluster(initialize_head=True, head_node_args=head)
    try:
        assert (private / "ray" / "ray_current_cluster").is_file()  # the address went to the private dir
        nodes.add_node(num_cpus=1, resources={"second_node": 1})
        ray.init(address=nodes.address, configure_logging=False)
        yield nodes
    finally:
        ray.shutdown()
        nodes.shutdown()
        shutil.rmtree(private, ignore_errors=True)


def _train_workers() -> dict[str, str]:
    """actor id -> node id of the live Ray Train workers."""
    from ray.util.state import list_actors

    actors = list_actors(filters=[("state", "=", "ALIVE")], detail=True, raise_on_missing_output=False)
    return {a.actor_id: a.node_id for a in actors if "TrainWorker" in a.class_name}


def _kill_and_replace_the_second_node(cluster, run_dir: Path, trainer: threading.Thread) -> dict:
    """Once the run has a checkpoint: note where the workers run, kill the second node, add a fresh one.

    From the main thread: a node is a set of processes that Ray starts with fork, which must not happen
    from a thread while others hold locks (a child hung so); the training runs in a thread instead."""
    second = next(iter(cluster.worker_nodes))
    deadline = time.monotonic() + 900
    while not complete_checkpoints(run_dir) and trainer.is_alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    seen = {"placement": _train_workers(), "killed_node": second.node_id}
    seen["newest_before_kill"] = checkpoint.TrainerState.read(complete_checkpoints(run_dir)[-1]).step
    cluster.remove_node(second, allow_graceful=False)
    cluster.add_node(num_cpus=1, resources={"replacement_node": 1})
    return seen


def test_fsdp2_across_two_nodes_survives_losing_one(tmp_path, shards, cluster):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    pretrain = {
        "executor": "ray",
        "num_steps": NUM_STEPS,
        "checkpoint_every": 2,
        "parallel": {"strategy": "fsdp2"},
        "ray": {"num_workers": 2, "cpus_per_worker": 1.0, "max_failures": 2, "storage_path": str(tmp_path / "shared")},
    }
    job = driver.pretrain_job(
        make_params(tmp_path, shards, tracking_uri=uri, pretrain=pretrain), "lap", base_dir=tmp_path
    )
    outcome: dict = {}

    def train() -> None:
        try:
            outcome["manifest"] = driver.run(job, tmp_path / "manifest.json")
        except BaseException as exc:  # noqa: BLE001 (reported below)
            outcome["error"] = exc

    trainer = threading.Thread(target=train, daemon=True)
    trainer.start()
    seen = _kill_and_replace_the_second_node(cluster, job.run_dir, trainer)
    trainer.join(timeout=1200)
    assert not trainer.is_alive() and "error" not in outcome, outcome
    manifest = outcome["manifest"]

    # One worker on each node before the kill, one of them on the node that was killed.
    assert len(seen["placement"]) == 2 and len(set(seen["placement"].values())) == 2
    assert seen["killed_node"] in seen["placement"].values()
    assert seen["newest_before_kill"] < NUM_STEPS  # the node died mid-run

    final = checkpoint.TrainerState.read(Path(manifest["checkpoint"]))
    assert manifest["step"] == final.step == NUM_STEPS and (final.world_size, final.strategy) == (2, "fsdp2")
    assert Path(manifest["checkpoint"]).parent == job.run_dir  # on the shared storage path

    client = tracking.make_client(job.tracking, tmp_path)
    runs = client.search_runs([client.get_experiment_by_name("lap-pretrain").experiment_id])
    assert len(runs) == 1 and runs[0].info.run_id == manifest["mlflow_run_id"] and runs[0].info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(runs[0].info.run_id, "train/loss")]
    assert set(steps) == set(range(1, NUM_STEPS + 1))
    # Resumed from a checkpoint, not from scratch: only steps after the restored checkpoint were logged twice.
    repeated = {s for s in steps if steps.count(s) > 1}
    assert not repeated or min(repeated) > 2
