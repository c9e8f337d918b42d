"""The policy server on loopback with a tiny LAP model: served chunks equal in-process ones, every bad
request gets an error and the next good one is served, auth, size limit, capacity, batching, openpi clients."""

from __future__ import annotations

import base64
import concurrent.futures
import contextlib
import http.server
import logging
import os
import socket
import threading
import time
import tracemalloc

import msgpack
import numpy as np
import pytest
import torch
from websockets.frames import Frame, Opcode
from websockets.sync.client import connect

from lap.config import ServeConfig
from lap.serve.client import PolicyClient, ServerClosedError, healthz, ping
from lap.serve.protocol import ServeError, pack
from lap.serve.request import example_request
from lap.serve.server import PolicyServer, RunningServer, server_token
from tests.helpers.openpi_codec import openpi_pack, openpi_unpack
from tests.helpers.serve import running, serve_config, tiny_policy

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


@pytest.fixture(scope="module")
def cfg() -> ServeConfig:
    return serve_config()


@pytest.fixture(scope="module")
def policy(cfg):
    return tiny_policy(cfg)


@pytest.fixture(scope="module")
def server(policy, cfg):
    with running(policy, cfg) as srv:
        yield srv


TOKEN = "s3cret-0123456789abcdef"


def request(seed: int | None = 0, **updates):
    req = example_request({"image_size": 80}, seed=seed or 0)  # 80 px: the server resizes to the model's 64
    if seed is None:
        req.pop("noise_seed")
    return {**req, **updates}


def test_served_chunks_equal_the_in_process_policy(server, policy):
    with PolicyClient(server.url) as client:
        md = client.metadata
        assert (md["server"], md["preset"], md["action_horizon"], md["image_size"]) == ("lap", "tiny", 16, 64)
        assert md["auth"] is False and md["max_batch_size"] == 1
        for seed in (0, 1):
            served = client.infer(request(seed))
            local = policy.infer(request(seed))
            np.testing.assert_array_equal(served["actions"], local["actions"])
            assert served["actions"].shape == (16, 7) and served["actions"].dtype == np.float32
        assert set(served["server_timing"]) >= {"infer_ms", "queue_ms", "batch_size", "prev_total_ms"}
        assert set(served["policy_timing"]) >= {"infer_ms", "model_ms", "preprocess_ms"}
        assert not np.allclose(client.infer(request(0))["actions"], served["actions"])  # the seed matters
        # Without a seed the server draws fresh noise each time.
        a, b = client.infer(request(None))["actions"], client.infer(request(None))["actions"]
        assert not np.allclose(a, b)


def test_served_chunks_equal_the_model_called_directly(server, policy):
    from lap.language_action import unnormalize
    from lap.serve.request import parse_request

    req = request(3)
    q = parse_request(req)
    noise = torch.randn((16, 7), generator=torch.Generator().manual_seed(3))[None]
    with torch.inference_mode():
        direct = policy.model.sample_actions(policy.to_batch(q), num_steps=4, noise=noise, use_cache=True)
    expected = unnormalize(direct[0].numpy(), policy.norm["actions"])
    expected[:, 6] = expected[:, 6].clip(0, 1)  # the gripper is clipped to its range even without limits
    with PolicyClient(server.url) as client:
        np.testing.assert_allclose(client.infer(req)["actions"], expected, rtol=0, atol=1e-6)


