"""Ray Train V2 on a real local Ray instance: 2 CPU workers (0.5 CPU each) with DDP and FSDP2 over gloo,
job-level restore, DCP resharding, and a worker killed mid-run that finishes from its last checkpoint
with a single MLflow run. Each fit costs ~15-60 s on 2 cores, so these are marked slow."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lap import tracking
from lap.train import checkpoint, driver, launcher
from lap.train.session import checkpoint_name
from tests.helpers.train import make_params

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

TWO_WORKERS = {"executor": "ray", "ray": {"num_workers": 2, "cpus_per_worker": 0.5, "max_failures": 1}}


@pytest.fixture(scope="module", autouse=True)
def ray_instance():
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, configure_logging=False)
    yield
    ray.shutdown()


def _job(root: Path, shards: Path, strategy: str, *, tracking_uri: str | None = None, **train):
    pretrain = TWO_WORKERS | {"parallel": {"strategy": strategy}} | train
    params = make_params(root, shards, tracking_uri=tracking_uri, pretrain=pretrain)
    return driver.pretrain_job(params, "lap", base_dir=root)


def _ranks_wrote(ckpt: Path) -> set[str]:
    return {p.name for p in (ckpt / checkpoint.TRAIN_STATE).glob("*.distcp")}


def test_ddp_on_two_workers_and_job_level_restore(tmp_path, shards):
    job = _job(tmp_path, shards, "ddp")
    outcome = launcher.fit(job)
    ckpt = Path(outcome.checkpoint)
    state = checkpoint.TrainerState.read(ckpt)
    assert outcome.step == 4 and ckpt.name == checkpoint_name(4) and ckpt.parent == job.run_dir
    assert (state.world_size, state.strategy) == (2, "ddp") and len(state.rng) == 2
    assert _ranks_wrote(ckpt) == {"__0_0.distcp", "__1_0.distcp"}
    assert checkpoint.load_policy(ckpt).step == 4
    # The same RunConfig(name, storage_path) again, with more steps: Ray hands back step 4 and training goes on.
    longer = _job(tmp_path, shards, "ddp", num_steps=6).model_copy(update={"run_key": job.run_key})
    again = launcher.fit(longer)
    assert again.step == 6 and checkpoint.TrainerState.read(Path(again.checkpoint)).data_position != state.data_position


def test_fsdp2_on_two_workers_then_resharded_onto_one(tmp_path, shards):
    job = _job(tmp_path, shards, "fsdp2")
    outcome = launcher.fit(job)
    ckpt = Path(outcome.checkpoint)
    state = checkpoint.TrainerState.read(ckpt)
    assert outcome.step == 4 and (state.world_size, state.strategy) == (2, "fsdp2")
    assert _ranks_wrote(ckpt) == {"__0_0.distcp", "__1_0.distcp"}
    policy = checkpoint.load_policy(ckpt)  # consolidated weights of the sharded model
    assert sum(v.numel() for v in policy.model.state_dict().values()) == policy.model.num_parameters()
    # Resume the 2-rank sharded state in one local process: DCP reshards it.
    local = _job(tmp_path, shards, "fsdp2", executor="local", num_steps=6).model_copy(update={"run_key": job.run_key})
    resumed = launcher.fit(local)
    assert resumed.step == 6 and checkpoint.TrainerState.read(Path(resumed.checkpoint)).world_size == 1


def test_killed_worker_finishes_from_its_last_checkpoint_with_one_mlflow_run(tmp_path, shards):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    marker = tmp_path / "killed-once"
    job = _job(tmp_path, shards, "ddp", tracking_uri=uri, fault={"at_step": 3, "rank": 1, "marker": str(marker)})
    manifest = driver.run(job, tmp_path / "manifest.json")
    assert marker.is_file() and "rank 1 exited after step 3" in marker.read_text()
    assert manifest["step"] == 4 and json.loads((tmp_path / "manifest.json").read_text()) == manifest
    client = tracking.make_client(job.tracking, tmp_path)
    experiment = client.get_experiment_by_name("lap-pretrain")
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 1 and runs[0].info.run_id == manifest["mlflow_run_id"]
    assert runs[0].info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(runs[0].info.run_id, "train/loss")]
    # Rank 1 died right after step 3, before it was logged; the restart resumed at step 2's checkpoint
    # (a restart from scratch would log steps 1 and 2 twice).
    assert sorted(steps) == [1, 2, 3, 4]
    final = checkpoint.TrainerState.read(Path(manifest["checkpoint"]))
    assert final.step == 4 and final.data_position == {"epoch": 0, "index": 4 * 4}  # 4 steps x micro-batch 4
    snapshot = json.loads((job.run_dir / "checkpoint_manager_snapshot.json").read_text())
    # Ray registers a report only when its controller next polls the workers, so the step-2 checkpoint the
    # restart resumed from may be known to Ray or only present in the run's storage (RaySession.restore_dir).
    assert checkpoint_name(4) in json.dumps(snapshot)
    assert checkpoint_name(2) in json.dumps(snapshot) or (job.run_dir / checkpoint_name(2)).is_dir()
