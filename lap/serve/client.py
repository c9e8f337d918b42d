"""A synchronous client for the policy server (and for any openpi websocket policy server), and `ping`.

    with PolicyClient("ws://127.0.0.1:8000", token=...) as client:
        client.metadata                      # the server's first frame
        response = client.infer(request)     # {"actions": [H, 7], "server_timing": ..., ...}

A failed request raises ServeError (kind and message from the server's error frame) and the
connection stays usable; a refused handshake raises ServeError with kind "unauthorized" (401) or
"overloaded" (503); a connection the server closed (e.g. 1009, a frame over its size limit) raises
ServerClosedError with the close code and reason.
"""

from __future__ import annotations

import dataclasses
import http.client
import logging
import time
import urllib.error
import urllib.request
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from lap.serve.protocol import ServeError, check_token, pack, parse_error_text, unpack
from lap.serve.request import example_request

log = logging.getLogger(__name__)

_REFUSALS = {401: "unauthorized", 403: "unauthorized", 503: "overloaded"}
_CLOSED_IN_HANDSHAKE = "{url} is not a websocket policy server: it closed the connection during the handshake"


def _raised_in(exc: BaseException, package: str) -> bool:
    """Whether a frame of `package` is on the exception's traceback."""
    tb = exc.__traceback__
    while tb is not None:
        if f"/{package}/" in tb.tb_frame.f_code.co_filename.replace("\\", "/"):
            return True
        tb = tb.tb_next
    return False


class ServerClosedError(ConnectionError):
    """The server closed the websocket (code and reason as it sent them)."""

    def __init__(self, code: int | None, reason: str) -> None:
        super().__init__(f"the server closed the connection: code {code}, reason {reason!r}")
        self.code, self.reason = code, reason


def normalize_url(url: str) -> str:
    """host, host:port or ws(s)://host:port -> a ws URL (port 8000 when none is given, as openpi); a bare IPv6
    address (::1) is bracketed."""
    if "://" not in url:
        url = f"ws://[{url}]" if url.count(":") > 1 and not url.startswith("[") else f"ws://{url}"
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise ValueError(f"server URL: expected ws://HOST:PORT, got {url!r}")
    netloc = parts.netloc if parts.port else f"{parts.netloc}:8000"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, ""))


def healthz_url(url: str) -> str:
    parts = urlsplit(normalize_url(url))
    return urlunsplit(("https" if parts.scheme == "wss" else "http", parts.netloc, "/healthz", "", ""))


def healthz(url: str, *, timeout_s: float = 5.0) -> bool:
    """True when GET /healthz answers 200."""
    try:
        with urllib.request.urlopen(healthz_url(url), timeout=timeout_s) as reply:  # noqa: S310 (http(s) only)
            return reply.status == 200
    except (urllib.error.URLError, OSError, http.client.HTTPException):  # HTTPException: not an HTTP server
        return False


