"""The Ray task runner the stages share: fn(item) for every item as one Ray task each (a local instance, or the
cluster at $RAY_ADDRESS), or in this process; one Ray instance kept up across a stage's calls."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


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
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=True)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True)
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
