"""The simulator's chunk policy (lap/sim/policies.py) backed by a policy server, or by a Policy in process.

    policy = ServedChunkPolicy.connect("ws://127.0.0.1:8000")   # through the network path
    policy = ServedChunkPolicy(lap_policy.infer)                  # the same requests, no network
    lap.sim.closed_loop.evaluate(policy, embodiment, task, cfg, ...)

Each query sends the observation in the LAP/openpi layout (lap/serve/request.py) with a noise seed
drawn from (trial seed, query index), so a rollout through the server and one in process see the same
noise and, on the same machine, take the same actions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lap.serve.client import PolicyClient
from lap.serve.request import make_request
from lap.sim.env import Observation


class ServedChunkPolicy:
    """Observation -> chunk [H, 7] (unnormalized, safety-checked) by one request per query."""

    def __init__(
        self, infer: Callable[[dict[str, Any]], dict[str, Any]], *, frame: str | None = None, name: str = "served"
    ) -> None:
        self.infer, self.frame, self.name = infer, frame, name
        self.client: PolicyClient | None = None
        self._seed, self._query = 0, 0
        self.last_response: dict[str, Any] | None = None

    @classmethod
    def connect(
        cls, url: str, *, token: str | None = None, frame: str | None = None, connect_timeout_s: float = 30.0
    ) -> ServedChunkPolicy:
        """A policy that queries the server at `url` (close() ends the connection)."""
        client = PolicyClient(url, token=token, connect_timeout_s=connect_timeout_s)
        policy = cls(client.infer, frame=frame, name=f"server:{client.url}")
        policy.client = client
        return policy

    def reset(self, seed: int) -> None:
        self._seed, self._query = seed, 0

    def noise_seed(self) -> int:
        return int(np.random.SeedSequence((self._seed, self._query)).generate_state(1, np.uint64)[0] >> np.uint64(1))

    def __call__(self, obs: Observation, rtc: dict[str, Any] | None = None) -> np.ndarray:
        """The chunk for `obs`; rtc: the request's real-time chunking field (docs/serving.md section 9)."""
        if obs.image_primary is None:
            raise ValueError("the served policy needs camera images: set closed_loop.render: true")
        request = make_request(
            obs.image_primary,
            obs.image_wrist,
            obs.state,
            obs.instruction,
            frame=self.frame,
            noise_seed=self.noise_seed(),
        )
        if rtc is not None:
            request["rtc"] = rtc
        self._query += 1
        self.last_response = self.infer(request)
        return np.asarray(self.last_response["actions"], dtype=np.float64)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
