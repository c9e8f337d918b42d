"""`lap convert` on the tiny reference checkpoint, then `lap serve` on its output, driven by the real
openpi-client package with the reference's own request layouts (lihzha/lap scripts/real_robot/shared.py
DROIDClient.obs_to_request and scripts/libero/main.py obs_to_request), answered as the reference answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from openpi_client import image_tools
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from lap.language_action import euler_to_matrix, matrix_to_rot6d
from lap.serve.policy import LapPolicy
from lap.train.convert import convert
from tests.helpers.serve import running, serve_config

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "reference"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dst = tmp_path_factory.mktemp("serve") / "tiny-lap"
    convert(FIXTURES / "tiny_ckpt", dst, tokenizer=FIXTURES / "tokenizer" / "tokenizer.model", action_horizon=8,
            max_token_len=128)  # fmt: skip
    return dst


def _state(rng: np.random.Generator) -> np.ndarray:
    euler = np.array([np.pi, 0.1, rng.uniform(-1, 1)])
    rot6d = matrix_to_rot6d(euler_to_matrix(euler, "xyz"))
    return np.concatenate([[0.5, 0.0, 0.3], rot6d, [1.0]]).astype(np.float32)


def droid_request(rng: np.random.Generator) -> dict:
    """DROIDClient.obs_to_request: cartesian/gripper/joint extras, a 10-D state, no frame_description."""
    side = image_tools.resize_with_pad(rng.integers(0, 256, (180, 320, 3), dtype=np.uint8), 224, 224)
    wrist = image_tools.resize_with_pad(rng.integers(0, 256, (180, 320, 3), dtype=np.uint8), 224, 224)
    state = _state(rng)
    return {
        "observation": {
            "base_0_rgb": side,
            "cartesian_position": state[:9],
            "gripper_position": state[9:],
            "joint_position": rng.normal(size=7),
            "state": state,
            "euler": np.array([np.pi, 0.1, 0.2]),
            "left_wrist_0_rgb": wrist,
        },
        "prompt": "put the marker in the cup",
    }


def libero_request(rng: np.random.Generator) -> dict:
    """LIBERO's obs_to_request: flipped, padded 224 views, [eef_pos, rot6d, qpos/0.04], the EE frame."""
    img = image_tools.convert_to_uint8(
        image_tools.resize_with_pad(rng.integers(0, 256, (256, 256, 3), np.uint8), 224, 224)
    )
    return {
        "observation": {"base_0_rgb": img, "left_wrist_0_rgb": img[:, ::-1].copy(), "state": _state(rng)},
        "prompt": "pick up the black bowl and place it on the plate",
        "frame_description": "end-effector frame",
    }


@pytest.mark.parametrize("make_request", [droid_request, libero_request], ids=["droid", "libero"])
def test_reference_clients_get_the_reference_flow_answer(checkpoint: Path, make_request) -> None:  # noqa: ANN001
    cfg = serve_config()
    policy = LapPolicy.from_checkpoint(checkpoint, cfg)
    with running(policy, cfg) as server:
        client = WebsocketClientPolicy(host=server.host, port=server.port)
        assert client.get_server_metadata()["action_horizon"] == 8
        response = client.infer(make_request(np.random.default_rng(0)))
    assert response["actions"].shape == (8, 7) and np.isfinite(response["actions"]).all()
    assert response["reasoning"] is None  # the reference's flow-mode answer
    assert "server_timing" in response and "policy_timing" in response


def test_text_mode_answers_a_7_vector_and_the_reasoning(checkpoint: Path) -> None:
    cfg = serve_config(decode_text=True, max_new_tokens=8)
    policy = LapPolicy.from_checkpoint(checkpoint, cfg)
    with running(policy, cfg) as server:
        client = WebsocketClientPolicy(host=server.host, port=server.port)
        request = libero_request(np.random.default_rng(1))
        response = client.infer(request)
    assert response["actions"].shape == (7,)  # the LIBERO client takes its AR path on a 1-D answer
    assert isinstance(response["reasoning"], str)
    assert response["chunk"].shape == (8, 7)
    if "text_error" in response:  # random weights: the greedy text is rarely a language-action
        np.testing.assert_array_equal(response["actions"][:6], 0.0)
        assert response["actions"][6] == request["observation"]["state"][-1]


def test_lap_convert_then_lap_serve_answers_the_real_openpi_client(tmp_path: Path) -> None:
    """The acceptance path with the command-line tools: `lap convert` on the tiny fixture, `lap serve` on its
    output in a subprocess, a request from openpi-client's WebsocketClientPolicy."""
    import socket
    import subprocess
    import sys
    import time

    dst = tmp_path / "converted"
    cmd = [sys.executable, "-m", "lap.cli", "convert", str(FIXTURES / "tiny_ckpt"), str(dst),
           "--tokenizer", str(FIXTURES / "tokenizer" / "tokenizer.model"), "--action-horizon", "8",
           "--max-token-len", "128"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0 and "convention reference" in out.stdout, out.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    serve = [sys.executable, "-m", "lap.cli", "serve", str(dst), "--port", str(port), "--device", "cpu",
             "--set", "warmup=false", "--set", "num_steps=2"]  # fmt: skip
    server = subprocess.Popen(serve, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while True:  # up (accepting connections) or exited; openpi's client itself would retry forever
            assert server.poll() is None, server.stderr.read()
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline, "lap serve did not start"
            time.sleep(0.5)
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        response = client.infer(droid_request(np.random.default_rng(2)))
        assert response["actions"].shape == (8, 7) and response["reasoning"] is None
    finally:
        server.terminate()
        server.wait(timeout=30)
