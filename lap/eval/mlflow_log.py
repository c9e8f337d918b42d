"""MLflow layout of an evaluation: one parent run and a child run per evaluated checkpoint.

The evaluate stage is a single driver process, so it logs through the client with explicit run ids
(no mlflow active-run state, which allows one run per process). Layout, in <prefix>-evaluate:

    parent   tag lap.eval.role=parent, params evaluate.*, artifact analyses.json (+ metrics.json)
    children tag lap.eval.role=method  (one per compared method: evaluation.json, embeddings, videos/)
             tag lap.eval.role=scaling / finetune (size family and fine-tuned checkpoints: metrics)

Every run carries the run key of the logical evaluation, so a retried stage reuses its runs.
lap/eval/report.py reads this layout back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from lap.config import TrackingConfig
from lap.eval.report import PARENT_ROLE, ROLE_TAG
from lap.eval.runs import CheckpointRef
from lap.tracking import create_run, flatten_params, make_client, run_name, run_tags, unlogged

logger = logging.getLogger(__name__)


class EvalRuns:
    """The parent run and its children; every method is a no-op when tracking is disabled."""

    def __init__(self, tracking: TrackingConfig, key: str, dataset: str) -> None:
        self.cfg, self.key, self.dataset = tracking, key, dataset
        self.client = make_client(tracking) if tracking.enabled else None
        self.parent: str | None = None
        self.children: dict[str, str] = {}

    def start(self, preset: str, config: BaseModel | None = None) -> str | None:
        """Create (or, for the same key, find) the parent run; log `config` as its params."""
        if self.client is None:
            return None
        tags = run_tags(method="comparison", preset=preset, stage="evaluate", dataset=self.dataset,
                        **{ROLE_TAG: PARENT_ROLE})  # fmt: skip
        self.parent = create_run(self.cfg, run_name("evaluate", preset, self.key[:12]), tags, run_key=self.key)
        if config is not None:
            self._log_params(self.parent, flatten_params(config, "evaluate."))
        return self.parent

    def child(self, name: str, ref: CheckpointRef, role: str, **extra: Any) -> str | None:
        """A child run of the parent for one evaluated checkpoint."""
        if self.client is None:
            return None
        tags = run_tags(method=ref.method, preset=ref.preset, stage="evaluate", dataset=self.dataset,
                        checkpoint=ref.path, source_run_id=ref.run_id or "", **{ROLE_TAG: role}, **extra)  # fmt: skip
        run_id = create_run(self.cfg, run_name(ref.method, ref.preset, name), tags, self.parent,
                            run_key=f"{self.key}.{name}")  # fmt: skip
        self.children[name] = run_id
        return run_id

    @contextlib.contextmanager
    def child_run(self, name: str, ref: CheckpointRef, role: str, **extra: Any) -> Iterator[str | None]:
        """`child` as a context: the run ends FINISHED, or FAILED when the body raises."""
        run_id = self.child(name, ref, role, **extra)
        try:
            yield run_id
        except BaseException:
            self.end(run_id, "FAILED")
            raise
        self.end(run_id)

    def with_experiment(self, ref: CheckpointRef) -> CheckpointRef:
        """The reference with its training run's experiment id (for the report's links), when MLflow has it."""
        if self.client is None or not ref.run_id or ref.experiment_id:
            return ref
        from mlflow.exceptions import MlflowException

        try:
            return dataclasses.replace(ref, experiment_id=self.client.get_run(ref.run_id).info.experiment_id)
        except MlflowException:
            logger.warning("training run %s of %s is not in this MLflow store", ref.run_id, ref.manifest)
            return ref

    def log(
        self, run_id: str | None, metrics: Mapping[str, float], files: Sequence[Path] = (), folder: str | None = None
    ) -> None:
        """Metrics (step 0; those the run already holds, from an earlier run of the same key, are not logged
        again) and files or directories (a directory's contents go under `folder` or its name)."""
        if self.client is None or run_id is None:
            return
        from mlflow.entities import Metric

        now_ms = int(time.time() * 1000)
        batch = unlogged(self.client, run_id, [Metric(k, float(v), now_ms, 0) for k, v in metrics.items()])
        for i in range(0, len(batch), 1000):  # MLflow's batch limit
            self.client.log_batch(run_id, metrics=batch[i : i + 1000])
        for path in files:
            if path.is_dir():
                self.client.log_artifacts(run_id, str(path), folder or path.name)
            elif path.is_file():
                self.client.log_artifact(run_id, str(path), folder)
            else:
                raise FileNotFoundError(f"cannot log {path} to MLflow run {run_id}: no such file or directory")

    def end(self, run_id: str | None, status: str = "FINISHED") -> None:
        if self.client is not None and run_id is not None:
            self.client.set_terminated(run_id, status)

    def _log_params(self, run_id: str, params: dict[str, str]) -> None:
        from mlflow.entities import Param

        logged = self.client.get_run(run_id).data.params
        new = [Param(k, v) for k, v in params.items() if k not in logged]
        for i in range(0, len(new), 100):
            self.client.log_batch(run_id, params=new[i : i + 100])