class PolicyClient:
    """One websocket connection; retries connecting for `connect_timeout_s` while the server starts."""

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8000",
        *,
        token: str | None = None,
        connect_timeout_s: float = 30.0,
        timeout_s: float | None = 300.0,
        max_message_mb: float = 64.0,
    ) -> None:
        self.url, self.timeout_s = normalize_url(url), timeout_s
        token = check_token(token)  # a newline would fail deep inside websockets' header code
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._ws = self._connect(headers, connect_timeout_s, int(max_message_mb * 2**20))
        self.metadata: dict[str, Any] = self._receive()
        if not isinstance(self.metadata, dict):
            self._ws.close()
            raise ServeError(
                f"{self.url}: expected the policy server's metadata (a map) first, got {type(self.metadata).__name__}",
                kind="internal",
            )

    def _connect(self, headers: dict[str, str] | None, timeout_s: float, max_size: int) -> ClientConnection:
        deadline, waited = time.monotonic() + timeout_s, False
        while True:
            try:
                return connect(self.url, additional_headers=headers, compression=None, max_size=max_size)
            except websockets.InvalidStatus as exc:
                status = exc.response.status_code
                body = exc.response.body.decode(errors="replace").strip() if exc.response.body else ""
                raise ServeError(f"{self.url} refused the connection: HTTP {status} {body}",
                                 kind=_REFUSALS.get(status, "internal")) from None  # fmt: skip
            except websockets.InvalidHandshake as exc:  # a plain TCP or HTTP port, not a websocket server
                raise ConnectionError(f"{self.url} is not a websocket policy server: {exc}") from None
            except websockets.ConnectionClosed:
                raise ConnectionError(_CLOSED_IN_HANDSHAKE.format(url=self.url)) from None
            except AssertionError as exc:  # websockets' sync client asserts (send_context) when the peer closes
                if not _raised_in(exc, "websockets"):  # mid-handshake; one of ours still propagates
                    raise
                raise ConnectionError(_CLOSED_IN_HANDSHAKE.format(url=self.url)) from None
            except OSError as exc:
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"no policy server at {self.url} after {timeout_s:g} s: {exc}") from None
                if not waited:
                    log.info("waiting up to %g s for the policy server at %s ...", timeout_s, self.url)
                waited = True
                time.sleep(0.2)

    def _receive(self) -> Any:
        try:
            frame = self._ws.recv(timeout=self.timeout_s)
        except websockets.ConnectionClosed as exc:
            rcvd = exc.rcvd
            raise ServerClosedError(rcvd.code if rcvd else None, rcvd.reason if rcvd else "") from None
        if isinstance(frame, str):
            kind, message = parse_error_text(frame)
            raise ServeError(message, kind=kind)
        return unpack(frame)

    def infer(self, request: dict[str, Any]) -> dict[str, Any]:
        """Send one request; the response map, or ServeError naming what was wrong."""
        return self.send_frame(pack(request))

    def send_frame(self, frame: bytes | str) -> dict[str, Any]:
        """Send an already encoded frame (tests use it for malformed ones) and read the answer."""
        try:
            self._ws.send(frame)
        except websockets.ConnectionClosed as exc:
            rcvd = exc.rcvd
            raise ServerClosedError(rcvd.code if rcvd else None, rcvd.reason if rcvd else "") from None
        return self._receive()

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class PingReport:
    url: str
    healthy: bool
    metadata: dict[str, Any]
    chunk_shape: tuple[int, ...]
    roundtrip_ms: np.ndarray  # [N] client-side request-to-response times
    server_infer_ms: np.ndarray  # [N] the server's policy time per request

    def lines(self) -> list[str]:
        md, rt, inf = self.metadata, self.roundtrip_ms, self.server_infer_ms
        return [
            f"{self.url}: healthz {'OK' if self.healthy else 'FAILED'}",
            f"policy: {md.get('server', '?')} preset {md.get('preset')} variant {md.get('variant')} on "
            f"{md.get('device')} ({md.get('compute_dtype')}), {md.get('num_steps')} steps, "
            f"image {md.get('image_size')}, auth {'on' if md.get('auth') else 'off'}",
            f"actions: {list(self.chunk_shape)} per request",
            f"round trip over {len(rt)} requests: p50 {np.percentile(rt, 50):.1f} ms, "
            f"p99 {np.percentile(rt, 99):.1f} ms, {1000.0 / np.median(rt):.1f} Hz; "
            f"server inference p50 {np.percentile(inf, 50):.1f} ms",
        ]


def ping(url: str, *, token: str | None = None, num_requests: int = 10, connect_timeout_s: float = 10.0) -> PingReport:
    """Check /healthz, read the metadata and time `num_requests` example requests (lap/serve/request.py)."""
    if num_requests < 1:
        raise ValueError(f"num_requests must be >= 1, got {num_requests}")
    healthy = healthz(url)
    with PolicyClient(url, token=token, connect_timeout_s=connect_timeout_s) as client:
        roundtrip, server, shape = [], [], ()
        for i in range(num_requests):
            request = example_request(client.metadata, seed=i)
            start = time.perf_counter()
            response = client.infer(request)
            roundtrip.append(1000.0 * (time.perf_counter() - start))
            server.append(float(response.get("server_timing", {}).get("infer_ms", np.nan)))
            shape = np.asarray(response["actions"]).shape
        return PingReport(client.url, healthy, client.metadata, shape, np.array(roundtrip), np.array(server))
