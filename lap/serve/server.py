"""The websocket policy server: openpi's protocol (lap/serve/protocol.py), asyncio, one inference thread.

Per connection: the metadata frame first, then one response (or one error text frame) per request.
A failed request never closes the connection. The policy runs in a single worker thread, so the
event loop keeps answering websocket pings and /healthz while the model computes; with
max_batch_size > 1, requests that arrive within batch_timeout_ms of each other (from different
clients) run as one batch through `policy.infer_batch`.

Security: binds 127.0.0.1 by default and refuses another address without a token unless told
otherwise; a token is printable ASCII without whitespace, at least MIN_TOKEN_CHARS long (checked at
start); with one every websocket handshake must carry `Authorization: Bearer <token>` (or openpi's
`Api-Key <token>`), else HTTP 401; frames above max_message_mb close the connection with 1009
(message too big); at most max_clients connections (HTTP 503 beyond). GET /healthz answers 200
"OK" without a token (it reveals nothing). Nothing received is unpickled.

Slots cannot be held by clients that do nothing useful: a connection with no valid request (one not
answered with bad_request) for idle_timeout_s is closed (and its slot freed before the close
handshake), so junk frames do not keep it open; max_invalid_requests bad requests in a row close it
with 1008; at max_clients, a new client takes the slot of the connection whose last request was
invalid (the one longest without a valid request) instead of getting 503; one that does not answer a
ping within keepalive_s is dropped; a TCP connection gets handshake_timeout_s to finish its
handshake, and at most max_pending_handshakes may be in progress (one more drops the oldest), so
silent sockets neither hold slots nor starve a real client, whose handshake takes milliseconds.

Work nobody reads is not done: a request whose connection closes while it waits for the policy thread
is skipped (one already running finishes, its answer dropped). Each connection holds at most
max_queued_frames received frames (websockets' max_queue; then TCP back-pressure), so received data
is bounded by about max_clients x (max_queued_frames + 2) x max_message_mb. `--host ::` binds one
dual-stack socket (IPv6 and IPv4-mapped), as users expect of `::`.

Timing added to each response: server_timing = {infer_ms (policy thread), queue_ms (waiting for the
thread or a batch), batch_size, prev_total_ms (the previous request's receive-to-sent time)}.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import hmac
import http
import ipaddress
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any
from urllib.parse import urlsplit

import websockets
from websockets.asyncio.server import Request, Response, ServerConnection, serve

from lap.config import ServeConfig
from lap.serve.policy import Policy
from lap.serve.protocol import (
    MIN_TOKEN_CHARS,
    ProtocolError,
    ServeError,
    check_token,
    error_text,
    pack,
    unpack,
    ws_url,
)

log = logging.getLogger(__name__)

AUTH_SCHEMES = ("bearer", "api-key")
"""Authorization header schemes accepted (ours, and openpi's client's `Api-Key`)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, token: str | None, cfg: ServeConfig) -> None:
    """Refuse to expose an unauthenticated policy beyond this machine unless the config says so."""
    if not is_loopback(host) and not token and not cfg.allow_remote_without_token:
        raise ValueError(
            f"serve.host {host!r} is not loopback and no token is set (${cfg.token_env}); set a token, bind "
            "127.0.0.1, or set serve.allow_remote_without_token: true"
        )


def server_token(cfg: ServeConfig, environ: dict[str, str] | None = None) -> str | None:
    """The token from $cfg.token_env (None when unset or empty), checked as PolicyServer checks it."""
    token = (environ if environ is not None else os.environ).get(cfg.token_env)
    return check_token(token, name=f"${cfg.token_env}", min_chars=MIN_TOKEN_CHARS)