def _garbage_requests():
    good = request(0)
    obs = good["observation"]
    return {
        "wrong state shape": pack({**good, "observation": {**obs, "state": obs["state"][:7]}}),
        "wrong image dtype": pack({**good, "observation": {**obs, "base_0_rgb": obs["base_0_rgb"].astype(np.float32)}}),
        "missing state": pack({**good, "observation": {"base_0_rgb": obs["base_0_rgb"]}}),
        "missing prompt": pack({"observation": obs}),
        "nan state": pack({**good, "observation": {**obs, "state": np.full(10, np.nan, np.float32)}}),
        "not a map": pack([1, 2, 3]),
        "garbage bytes": b"\xc1\x00\xffnot msgpack at all",
        "truncated frame": pack(good)[:50],
        "object array": msgpack.packb(
            {b"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}
        ),
        "text frame": "hello",
    }


@pytest.mark.parametrize("name", list(_garbage_requests()))
def test_each_bad_request_gets_an_error_and_the_next_request_is_served(server, name):
    with PolicyClient(server.url) as client:
        with pytest.raises(ServeError) as err:
            client.send_frame(_garbage_requests()[name])
        assert err.value.kind == "bad_request" and str(err.value)
        assert client.infer(request(0))["actions"].shape == (16, 7)


def test_error_messages_name_the_problem(server):
    msgs = {}
    with PolicyClient(server.url) as client:
        for name, frame in _garbage_requests().items():
            with pytest.raises(ServeError) as err:
                client.send_frame(frame)
            msgs[name] = str(err.value)
    assert "observation/state: expected shape [10]" in msgs["wrong state shape"]
    assert "observation/base_0_rgb: expected dtype uint8" in msgs["wrong image dtype"]
    assert "missing key 'state'" in msgs["missing state"]
    assert "missing key 'prompt'" in msgs["missing prompt"]
    assert "non-finite value nan" in msgs["nan state"]
    assert "not a msgpack message" in msgs["garbage bytes"]
    assert "not accepted" in msgs["object array"]
    assert "text frame" in msgs["text frame"]


def test_oversized_messages_close_with_1009_and_the_server_keeps_serving(policy):
    cfg = serve_config(max_message_mb=0.05)  # 52 kB: an 80 px image pair fits, a 224 px one does not
    with running(policy, cfg) as srv:
        with PolicyClient(srv.url) as client:
            big = request(0)
            big["observation"]["base_0_rgb"] = np.zeros((224, 224, 3), np.uint8)
            with pytest.raises(ServerClosedError) as err:
                client.infer(big)
            assert err.value.code == 1009
        with PolicyClient(srv.url) as client:
            assert client.infer(request(0))["actions"].shape == (16, 7)


def test_token_auth_refuses_wrong_and_missing_tokens_and_serves_the_right_one(policy, cfg):
    with running(policy, cfg, token=TOKEN) as srv:
        assert healthz(srv.url)  # health needs no token
        for token in ("wrong", None):
            with pytest.raises(ServeError) as err:
                PolicyClient(srv.url, token=token, connect_timeout_s=2)
            assert err.value.kind == "unauthorized" and "HTTP 401" in str(err.value)
        with PolicyClient(srv.url, token=TOKEN) as client:
            assert client.metadata["auth"] is True
            assert client.infer(request(0))["actions"].shape == (16, 7)


def test_an_unmodified_openpi_style_client_works_with_api_key_auth(policy, cfg):
    with running(policy, cfg, token=TOKEN) as srv:
        ws = connect(srv.url, compression=None, max_size=None, additional_headers={"Authorization": f"Api-Key {TOKEN}"})
        try:
            metadata = openpi_unpack(ws.recv())
            assert metadata["action_horizon"] == 16
            ws.send(openpi_pack(request(0)))
            response = openpi_unpack(ws.recv())
            np.testing.assert_array_equal(response["actions"], policy.infer(request(0))["actions"])
            ws.send(openpi_pack({"prompt": "no observation"}))
            error = ws.recv()
            assert isinstance(error, str) and error.startswith("bad_request: ")  # openpi raises on a text frame
        finally:
            ws.close()


def test_capacity_limit_refuses_with_503(policy):
    with running(policy, serve_config(max_clients=1)) as srv:
        first = PolicyClient(srv.url)
        with pytest.raises(ServeError) as err:
            PolicyClient(srv.url, connect_timeout_s=2)
        assert err.value.kind == "overloaded"
        first.close()
        with PolicyClient(srv.url) as again:
            assert again.infer(request(0))["actions"].shape == (16, 7)


class FailingPolicy:
    """Raises a bug-like exception for one prompt."""

    metadata = {"server": "test"}

    def infer(self, req):
        if req.get("prompt") == "crash":
            raise RuntimeError("boom")
        return {"actions": np.zeros((2, 7), np.float32)}


def test_internal_errors_are_reported_and_the_server_keeps_serving():
    with RunningServer(FailingPolicy(), serve_config()) as srv, PolicyClient(srv.url) as client:
        with pytest.raises(ServeError) as err:
            client.infer({"prompt": "crash"})
        assert err.value.kind == "internal" and "RuntimeError: boom" in str(err.value)
        assert client.infer({"prompt": "fine"})["actions"].shape == (2, 7)
        assert srv.server.stats.errors == 1


def test_non_finite_model_output_is_rejected_not_sent(cfg):
    broken = tiny_policy(cfg)
    with torch.no_grad():
        broken.model.action_head.action_out.bias.fill_(float("nan"))
    with running(broken, cfg) as srv, PolicyClient(srv.url) as client:
        with pytest.raises(ServeError) as err:
            client.infer(request(0))
        assert err.value.kind == "unsafe_action" and "non-finite" in str(err.value)


def test_concurrent_clients_are_batched_and_get_their_own_chunks(policy):
    cfg = serve_config(max_batch_size=4, batch_timeout_ms=500)  # generous: the machine is shared
    with running(policy, cfg) as srv:
        clients = [PolicyClient(srv.url) for _ in range(4)]
        try:
            with concurrent.futures.ThreadPoolExecutor(4) as pool:
                served = list(pool.map(lambda ic: ic[1].infer(request(ic[0])), enumerate(clients)))
        finally:
            for c in clients:
                c.close()
    assert max(r["server_timing"]["batch_size"] for r in served) > 1
    for seed, response in enumerate(served):
        np.testing.assert_allclose(response["actions"], policy.infer(request(seed))["actions"], rtol=0, atol=1e-4)


def test_healthz_and_ping(server):
    assert healthz(server.url)
    report = ping(server.url, num_requests=3)
    assert report.healthy and report.chunk_shape == (16, 7) and len(report.roundtrip_ms) == 3
    assert "healthz OK" in "\n".join(report.lines())


def test_non_loopback_without_a_token_is_refused(policy):
    with pytest.raises(ValueError, match="not loopback and no token"):
        PolicyServer(policy, serve_config(host="0.0.0.0"))
    PolicyServer(policy, serve_config(host="0.0.0.0"), token=TOKEN)  # with a token it may bind anywhere


class ZeroPolicy:
    """Answers at once: the abuse tests measure the server's connection handling, not the model."""

    metadata = {"server": "test"}

    def infer(self, req):
        return {"actions": np.zeros((2, 7), np.float32)}


def _upgrade_then_go_silent(port: int) -> socket.socket:
    """A client that completes the websocket handshake, then never reads, sends or answers a ping."""
    sock = socket.create_connection(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    assert sock.recv(12) == b"HTTP/1.1 101"
    return sock


def _connect_within(url: str, seconds: float) -> PolicyClient:
    deadline = time.monotonic() + seconds
    while True:
        try:
            return PolicyClient(url, connect_timeout_s=1)
        except ServeError as exc:
            assert exc.kind == "overloaded" and time.monotonic() < deadline, f"still locked out: {exc}"
            time.sleep(0.05)


def test_idle_clients_and_silent_handshakes_do_not_lock_out_a_good_client():
    cfg = serve_config(max_clients=2, idle_timeout_s=1.0, keepalive_s=0.5, handshake_timeout_s=0.5,
                       max_pending_handshakes=4)  # fmt: skip
    with RunningServer(ZeroPolicy(), cfg) as srv:
        # Two idle clients take both slots; they are closed after idle_timeout_s, with a reason.
        idle = [PolicyClient(srv.url) for _ in range(2)]
        with pytest.raises(ServeError, match="overloaded"):
            PolicyClient(srv.url, connect_timeout_s=1)
        with _connect_within(srv.url, 3.0) as good:
            assert good.infer({"prompt": "x"})["actions"].shape == (2, 7)
        with pytest.raises(ServerClosedError) as closed:
            idle[0].infer({"prompt": "x"})
        assert closed.value.code == 1000 and "idle for more than 1 s" in closed.value.reason
        # Two that finished the handshake and then never answer a ping: dropped after keepalive_s, not ~50 s.
        silent = [_upgrade_then_go_silent(srv.port) for _ in range(2)]
        with _connect_within(srv.url, 3.0) as good:
            assert good.infer({"prompt": "x"})["actions"].shape == (2, 7)
        # A flood of sockets that never send a handshake: at most max_pending_handshakes wait, the oldest
        # are dropped, and a good client is served at once.
        flood = [socket.create_connection(("127.0.0.1", srv.port)) for _ in range(20)]
        start = time.monotonic()
        with PolicyClient(srv.url, connect_timeout_s=1) as good:
            assert good.infer({"prompt": "x"})["actions"].shape == (2, 7)
        assert time.monotonic() - start < 0.4  # well inside handshake_timeout_s: no waiting for the flood
        assert len(srv.server._pending) <= cfg.max_pending_handshakes
        flood[0].settimeout(2)
        assert flood[0].recv(1) == b""  # the oldest was dropped
        for sock in [*silent, *flood]:
            sock.close()
        for client in idle:
            client.close()


def test_tokens_are_checked_at_start(policy):
    for token, match in (
        ("abc\n", r"'\\n' at position 3"),
        ("        ", "' ' at position 0"),
        ("short", "5 characters"),
    ):
        with pytest.raises(ValueError, match=r"\$LAP_SERVE_TOKEN: the token "):
            PolicyServer(policy, serve_config(), token=token)
        with pytest.raises(ValueError, match=match):
            server_token(serve_config(), {"LAP_SERVE_TOKEN": token})
    assert server_token(serve_config(), {"LAP_SERVE_TOKEN": ""}) is None and server_token(serve_config(), {}) is None
    with pytest.raises(ValueError, match=r"token holds ' '"):  # spaces never pass for a token, so never bind 0.0.0.0
        PolicyServer(policy, serve_config(host="0.0.0.0"), token=" " * 20)


def test_serve_ping_reports_a_refused_login_in_one_line():
    from click.testing import CliRunner

    from lap.cli import main

    with RunningServer(ZeroPolicy(), serve_config(), token=TOKEN) as srv:
        ping_cmd = ["serve", "ping", srv.url, "-n", "1", "--timeout", "2"]
        for token, expected in (("wrong-token-0123456789", "HTTP 401"), ("abc\n", "$LAP_SERVE_TOKEN: the token holds")):
            result = CliRunner().invoke(main, ping_cmd, env={"LAP_SERVE_TOKEN": token})
            assert result.exit_code == 1 and isinstance(result.exception, SystemExit)  # sys.exit(1), no traceback
            lines = result.output.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"ping {srv.url} failed: ") and expected in lines[0]


def test_ipv6_hosts_parse_and_serve(policy):
    from click.testing import CliRunner

    from lap.cli import main

    result = CliRunner().invoke(main, ["serve", "--untrained", "tiny", "--host", "::"], env={"LAP_SERVE_TOKEN": None})
    assert result.exit_code == 2 and "serve.host '::' is not loopback and no token is set" in result.output
    if not socket.has_ipv6:
        return
    try:
        socket.socket(socket.AF_INET6).bind(("::1", 0))
    except OSError:
        return  # no IPv6 loopback on this machine: the parse is what was checked
    with RunningServer(ZeroPolicy(), serve_config(host="::1")) as srv, PolicyClient(srv.url) as client:
        assert srv.url.startswith("ws://[::1]:") and client.infer({"prompt": "x"})["actions"].shape == (2, 7)


# -- connection abuse: junk frames, aborted requests, pipelined frames --------------------------------

JUNK = b"\xc1"  # one byte that is never msgpack: answered bad_request


def test_eight_junk_sending_clients_do_not_lock_out_a_good_client():
    """The acceptance case: junk-sending clients hold every slot (max_clients 8); a good client is still served
    within 2 s, taking the slot of the connection longest without a valid request (closed with 1008)."""
    cfg = serve_config()
    assert cfg.max_clients == 8
    with RunningServer(ZeroPolicy(), cfg) as srv:
        junk = [PolicyClient(srv.url) for _ in range(cfg.max_clients)]
        for client in junk:
            with pytest.raises(ServeError, match="bad_request|not a msgpack message"):
                client.send_frame(JUNK)
        start = time.monotonic()
        with PolicyClient(srv.url, connect_timeout_s=1) as good:
            assert good.infer({"prompt": "x"})["actions"].shape == (2, 7)
        assert time.monotonic() - start < 2.0
        with pytest.raises(ServerClosedError) as closed:
            junk[0].send_frame(JUNK)  # the oldest junk sender lost its slot
        assert closed.value.code == 1008 and "requests were invalid" in closed.value.reason
        assert srv.server.stats.evicted == 1
        for client in junk:
            client.close()


def test_well_behaved_clients_are_never_evicted():
    with RunningServer(ZeroPolicy(), serve_config(max_clients=2)) as srv:
        fine = [PolicyClient(srv.url) for _ in range(2)]
        fine[0].infer({"prompt": "x"})  # one valid, one that has sent nothing yet: neither gives up its slot
        with pytest.raises(ServeError) as err:
            PolicyClient(srv.url, connect_timeout_s=1)
        assert err.value.kind == "overloaded"
        for client in fine:
            assert client.infer({"prompt": "x"})["actions"].shape == (2, 7)
            client.close()


def test_junk_frames_do_not_keep_a_connection_open():
    # Junk every 0.2 s, faster than the idle timeout: the deadline counts valid requests only.
    with RunningServer(ZeroPolicy(), serve_config(idle_timeout_s=1.0, max_invalid_requests=None)) as srv:
        with PolicyClient(srv.url) as client:
            start = time.monotonic()
            with pytest.raises(ServerClosedError) as closed:
                while time.monotonic() - start < 10:
                    with pytest.raises(ServeError, match="not a msgpack message"):
                        client.send_frame(JUNK)
                    time.sleep(0.2)
            assert closed.value.code == 1000 and "idle for more than 1 s (no valid request)" in closed.value.reason
            assert time.monotonic() - start < 5.0
    # max_invalid_requests bad requests in a row close the connection with 1008; a valid one resets the count.
    with RunningServer(ZeroPolicy(), serve_config(max_invalid_requests=3)) as srv, PolicyClient(srv.url) as client:
        for _ in range(2):
            with pytest.raises(ServeError):
                client.send_frame(JUNK)
        assert client.infer({"prompt": "x"})["actions"].shape == (2, 7)
        for _ in range(3):
            with pytest.raises(ServeError):
                client.send_frame(JUNK)
        with pytest.raises(ServerClosedError) as closed:
            client.send_frame(JUNK)
        assert closed.value.code == 1008 and closed.value.reason == "3 invalid requests in a row"


class GatedPolicy:
    """Counts its calls; the first one waits for `release` (a request stuck in inference, the rest queued)."""

    metadata = {"server": "test"}

    def __init__(self) -> None:
        self.calls, self.release = 0, threading.Event()

    def infer(self, req):
        self.calls += 1
        if self.calls == 1:
            assert self.release.wait(30)
        return {"actions": np.zeros((2, 7), np.float32)}


def _masked_binary(payload: bytes) -> bytes:
    return Frame(Opcode.BINARY, payload).serialize(mask=True)


def _wait_until(condition, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_requests_of_aborted_connections_are_not_computed():
    """Eight clients send a request and abort the connection while it waits: the policy thread skips them."""
    policy = GatedPolicy()
    with RunningServer(policy, serve_config()) as srv:
        aborted = [_upgrade_then_go_silent(srv.port) for _ in range(8)]
        for sock in aborted:
            sock.sendall(_masked_binary(pack({"prompt": "x", "decode_text": True})))
        assert _wait_until(lambda: srv.server.stats.requests == 8, 10)  # one in the policy, seven queued
        for sock in aborted:
            sock.close()
        _wait_until(lambda: not getattr(srv.server, "_open", {}), 5)  # the server saw them go
        policy.release.set()
        with PolicyClient(srv.url) as good:
            assert good.infer({"prompt": "x"})["actions"].shape == (2, 7)
        assert policy.calls == 2  # the one already running, and the good client's
        assert srv.server.stats.abandoned == 7


def test_pipelined_frames_are_bounded_by_max_queued_frames():
    """A client that pipelines 24 frames of 1 MB while the policy is busy: the server holds about
    (max_queued_frames + 2) of them, not all 24 (TCP back-pressure keeps the rest in the client)."""
    policy = GatedPolicy()
    frame = _masked_binary(pack({"prompt": "x", "pad": bytes(2**20)}))
    cfg = serve_config(max_message_mb=1.5, max_queued_frames=2, handshake_timeout_s=0.5)  # a quick close at the end
    with RunningServer(policy, cfg) as srv:
        sock = _upgrade_then_go_silent(srv.port)
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]

            def send_all() -> None:
                with contextlib.suppress(OSError):
                    for _ in range(24):
                        sock.sendall(frame)

            sender = threading.Thread(target=send_all, daemon=True)
            sender.start()
            assert _wait_until(lambda: policy.calls == 1, 10)
            sender.join(timeout=1.0)  # blocks for good once the server stops reading
            held_mb = (tracemalloc.get_traced_memory()[0] - before) / 2**20
        finally:
            tracemalloc.stop()
            policy.release.set()
            sock.close()
    assert held_mb < 8, f"the server holds {held_mb:.1f} MB of 24 pipelined 1 MB frames"


def test_ipv6_wildcard_is_dual_stack():
    if not socket.has_dualstack_ipv6():
        pytest.skip("no dual-stack IPv6 on this machine")
    with RunningServer(ZeroPolicy(), serve_config(host="::"), token=TOKEN) as srv:
        for host in ("127.0.0.1", "[::1]"):
            with PolicyClient(f"ws://{host}:{srv.port}", token=TOKEN, connect_timeout_s=1) as client:
                assert client.infer({"prompt": "x"})["actions"].shape == (2, 7)


def test_serving_off_loopback_without_a_token_warns_loudly(caplog):
    cfg = serve_config(host="0.0.0.0", allow_remote_without_token=True)
    with caplog.at_level(logging.INFO, logger="lap.serve.server"), RunningServer(ZeroPolicy(), cfg):
        pass
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("WITHOUT A TOKEN" in m and "anyone on the network" in m and "drive the robot" in m for m in warnings)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="lap.serve.server"), RunningServer(ZeroPolicy(), serve_config()):
        pass  # loopback: no warning
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


