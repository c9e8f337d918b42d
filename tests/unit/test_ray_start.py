"""A local Ray start-up that times out on a loaded machine is tried again, and the last failure says how to run
the stage without Ray (issue 28, item 10: two stages failed on Ray's 30 s raylet registration window).

Ray's timeout cannot be provoked on demand, so ray.init is replaced by one that raises Ray's own exception (a bare
Exception with the message of ray/_private/node.py) a given number of times; everything around it is real."""

from __future__ import annotations

import logging

import pytest

from lap import tasks

RAYLET_TIMEOUT = (
    "The current node timed out during startup. This could happen because some of the raylet failed to startup "
    "or the GCS has become overloaded."
)


@pytest.fixture
def fake_ray(monkeypatch):
    ray = pytest.importorskip("ray")
    calls = {"init": [], "shutdown": 0, "fail": 0}

    def init(**kwargs):
        calls["init"].append(kwargs)
        if len(calls["init"]) <= calls["fail"]:
            raise Exception(RAYLET_TIMEOUT)

    def shutdown():
        calls["shutdown"] += 1

    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "shutdown", shutdown)
    monkeypatch.setattr(tasks.time, "sleep", lambda s: None)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    return calls


def test_a_start_up_that_times_out_is_tried_again(fake_ray, caplog):
    fake_ray["fail"] = tasks.START_ATTEMPTS - 1
    with caplog.at_level(logging.WARNING, logger="lap.tasks"):
        tasks.start_ray(num_cpus=2, include_dashboard=False)
    assert len(fake_ray["init"]) == tasks.START_ATTEMPTS
    assert all(kw == {"num_cpus": 2, "include_dashboard": False} for kw in fake_ray["init"])
    assert fake_ray["shutdown"] == tasks.START_ATTEMPTS - 1  # each failed try's processes are stopped
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == tasks.START_ATTEMPTS - 1 and "timed out during startup" in warnings[0]


def test_the_last_failure_says_how_to_run_without_ray(fake_ray):
    fake_ray["fail"] = tasks.START_ATTEMPTS
    with pytest.raises(RuntimeError) as err:
        tasks.start_ray(num_cpus=1)
    message = str(err.value)
    assert f"after {tasks.START_ATTEMPTS} tries" in message
    assert "timed out during startup" in message  # Ray's own reason
    assert "executor: local" in message and "--executor local" in message and "RAY_ADDRESS" in message


def test_a_stage_runtime_and_the_trainer_start_through_it(fake_ray):
    from lap.train import launcher

    fake_ray["fail"] = 1
    with tasks.task_runtime("ray", num_cpus=1):
        pass
    assert len(fake_ray["init"]) == 2  # a failed try, then the instance the stage ran on
    fake_ray["init"].clear()
    launcher.ensure_ray()
    assert len(fake_ray["init"]) == 2


def test_joining_a_cluster_passes_no_local_resources(fake_ray, monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    tasks.start_ray(num_cpus=2, include_dashboard=False, log_to_driver=True)
    assert fake_ray["init"] == [{"log_to_driver": True}]
