"""Policy-serving latency and rate on this machine, per preset (random weights), measured in one run:

- in process (LapPolicy.infer: request parsing, resize + JPEG, tokenization, 10 Euler steps, safety),
  with the prefix key/value cache and without it, in float32 and bfloat16;
- through the websocket server on loopback with one client (msgpack round trip included);
- N concurrent clients for a bounded time, without and with request batching: total Hz, per-request
  p50/p99 and the error count (must be 0).

Latencies are per request (p50/p99 over every request of the window); Hz is requests completed per
second of wall clock. `vs base` is each row's Hz over the first row's (in process, no cache, float32).
The device is detected (cuda when available). On a GPU, `--preset lap-3b` runs the paper's model
size; the goal is >= 50 Hz on one H100 (twice the paper's 25 Hz on an RTX 4090).

    .venv/bin/python benchmarks/serve.py [--preset tiny --preset small] [--seconds 3] [--clients 4]
    .venv/bin/python benchmarks/serve.py --preset lap-3b [--compile]        # on a GPU
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from lap.config import SafetyConfig, ServeConfig
from lap.serve.client import PolicyClient
from lap.serve.policy import LapPolicy, resolve_device
from lap.serve.request import example_request
from lap.serve.server import RunningServer
from lap.serve.untrained import build_untrained_policy

CPU_PRESETS = ("tiny", "small")
GOAL_HZ = 50.0


@dataclasses.dataclass
class Row:
    preset: str
    mode: str
    dtype: str
    cache: bool
    clients: int
    latencies_ms: list[float]
    seconds: float
    errors: int = 0

    @property
    def hz(self) -> float:
        return len(self.latencies_ms) / self.seconds


def timed_loop(call: Callable[[int], Any], seconds: float, min_requests: int = 5) -> tuple[list[float], float, int]:
    """Call until `seconds` have passed (at least min_requests times): (latencies ms, wall seconds, errors)."""
    latencies, errors, start = [], 0, time.perf_counter()
    i = 0
    while time.perf_counter() - start < seconds or i < min_requests:
        t0 = time.perf_counter()
        try:
            call(i)
            latencies.append(1000.0 * (time.perf_counter() - t0))
        except Exception:  # counted: the load test must report them, not stop at the first
            errors += 1
        i += 1
    return latencies, time.perf_counter() - start, errors


def serve_config(args: argparse.Namespace, dtype: str, cache: bool = True, batch: int = 1) -> ServeConfig:
    return ServeConfig(
        port=0,
        device=args.device,
        compute_dtype=dtype,
        use_cache=cache,
        num_steps=args.num_steps,
        compile=args.compile,
        compile_mode=args.compile_mode,
        max_batch_size=batch,
        batch_timeout_ms=args.batch_timeout_ms,
        warmup=False,
        safety=SafetyConfig(),
    )


@functools.cache
def _built(preset: str, dtype: str, device: str, num_steps: int, compile_: bool, mode: str) -> LapPolicy:
    args = argparse.Namespace(
        device=device, num_steps=num_steps, compile=compile_, compile_mode=mode, batch_timeout_ms=0.0
    )
    return build_untrained_policy(preset, serve_config(args, dtype))


def policy_for(preset: str, dtype: str, args: argparse.Namespace, cfg: ServeConfig) -> LapPolicy:
    """One model per (preset, dtype), built once; each row wraps it with its own serve settings."""
    base = _built(preset, dtype, args.device, args.num_steps, args.compile, args.compile_mode)
    return LapPolicy(base.model, base.tokenizer, base.norm, cfg=cfg, info=base.info)


def requests_for(policy: Any, n: int = 8) -> list[dict[str, Any]]:
    return [example_request(policy.metadata, seed=i) for i in range(n)]


def warm(call: Callable[[int], Any], n: int) -> None:
    for i in range(n):
        call(i)


def in_process(preset: str, dtype: str, cache: bool, args: argparse.Namespace) -> Row:
    policy = policy_for(preset, dtype, args, serve_config(args, dtype, cache))
    reqs = requests_for(policy)

    def call(i: int) -> Any:
        return policy.infer(reqs[i % len(reqs)])

    warm(call, args.warmup)
    lat, secs, errors = timed_loop(call, args.seconds)
    return Row(preset, "in process", policy.model.config.compute_dtype, cache, 1, lat, secs, errors)


def through_server(preset: str, dtype: str, args: argparse.Namespace, clients: int, batch: int) -> Row:
    cfg = serve_config(args, dtype, True, batch)
    policy = policy_for(preset, dtype, args, cfg)
    reqs = requests_for(policy)
    window = args.load_seconds if clients > 1 else args.seconds
    if args.compile:
        policy.warmup()  # every batch size the server can form, as `warmup: true` does at start-up
    with RunningServer(policy, cfg) as server:
        conns = [PolicyClient(server.url) for _ in range(clients)]
        try:
            warm(lambda i: conns[0].infer(reqs[i % len(reqs)]), args.warmup)
            start = time.perf_counter()
            with concurrent.futures.ThreadPoolExecutor(clients) as pool:
                results = list(pool.map(lambda c: timed_loop(lambda i: c.infer(reqs[i % len(reqs)]), window), conns))
            wall = time.perf_counter() - start
        finally:
            for c in conns:
                c.close()
    lat = [x for r in results for x in r[0]]
    mode = "server" if clients == 1 else f"server, batch<={batch}" if batch > 1 else "server, no batching"
    return Row(preset, mode, policy.model.config.compute_dtype, True, clients, lat, wall, sum(r[2] for r in results))


def measure(preset: str, args: argparse.Namespace) -> list[Row]:
    """Baseline (no cache, first dtype), the cache in every dtype, then the server rows in the fastest dtype."""
    dtypes = args.dtype or ["float32", "bfloat16"]
    rows = [in_process(preset, dtypes[0], False, args)]
    cached = [in_process(preset, d, True, args) for d in dtypes]
    best = max(cached, key=lambda r: r.hz).dtype
    rows += cached
    if len(dtypes) > 1:
        rows.append(in_process(preset, dtypes[1], False, args))
    rows.append(through_server(preset, best, args, 1, 1))
    rows.append(through_server(preset, best, args, args.clients, 1))
    rows.append(through_server(preset, best, args, args.clients, args.clients))
    return rows


def print_table(rows: list[Row], device: str) -> None:
    print(f"policy serving on {device} (torch {torch.__version__}, {torch.get_num_threads()} threads)")
    head = f"{'preset':8} {'mode':22} {'dtype':9} {'cache':5} {'clients':>7} {'requests':>8} "
    head += f"{'p50 ms':>8} {'p99 ms':>8} {'Hz':>8} {'vs base':>8} {'errors':>6}"
    print(head)
    base: dict[str, float] = {}
    for r in rows:
        base.setdefault(r.preset, r.hz)
        p50, p99 = np.percentile(r.latencies_ms, [50, 99]) if r.latencies_ms else (np.nan, np.nan)
        print(
            f"{r.preset:8} {r.mode:22} {r.dtype:9} {'on' if r.cache else 'off':5} {r.clients:>7} "
            f"{len(r.latencies_ms):>8} {p50:>8.1f} {p99:>8.1f} {r.hz:>8.1f} "
            f"{r.hz / base[r.preset]:>7.2f}x {r.errors:>6}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", action="append", help="Preset (repeatable); default: tiny and small.")
    parser.add_argument("--dtype", action="append", choices=["float32", "bfloat16"], help="Default: both.")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--seconds", type=float, default=3.0, help="Window of each single-client row.")
    parser.add_argument("--load-seconds", type=float, default=5.0, help="Window of the concurrent-client rows.")
    parser.add_argument("--clients", type=int, default=4, help="Concurrent clients of the load rows.")
    parser.add_argument("--num-steps", type=int, default=10, help="Euler steps per chunk (reference: 10).")
    parser.add_argument("--batch-timeout-ms", type=float, default=5.0)
    parser.add_argument("--warmup", type=int, default=3, help="Requests before each window.")
    parser.add_argument("--compile", action="store_true", help="torch.compile the joint layers (GPU option).")
    parser.add_argument("--compile-mode", default="default", choices=["default", "reduce-overhead"])
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: 1 on cpu).")
    args = parser.parse_args()
    device = resolve_device(args.device).type
    # One thread on CPU by default: on a shared 2-core machine OpenMP's spin-waiting threads make the CPU
    # presets several times slower and the percentiles meaningless (see benchmarks/model.py).
    threads = args.threads or (1 if device == "cpu" else None)
    if threads:
        torch.set_num_threads(threads)
    rows = [row for preset in args.preset or CPU_PRESETS for row in measure(preset, args)]
    print_table(rows, device)
    if device == "cuda":
        for r in rows:
            if r.preset == "lap-3b" and r.mode == "in process" and r.cache:
                verdict = "meets" if r.hz >= GOAL_HZ else "misses"
                print(
                    f"lap-3b {r.dtype}: {r.hz:.1f} Hz {verdict} the {GOAL_HZ:g} Hz goal "
                    f"on {torch.cuda.get_device_name()}"
                )
    errors = sum(r.errors for r in rows)
    if errors:
        print(f"FAILED: {errors} requests failed", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
