"""What the reader fuzz tests run in a separate process (a decoder can hang or crash): read a whole source.

`read_source` is called in a spawned worker (tests/unit/test_reader_fuzz.py); `Sandbox` runs it with a
time limit and replaces a worker that hung or died, so the test reports the example instead of hanging.
"""

from __future__ import annotations

import multiprocessing
import traceback
from typing import Any


def read_source(path: str) -> tuple[str, str]:
    """("ok", what was read), ("DatasetError", message), or ("escaped", the exception and its traceback)."""
    from lap.data.errors import DatasetError
    from lap.data.readers import rlds
    from lap.data.readers.sources import detect_format, iter_raw

    try:
        fmt = detect_format(path)
        splits = rlds.split_names(path) if fmt == "rlds" else ["train"]
        steps = sum(len(raw) for split in splits for raw in iter_raw(path, fmt, split, with_images=True))
        return "ok", f"{fmt}: {steps} steps"
    except DatasetError as exc:
        return "DatasetError", str(exc)
    except BaseException as exc:  # the harness reports anything else to the test, which fails on it
        return "escaped", f"{type(exc).__module__}.{type(exc).__name__}: {exc}\n{traceback.format_exc()}"


class Sandbox:
    """One spawned worker process; `run` gives up after `timeout_s` and starts a fresh worker."""

    def __init__(self) -> None:
        self._context = multiprocessing.get_context("spawn")
        self._pool = self._context.Pool(1)

    def run(self, fn: Any, *args: Any, timeout_s: float) -> Any:
        try:
            return self._pool.apply_async(fn, args).get(timeout=timeout_s)
        except multiprocessing.TimeoutError:
            self._pool.terminate()
            self._pool = self._context.Pool(1)
            raise AssertionError(
                f"{fn.__name__}{args} did not return within {timeout_s:g} s (hung or crashed)"
            ) from None

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()
