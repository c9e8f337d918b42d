"""Real-time chunking through the server: the rtc request field, re-expression, guidance, old requests unchanged."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lap.language_action import euler_to_matrix, matrix_to_rot6d
from lap.serve.ik import chunk_targets
from lap.serve.policy import reexpress_chunk
from lap.serve.protocol import RequestError
from lap.serve.request import EXAMPLE_STATE, example_request, parse_request
from tests.helpers.serve import serve_config, tiny_policy

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


@pytest.fixture(scope="module")
def policy():
    return tiny_policy(serve_config())


def _moved_state() -> np.ndarray:
    state = EXAMPLE_STATE.astype(np.float64).copy()
    state[:3] += [0.02, -0.01, 0.03]
    rot = euler_to_matrix(np.array([0.1, -0.05, 0.2]), "xyz") @ euler_to_matrix(np.array([np.pi, 0, 0]), "xyz")
    state[3:9] = matrix_to_rot6d(rot)
    return state


def test_reexpressed_actions_reach_the_same_absolute_targets():
    rng = np.random.default_rng(0)
    prev = np.concatenate([rng.normal(0, 0.02, (6, 3)), rng.normal(0, 0.1, (6, 3)), rng.uniform(0, 1, (6, 1))], 1)
    state = _moved_state()
    new = reexpress_chunk(prev, EXAMPLE_STATE.astype(np.float64), state)
    for a, b in zip(chunk_targets(prev, EXAMPLE_STATE.astype(np.float64)), chunk_targets(new, state), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_array_equal(new[:, 6], prev[:, 6])
    np.testing.assert_allclose(reexpress_chunk(prev, state, state), prev, atol=1e-9)  # same query: unchanged


def _rtc_request(policy, seed: int, prev: np.ndarray, prev_state: np.ndarray, delay: int) -> dict:
    request = example_request(policy.metadata, seed=seed)
    request["rtc"] = {"prev_actions": prev, "prev_state": prev_state.astype(np.float32), "delay_steps": delay}
    return request


def test_guided_chunks_start_where_the_previous_chunk_goes(policy):
    first = policy.infer(example_request(policy.metadata, seed=0))["actions"]
    executed, delay = 4, 3
    rest = first[executed:]  # the unexecuted rest, as returned
    unguided = policy.infer(example_request(policy.metadata, seed=1))["actions"]
    guided = policy.infer(_rtc_request(policy, 1, rest, EXAMPLE_STATE, delay))["actions"]
    err_unguided = np.abs(unguided[:delay] - rest[:delay]).mean()
    err_guided = np.abs(guided[:delay] - rest[:delay]).mean()
    assert err_guided < 0.5 * err_unguided, (err_guided, err_unguided)


def test_serve_rtc_beta_is_the_guides_clip(policy, monkeypatch):
    import lap.serve.policy as served

    clips = []
    real = served.FlowGuide
    monkeypatch.setattr(served, "FlowGuide", lambda *args, **kw: clips.append(kw["beta"]) or real(*args, **kw))
    prev = policy.infer(example_request(policy.metadata, seed=0))["actions"][4:]
    policy.infer(_rtc_request(policy, 1, prev, EXAMPLE_STATE, 2))
    unclipped = tiny_policy(serve_config(rtc_beta=0.0))  # the same weights (seed 0), no guidance
    unclipped.infer(_rtc_request(unclipped, 1, prev, EXAMPLE_STATE, 2))
    assert clips == [5.0, 0.0]


def test_rtc_beta_zero_samples_the_unguided_chunk():
    policy = tiny_policy(serve_config(rtc_beta=0.0))
    prev = policy.infer(example_request(policy.metadata, seed=0))["actions"][4:]
    unguided = policy.infer(example_request(policy.metadata, seed=1))["actions"]
    guided = policy.infer(_rtc_request(policy, 1, prev, EXAMPLE_STATE, 3))["actions"]
    np.testing.assert_allclose(guided, unguided, atol=1e-6, rtol=0)


def test_the_closed_loop_chunk_policy_serves_its_rtc_beta():
    from lap.config import ClosedLoopEvalConfig
    from lap.eval.closed_loop import chunk_policy

    tiny = tiny_policy()
    loaded = SimpleNamespace(model=tiny.model, tokenizer=tiny.tokenizer, norm_stats=tiny.norm)
    chunks = chunk_policy(loaded, ClosedLoopEvalConfig(rtc_beta=12.5), tiny.lang, "lap")
    assert chunks.infer.__self__.cfg.rtc_beta == 12.5


def test_requests_without_rtc_are_unchanged_in_a_batch_with_rtc(policy):
    plain = example_request(policy.metadata, seed=2)
    alone = policy.infer(plain)["actions"]
    prev = policy.infer(example_request(policy.metadata, seed=0))["actions"][4:]
    outs = policy.infer_batch([_rtc_request(policy, 1, prev, EXAMPLE_STATE, 2), plain])
    np.testing.assert_allclose(outs[1]["actions"], alone, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("rtc", "message"),
    [
        ("x", "rtc: expected a map"),
        ({"prev_actions": np.zeros((4, 7)), "prev_state": EXAMPLE_STATE}, "rtc: missing key 'delay_steps'"),
        ({"prev_actions": np.zeros((4, 6)), "prev_state": EXAMPLE_STATE, "delay_steps": 1}, "expected shape [K, 7]"),
        ({"prev_actions": np.zeros((4, 7)), "prev_state": np.zeros(10), "delay_steps": 1}, "rtc/prev_state: rotation"),
        ({"prev_actions": np.zeros((4, 7)), "prev_state": EXAMPLE_STATE, "delay_steps": 5}, "rtc/delay_steps"),
        ({"prev_actions": [[np.nan] * 7], "prev_state": EXAMPLE_STATE, "delay_steps": 0}, "non-finite"),
    ],
)
def test_bad_rtc_fields_are_refused_by_name(policy, rtc, message):
    request = example_request(policy.metadata, seed=0)
    request["rtc"] = rtc
    with pytest.raises(RequestError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_request(request)


def test_more_previous_actions_than_the_horizon_is_a_bad_request(policy):
    horizon = policy.model.config.action_horizon
    out = policy.infer_batch([_rtc_request(policy, 0, np.zeros((horizon + 1, 7)), EXAMPLE_STATE, 1)])[0]
    assert isinstance(out, RequestError) and "more than the horizon" in str(out)


def test_the_rtc_field_travels_over_the_wire(policy):
    from lap.serve.client import PolicyClient
    from tests.helpers.serve import running

    prev = policy.infer(example_request(policy.metadata, seed=0))["actions"][4:]
    request = _rtc_request(policy, 1, prev, EXAMPLE_STATE, 3)
    with running(policy, serve_config()) as server, PolicyClient(server.url) as client:
        np.testing.assert_array_equal(client.infer(request)["actions"], policy.infer(request)["actions"])