def _token_of(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.strip().partition(" ")
    return value.strip() if scheme.lower() in AUTH_SCHEMES else None


@dataclasses.dataclass
class _Job:
    request: Any
    future: asyncio.Future
    queued: float  # time.monotonic() when queued


@dataclasses.dataclass
class _Client:
    """What the server tracks of one open connection."""

    ws: ServerConnection
    last_valid: float  # time.monotonic() of the last valid request (or of the opening)
    invalid_streak: int = 0  # bad_request answers since the last valid request


@dataclasses.dataclass
class ServerStats:
    """Counters since start (read from other threads for logs and tests)."""

    connections: int = 0
    requests: int = 0
    errors: int = 0
    batches: int = 0
    abandoned: int = 0  # requests skipped because their connection closed before the policy ran them
    evicted: int = 0  # connections closed to make room for a new client


def dual_stack_socket(host: str, port: int) -> socket.socket | None:
    """A listening socket on [::]:port that accepts IPv4 too, when `host` is the IPv6 wildcard and the system
    supports it (asyncio would set IPV6_V6ONLY on it: ws://127.0.0.1 would be refused); None otherwise."""
    try:
        wildcard = ipaddress.ip_address(host.strip("[]")) == ipaddress.IPv6Address("::")
    except ValueError:
        return None
    if not wildcard or not socket.has_dualstack_ipv6():
        return None
    return socket.create_server(("::", port), family=socket.AF_INET6, dualstack_ipv6=True)


class _Connection(ServerConnection):
    """A websocket connection that the PolicyServer tracks while its opening handshake is pending."""

    def __init__(self, *args: Any, owner: PolicyServer, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._owner = owner

    async def handshake(self, *args: Any, **kwargs: Any) -> None:
        self._owner._handshake_started(self)
        try:
            await super().handshake(*args, **kwargs)
        finally:
            self._owner._pending.pop(self, None)


class PolicyServer:
    """Serves `policy` on cfg.host:cfg.port until stopped."""

    def __init__(self, policy: Policy, cfg: ServeConfig, *, token: str | None = None) -> None:
        token = check_token(token, name=f"${cfg.token_env}", min_chars=MIN_TOKEN_CHARS)
        check_exposure(cfg.host, token, cfg)
        self.policy, self.cfg, self._token = policy, cfg, token
        self.stats = ServerStats()
        self._open: dict[ServerConnection, _Client] = {}  # websocket connections holding a slot
        self._closing: set[asyncio.Task] = set()  # close handshakes of evicted connections
        self._pending: dict[_Connection, None] = {}  # handshakes in progress, oldest first
        self._batched = cfg.max_batch_size > 1 and callable(getattr(policy, "infer_batch", None))
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lap-policy")
        self._metadata = {
            **policy.metadata,
            "max_message_bytes": self.max_message_bytes,
            "max_batch_size": cfg.max_batch_size if self._batched else 1,
            "auth": self._token is not None,
        }

    @property
    def max_message_bytes(self) -> int:
        return int(self.cfg.max_message_mb * 2**20)

    # -- lifecycle --------------------------------------------------------------------------------

    async def run(self, *, ready: Callable[[str, int], None] | None = None, stop: asyncio.Event | None = None) -> None:
        """Warm up, bind, call ready(host, port), serve until `stop` is set (forever without one)."""
        loop = asyncio.get_running_loop()
        warmup = getattr(self.policy, "warmup", None)
        if self.cfg.warmup and callable(warmup):
            start = time.perf_counter()
            await loop.run_in_executor(self._executor, warmup)
            log.info("warm-up inference took %.0f ms", 1000 * (time.perf_counter() - start))
        queue: asyncio.Queue[_Job] = asyncio.Queue()
        worker = asyncio.create_task(self._worker(queue))
        sock = dual_stack_socket(self.cfg.host, self.cfg.port)
        try:
            async with serve(
                lambda ws: self._handler(ws, queue),
                None if sock else self.cfg.host,
                None if sock else self.cfg.port,
                sock=sock,
                process_request=self._process_request,
                max_size=self.max_message_bytes,
                max_queue=self.cfg.max_queued_frames,
                compression=None,
                open_timeout=self.cfg.handshake_timeout_s,
                close_timeout=self.cfg.handshake_timeout_s,
                ping_interval=self.cfg.keepalive_s,
                ping_timeout=self.cfg.keepalive_s,
                create_connection=functools.partial(_Connection, owner=self),
            ) as server:
                host, port = server.sockets[0].getsockname()[:2]
                log.info("serving on %s (auth %s)", ws_url(host, port), "on" if self._token else "off")
                if self._token is None and not is_loopback(self.cfg.host):
                    log.warning(
                        "serving on %s WITHOUT A TOKEN (serve.allow_remote_without_token): anyone on the network "
                        "who can reach this port can drive the robot; set $%s to require one",
                        ws_url(host, port), self.cfg.token_env,
                    )  # fmt: skip
                if ready is not None:
                    ready(host, port)
                await (stop.wait() if stop is not None else server.serve_forever())
        finally:
            worker.cancel()
            self._executor.shutdown(wait=True, cancel_futures=True)

    def serve_forever(self) -> None:
        """Blocking, in the main thread; SIGINT (Ctrl-C) or SIGTERM stops it after closing the connections."""

        async def main() -> None:
            stop = asyncio.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                asyncio.get_running_loop().add_signal_handler(sig, stop.set)
            await self.run(stop=stop)

        asyncio.run(main())
        log.info("stopped after %d requests (%d errors)", self.stats.requests, self.stats.errors)

    # -- HTTP side: health, auth, capacity --------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if urlsplit(request.path).path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._token is not None:
            given = _token_of(request.headers.get("Authorization"))
            if given is None or not hmac.compare_digest(given.encode(), self._token.encode()):
                log.warning("refused %s: missing or wrong token", connection.remote_address)
                response = connection.respond(http.HTTPStatus.UNAUTHORIZED, "unauthorized: missing or wrong token\n")
                response.headers["WWW-Authenticate"] = "Bearer"
                return response
        if len(self._open) >= self.cfg.max_clients and not self._evict_one(connection):
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, f"overloaded: {self.cfg.max_clients} clients connected\n"
            )
        return None

    def _evict_one(self, newcomer: ServerConnection) -> bool:
        """Free the slot of the connection whose last request was invalid and that has gone longest without a
        valid one (close 1008); False when every connection's last request was valid (or it sent none yet)."""
        unproven = [c for c in self._open.values() if c.invalid_streak > 0]
        if not unproven:
            return False
        victim = min(unproven, key=lambda c: c.last_valid)
        del self._open[victim.ws]
        self.stats.evicted += 1
        log.warning("closing %s (its last %d requests were invalid) to serve %s", victim.ws.remote_address,
                    victim.invalid_streak, newcomer.remote_address)  # fmt: skip
        task = asyncio.get_running_loop().create_task(
            victim.ws.close(1008, f"closed for a new client: the last {victim.invalid_streak} requests were invalid")
        )
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)
        return True

    def _handshake_started(self, connection: _Connection) -> None:
        self._pending[connection] = None
        while len(self._pending) > self.cfg.max_pending_handshakes:
            oldest = next(iter(self._pending))
            del self._pending[oldest]
            log.warning("dropped %s: %d handshakes pending", oldest.remote_address, self.cfg.max_pending_handshakes)
            oldest.transport.abort()

    # -- websocket side ---------------------------------------------------------------------------

    async def _handler(self, ws: ServerConnection, queue: asyncio.Queue[_Job]) -> None:
        client = self._open[ws] = _Client(ws, time.monotonic())
        self.stats.connections += 1
        log.info("connection from %s opened", ws.remote_address)
        closed = asyncio.ensure_future(ws.wait_closed())
        close: tuple[int, str] | None = None
        try:
            await ws.send(pack(self._metadata))
            prev_total = None
            while (close := self._close_reason(client)) is None:
                try:
                    async with asyncio.timeout(self._idle_left(client)):
                        frame = await ws.recv()
                except TimeoutError:
                    continue  # _close_reason says it is idle
                received = time.monotonic()
                answer = await self._answer(frame, queue, prev_total, closed)
                if answer is None:
                    log.info("connection from %s closed before its answer: dropped", ws.remote_address)
                    break
                reply, valid = answer
                if valid:
                    client.last_valid, client.invalid_streak = received, 0
                else:
                    client.invalid_streak += 1
                await ws.send(reply)
                prev_total = time.monotonic() - received
        except websockets.ConnectionClosed as exc:
            log.info("connection from %s closed: %s", ws.remote_address, exc)
        finally:
            self._open.pop(ws, None)  # before the close handshake: a silent peer must not hold the slot through it
            closed.cancel()
        if close is not None:
            log.info("closing the connection from %s: %s", ws.remote_address, close[1])
            await ws.close(*close)

    def _idle_left(self, client: _Client) -> float | None:
        """Seconds until the connection counts as idle (no valid request for idle_timeout_s); None: never."""
        if self.cfg.idle_timeout_s is None:
            return None
        return client.last_valid + self.cfg.idle_timeout_s - time.monotonic()

    def _close_reason(self, client: _Client) -> tuple[int, str] | None:
        """(close code, reason) when the connection has lost its slot: idle (junk frames do not count), too many
        invalid requests in a row; None while it may go on. Checked before each read, so a client that always
        has a frame queued cannot outrun the deadline."""
        left = self._idle_left(client)
        if left is not None and left <= 0:
            return 1000, f"idle for more than {self.cfg.idle_timeout_s:g} s (no valid request)"
        limit = self.cfg.max_invalid_requests
        if limit is not None and client.invalid_streak >= limit:
            return 1008, f"{client.invalid_streak} invalid requests in a row"
        return None

    async def _answer(
        self, frame: str | bytes, queue: asyncio.Queue[_Job], prev_total: float | None, closed: asyncio.Future
    ) -> tuple[bytes | str, bool] | None:
        """(the reply, whether the request was valid: not a bad_request), or None when the connection closed
        while the request waited (its job is cancelled: the worker skips it)."""
        self.stats.requests += 1
        try:
            if isinstance(frame, str):
                raise ProtocolError("expected a binary msgpack frame, got a text frame")
            job = _Job(unpack(frame), asyncio.get_running_loop().create_future(), time.monotonic())
            await queue.put(job)
            await asyncio.wait((job.future, closed), return_when=asyncio.FIRST_COMPLETED)
            if not job.future.done():
                job.future.cancel()
                return None
            result, timing = job.future.result()
            if isinstance(result, ServeError):
                raise result
            if not isinstance(result, dict):
                raise ServeError(f"the policy returned {type(result).__name__}, expected a dict", kind="internal")
            if prev_total is not None:
                timing["prev_total_ms"] = round(prev_total * 1000.0, 3)
            return pack({**result, "server_timing": timing}), True
        except ServeError as exc:
            self.stats.errors += 1
            log.info("request failed (%s): %s", exc.kind, exc)
            return error_text(exc.kind, str(exc)), exc.kind != "bad_request"
        except TypeError as exc:  # a response value msgpack cannot carry
            self.stats.errors += 1
            log.exception("could not encode the response")
            return error_text("internal", f"could not encode the response: {exc}"), True

    async def _worker(self, queue: asyncio.Queue[_Job]) -> None:
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await queue.get()]
            if self._batched:
                deadline = loop.time() + self.cfg.batch_timeout_ms / 1000.0
                while len(jobs) < self.cfg.max_batch_size and (left := deadline - loop.time()) > 0:
                    try:
                        jobs.append(await asyncio.wait_for(queue.get(), left))
                    except TimeoutError:
                        break
            live = [j for j in jobs if not j.future.done()]  # a done future here: its client left, nobody reads it
            self.stats.abandoned += len(jobs) - len(live)
            if not live:
                continue
            jobs = live
            started = time.monotonic()
            try:
                results = await loop.run_in_executor(self._executor, self._infer, [j.request for j in jobs])
            except RuntimeError as exc:  # the executor is shutting down: answer rather than leave clients hanging
                results = [_internal(exc)] * len(jobs)
            infer_ms = round((time.monotonic() - started) * 1000.0, 3)
            self.stats.batches += 1
            for job, result in zip(jobs, results, strict=True):
                timing = {"infer_ms": infer_ms, "queue_ms": round((started - job.queued) * 1000.0, 3)}
                if not job.future.done():
                    job.future.set_result((result, {**timing, "batch_size": len(jobs)}))

    def _infer(self, requests: Sequence[Any]) -> list[dict[str, Any] | ServeError]:
        """In the policy thread: each request's response or its error (never raises)."""
        try:
            if self._batched and len(requests) > 1:
                return list(self.policy.infer_batch(requests))
            return [self._infer_one(r) for r in requests]
        except Exception as exc:  # a bug in infer_batch: every request of the batch fails, the server lives on
            log.exception("policy.infer_batch failed")
            return [_internal(exc)] * len(requests)

    def _infer_one(self, request: Any) -> dict[str, Any] | ServeError:
        try:
            return self.policy.infer(request)
        except ServeError as exc:
            return exc
        except Exception as exc:
            log.exception("policy.infer failed")
            return _internal(exc)


def _internal(exc: Exception) -> ServeError:
    return ServeError(f"{type(exc).__name__}: {exc} (traceback in the server log)", kind="internal")


class RunningServer:
    """A PolicyServer on its own event loop in a background thread (tests, benchmarks, the sim adapter).

    Use as a context manager; `url` is where clients connect.
    """

    def __init__(self, policy: Policy, cfg: ServeConfig, *, token: str | None = None, timeout_s: float = 120.0):
        self.server = PolicyServer(policy, cfg, token=token)
        self.host, self.port = cfg.host, cfg.port
        self._timeout_s = timeout_s
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="lap-serve", daemon=True)

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    def _main(self) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.run(ready=self._on_ready, stop=self._stop)

        try:
            asyncio.run(main())
        except BaseException as exc:  # reported to the starting thread
            self._error = exc
            self._ready.set()

    def _on_ready(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._ready.set()

    def start(self) -> RunningServer:
        self._thread.start()
        if not self._ready.wait(self._timeout_s):
            raise TimeoutError(f"the policy server did not start within {self._timeout_s:g} s")
        if self._error is not None:
            raise RuntimeError(f"the policy server failed to start: {self._error}") from self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=30)

    def __enter__(self) -> RunningServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
