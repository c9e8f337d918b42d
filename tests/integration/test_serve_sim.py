"""The closed-loop simulator evaluation through the policy server: the network path end to end.

A tiny LAP model (random weights) drives a robosuite arm for a short trial twice, once through a
loopback server and once in process; both see the same observations and return the same chunks.
"""

from __future__ import annotations

import numpy as np
import pytest

from lap.config import ClosedLoopConfig
from lap.serve.sim import ServedChunkPolicy
from tests.helpers.serve import running, serve_config, tiny_policy

pytestmark = [pytest.mark.sim, pytest.mark.usefixtures("one_thread")]


def recording(infer, chunks):
    def call(request):
        response = infer(request)
        chunks.append(np.asarray(response["actions"]).copy())
        return response

    return call


def test_closed_loop_eval_through_the_server_equals_in_process():
    from lap.sim.closed_loop import evaluate
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.tasks import TASKS

    cfg = serve_config(safety={"max_step_translation_m": 0.02})  # keep the random arm near its start
    policy = tiny_policy(cfg)
    loop = ClosedLoopConfig(num_trials=1, actions_per_query=4, time_limit_s=1.2, num_videos=0)
    kwargs = {"embodiment": EMBODIMENTS["panda"], "task": TASKS["lift"], "cfg": loop, "image_size": 64, "fps": 10}

    local_chunks, served_chunks = [], []
    local = evaluate(ServedChunkPolicy(recording(policy.infer, local_chunks)), policy_name="local", **kwargs)
    with running(policy, cfg) as server:
        served_policy = ServedChunkPolicy.connect(server.url)
        served_policy.infer = recording(served_policy.infer, served_chunks)
        try:
            served = evaluate(served_policy, policy_name="served", **kwargs)
        finally:
            served_policy.close()
        assert server.server.stats.requests == len(served_chunks)

    assert len(served_chunks) == len(local_chunks) == 3  # 12 steps, 4 actions per query
    for a, b in zip(served_chunks, local_chunks, strict=True):
        np.testing.assert_array_equal(a, b)
    assert served.outcomes[0].steps == local.outcomes[0].steps == 12
    assert served_policy.last_response["safety"]["translation"] >= 0


@pytest.mark.slow  # a Python start-up with robosuite and a 10 s trial: ~40 s on this machine
def test_lap_sim_eval_runs_through_a_server(tmp_path):
    import json
    import os
    import subprocess
    import sys

    from lap.config import SimConfig

    cfg = serve_config()
    with running(tiny_policy(cfg), cfg) as server:
        out = tmp_path / "eval.json"
        cmd = [sys.executable, "-m", "lap.cli", "sim", "eval", "--server", server.url, "--embodiment", "panda"]
        cmd += ["--task", "lift", "--trials", "1", "--json", str(out)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        requests = server.server.stats.requests
    (result,) = json.loads(out.read_text())
    assert result["policy"] == "server" and len(result["trials"]) == 1
    per_query = SimConfig().closed_loop.actions_per_query  # `lap sim eval`'s default (no params.yaml in tmp_path)
    assert requests == -(-result["trials"][0]["steps"] // per_query)  # one query per executed chunk