class _HelloHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (the stdlib's name)
        self.send_response(200)
        self.end_headers()
        self.wfile.write(b"hello")

    def log_message(self, *args) -> None:
        pass


@contextlib.contextmanager
def _not_a_websocket_server(kind: str):
    """The URL of a port on loopback that answers HTTP (a plain web server), a TCP banner (like sshd) or closes
    at once."""
    if kind == "http":
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _HelloHandler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        try:
            yield f"ws://127.0.0.1:{server.server_address[1]}"
        finally:
            server.shutdown()
            server.server_close()
        return
    listener = socket.create_server(("127.0.0.1", 0))

    def banner() -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = listener.accept()
                if kind == "tcp":
                    conn.sendall(b"SSH-2.0-OpenSSH_9.6\r\n")
                conn.close()

    threading.Thread(target=banner, daemon=True).start()
    try:
        yield f"ws://127.0.0.1:{listener.getsockname()[1]}"
    finally:
        listener.close()


@pytest.mark.parametrize("kind", ["http", "tcp", "closing"])
def test_serve_ping_of_a_port_that_is_not_a_policy_server_fails_in_one_line(kind, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from lap.cli import main

    monkeypatch.chdir(tmp_path)  # the serve defaults, whatever params.yaml says
    with _not_a_websocket_server(kind) as url:
        result = CliRunner().invoke(main, ["serve", "ping", url, "-n", "1", "--timeout", "2"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output  # no traceback
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ping {url} failed: {url} "), lines


def test_serve_ping_names_a_handshake_the_peer_broke_off(monkeypatch):
    """websockets' sync client can fail an internal assertion when a plain TCP peer closes while the handshake
    request is being sent (6 of 200 pings to a banner-and-close port on a loaded machine): PolicyClient raises the
    ConnectionError of any other broken handshake, `lap serve ping` says so in one line, and an AssertionError from
    anywhere else still propagates."""
    from click.testing import CliRunner
    from websockets.sync import client as ws_client

    from lap.cli import main

    def broken_handshake(self, *args, **kwargs):
        raise AssertionError  # what send_context's `assert self.close_deadline is None` raises

    monkeypatch.setattr(ws_client.ClientConnection, "handshake", broken_handshake)
    with _not_a_websocket_server("tcp") as url:
        from lap.serve.client import PolicyClient

        with pytest.raises(ConnectionError, match="closed the connection during the handshake"):
            PolicyClient(url, connect_timeout_s=2)
        result = CliRunner().invoke(main, ["serve", "ping", url, "-n", "1", "--timeout", "2"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert result.output.strip() == f"ping {url} failed: {url} is not a websocket policy server: it closed the " \
        "connection during the handshake"  # fmt: skip

    import lap.serve.client as lap_client

    def own_bug(*args, **kwargs):
        raise AssertionError("lap's own")

    monkeypatch.setattr(lap_client, "ping", own_bug)
    result = CliRunner().invoke(main, ["serve", "ping", url, "-n", "1"])
    assert isinstance(result.exception, AssertionError) and str(result.exception) == "lap's own"


def test_serve_ping_names_a_peer_that_closed_during_the_handshake(monkeypatch):
    """websockets raises ConnectionClosed when the peer closes while the opening handshake is under way (a race
    the port-level tests above cannot force): PolicyClient turns it into one ConnectionError, `lap serve ping`
    into one line, never a traceback."""
    import websockets
    from click.testing import CliRunner

    import lap.serve.client as lap_client
    from lap.cli import main

    def closed(*args, **kwargs):
        raise websockets.ConnectionClosed(None, None)

    monkeypatch.setattr(lap_client, "connect", closed)
    with _not_a_websocket_server("closing") as url:
        result = CliRunner().invoke(main, ["serve", "ping", url, "-n", "1", "--timeout", "2"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert result.output.strip() == f"ping {url} failed: {url} is not a websocket policy server: it closed the " \
        "connection during the handshake"  # fmt: skip


def test_a_server_whose_first_frame_is_not_metadata_is_a_named_error():
    """A websocket server that answers the handshake but sends a list where the policy server sends its metadata
    map: PolicyClient says what it expected and got, and `lap serve ping` fails in one line."""
    from click.testing import CliRunner
    from websockets.sync.server import serve

    from lap.cli import main
    from lap.serve.client import PolicyClient
    from lap.serve.protocol import ServeError, pack

    def not_metadata(ws) -> None:
        ws.send(pack([1, 2]))
        with contextlib.suppress(Exception):
            ws.recv(timeout=5)

    with serve(not_metadata, "127.0.0.1", 0) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        url = f"ws://127.0.0.1:{server.socket.getsockname()[1]}"
        with pytest.raises(ServeError, match=r"expected the policy server's metadata \(a map\) first, got list"):
            PolicyClient(url, connect_timeout_s=2)
        result = CliRunner().invoke(main, ["serve", "ping", url, "-n", "1", "--timeout", "2"])
        server.shutdown()
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "expected the policy server's metadata (a map) first, got list" in lines[0], lines
