"""The Ray task runner the stages share: fn(item) for every item as one Ray task each (a local instance, or the
cluster at $RAY_ADDRESS), or in this process; one Ray instance kept up across a stage's calls."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

log = logging.getLogger(__name__)

START_ATTEMPTS = 3
"""Tries of a local Ray start-up: Ray waits 30 s for its raylet to register (a constant of ray/_private/node.py),
which a loaded machine can miss; each retry waits that long again."""
LOCAL_HINT = (
    "run the stage in this process instead: set `executor: local` in its params.yaml section "
    "(`dvc repro` / `dvc exp run -S <section>.executor=local`; `lap stats|shards build|train ... --executor local`), "
    "or start a head once (`lap ray start`) and export RAY_ADDRESS"
)


def start_ray(**init_kwargs: Any) -> None:
    """ray.init: join $RAY_ADDRESS, else start a local instance with `init_kwargs`, retrying a start-up that
    fails (on a loaded machine Ray's raylet can miss its 30 s registration window) up to START_ATTEMPTS times.
    The last failure is raised with how to run the stage without Ray."""
    import ray

    if os.environ.get("RAY_ADDRESS"):
        init_kwargs = {k: v for k, v in init_kwargs.items() if k in ("log_to_driver", "logging_level")}
    for attempt in range(1, START_ATTEMPTS + 1):
        try:
            ray.init(**init_kwargs)
            return
        except Exception as exc:  # Ray raises a bare Exception for the raylet timeout
            with contextlib.suppress(Exception):
                ray.shutdown()  # the half-started processes of this try
            if attempt == START_ATTEMPTS:
                where = os.environ.get("RAY_ADDRESS") or "a local instance"
                raise RuntimeError(
                    f"Ray did not start ({where}) after {START_ATTEMPTS} tries; the last: {exc}. To {LOCAL_HINT}"
                ) from exc
            log.warning("Ray start-up failed (try %d of %d): %s; trying again", attempt, START_ATTEMPTS, exc)
            time.sleep(2.0 * attempt)


def run_tasks(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    executor: str,
    num_cpus: int | None = None,
    desc: str = "tasks",
    progress: bool = True,
) -> list[R]:
    """fn(item) for every item, results in item order: one Ray task per item, or in this process.

    With executor "ray" a local Ray instance is started with `num_cpus` unless Ray is already
    initialized or RAY_ADDRESS points at a cluster. At most twice the cluster's CPUs are in flight,
    so results (small summaries; the data goes through files) never pile up in the object store.
    """
    from tqdm import tqdm

    bar = tqdm(total=len(items), desc=desc, disable=not progress, unit="task", dynamic_ncols=True)
    try:
        if executor == "local":
            out = []
            for item in items:
                out.append(fn(item))
                bar.update()
            return out
        if executor != "ray":
            raise ValueError(f"executor: expected 'ray' or 'local', got {executor!r}")
        return _run_ray(fn, items, num_cpus, bar)
    finally:
        bar.close()


@contextlib.contextmanager
def task_runtime(executor: str, num_cpus: int | None = None) -> Iterator[None]:
    """Keep one Ray instance up across several run_tasks calls of a stage (local: nothing to do).

    Starts a local instance with `num_cpus`, or joins $RAY_ADDRESS; a Ray already initialized by the
    caller (a Ray job, a test) is used as it is and left running.
    """
    if executor != "ray":
        yield
        return
    import ray

    started = not ray.is_initialized()
    if started:
        start_ray(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def _run_ray(fn: Callable[[T], R], items: Sequence[T], num_cpus: int | None, bar: Any) -> list[R]:
    import ray

    with task_runtime("ray", num_cpus):
        # Tasks are idempotent (deterministic outputs, atomic writes, markers), so a lost node is retried.
        remote = ray.remote(num_cpus=1, max_retries=2)(fn)
        limit = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        results: dict[int, R] = {}
        pending: dict[Any, int] = {}
        queue = iter(enumerate(items))
        for index, item in queue:
            pending[remote.remote(item)] = index
            if len(pending) >= limit:
                break
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(done[0])
            results[index] = ray.get(done[0])
            bar.update()
            nxt = next(queue, None)
            if nxt is not None:
                pending[remote.remote(nxt[1])] = nxt[0]
        return [results[i] for i in range(len(items))]
