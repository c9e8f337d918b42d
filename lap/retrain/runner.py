"""One scheduled retrain, start to finish, under the lock:

    1. refresh the sources: `dvc repro --force --single-item <refresh_stage>` (the fetch stage re-lists them);
    2. detect new or changed data (changes.py); none: record "no new data" and stop, training nothing;
    3. `dvc repro <targets>`: the pipeline reruns whatever the new data touches;
    4. register the model the training manifest names (its run's `checkpoint/` artifacts) as a new version
       with alias `challenger`;
    5. evaluate challenger and champion, both downloaded from the registry, on the same fixed evaluation;
    6. gate (gate.py); passed: `champion` moves to the challenger, the old champion becomes `previous-champion`;
    7. record the decision as version tags, as an MLflow run (experiment <prefix>-retrain) and as JSON
       (<out_dir>/decision.json and decisions/<retrain id>.json); store the data state that was consumed.

A failure at any step records a `failed` decision and leaves the state as it was, so the next run
retries; a challenger whose evaluation failed stays `pending` and is evaluated again then.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from lap import tracking
from lap.config import Params, RetrainConfig, RetrainEvalConfig
from lap.files import atomic_write_json
from lap.retrain import changes
from lap.retrain.evaluation import Evaluation, evaluate_checkpoint
from lap.retrain.gate import GateResult, decide
from lap.retrain.lock import hold_lock

log = logging.getLogger(__name__)

DECISION_FORMAT = "lap.retrain-decision/1"
CHECKPOINT_ARTIFACT = "checkpoint"  # where lap.train.driver logs a run's checkpoint files
EXIT_OK, EXIT_FAILED, EXIT_CONFIG, EXIT_REJECTED, EXIT_LOCKED = 0, 1, 2, 3, 75  # 75: EX_TEMPFAIL, try again later
_MAX_TAG = 4000


@dataclasses.dataclass(frozen=True)
class RetrainPaths:
    out_dir: Path
    lock: Path

    @classmethod
    def of(cls, cfg: RetrainConfig, repo: Path) -> RetrainPaths:
        out = _abs(cfg.out_dir, repo)
        return cls(out_dir=out, lock=_abs(cfg.lock_file, repo) if cfg.lock_file else out / "retrain.lock")

    @property
    def state(self) -> Path:
        return self.out_dir / "state.json"

    @property
    def decision(self) -> Path:
        return self.out_dir / "decision.json"

    def history(self, retrain_id: str) -> Path:
        return self.out_dir / "decisions" / f"{retrain_id}.json"

    def work(self, retrain_id: str) -> Path:
        return self.out_dir / "work" / retrain_id


def _abs(path: str, repo: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else repo / p


def _now() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def new_retrain_id() -> str:
    """UTC time to the microsecond (runs are serialized by the lock, so this is unique)."""
    return dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")


def exit_code(record: dict[str, Any], cfg: RetrainConfig) -> int:
    """0 for no new data, promoted and (unless fail_on_rejection) rejected; 1 for failed; 3 for rejected."""
    status = record["status"]
    if status == "failed":
        return EXIT_FAILED
    if status == "rejected" and cfg.fail_on_rejection:
        return EXIT_REJECTED
    return EXIT_OK


# -- the run -------------------------------------------------------------------------------------------------


def run_retrain(params: Params, repo: Path) -> dict[str, Any]:
    """Run one retrain in `repo` (the DVC project) and return its decision record; RetrainLocked if one runs."""
    repo = repo.resolve()
    paths = RetrainPaths.of(params.retrain, repo)
    with hold_lock(paths.lock):
        retrain_id = new_retrain_id()
        record: dict[str, Any] = {
            "format": DECISION_FORMAT,
            "retrain_id": retrain_id,
            "started_at": _now(),
            "targets": list(params.retrain.targets),
            "git_sha": tracking.lineage_tags(repo).get("git_sha"),
        }
        run = _Run(params, repo, paths, record)
        try:
            run.execute()
        except Exception as exc:  # recorded as a failed decision (exit 1); the traceback goes to the log
            log.exception("retrain %s failed during %s", retrain_id, record.get("phase"))
            run.fail(exc)
        record["finished_at"] = _now()
        _write_decision(paths, record)
    log.info("retrain %s: %s: %s", retrain_id, record["status"], " | ".join(record.get("reasons", [])))
    return record


def _write_decision(paths: RetrainPaths, record: dict[str, Any]) -> None:
    atomic_write_json(paths.history(record["retrain_id"]), record)
    atomic_write_json(paths.decision, record)


class _Run:
    """The steps of one retrain, sharing its record."""

    def __init__(self, params: Params, repo: Path, paths: RetrainPaths, record: dict[str, Any]) -> None:
        self.params, self.cfg, self.repo, self.paths, self.record = params, params.retrain, repo, paths, record
        self.registry: tracking.ModelRegistry | None = None
        self.version: str | None = None

    def phase(self, name: str) -> None:
        self.record["phase"] = name
        log.info("retrain %s: %s", self.record["retrain_id"], name)

    def execute(self) -> None:
        if not self.params.tracking.enabled:
            raise ValueError("retrain needs tracking.enabled: true (the MLflow registry holds champion and challenger)")
        change = self.detect()
        if not change.changed:
            previous = changes.DataState.read(self.paths.state)
            self.record |= {
                "status": "no_new_data",
                "validation_status": None,
                "reasons": [f"no new or changed data since retrain {previous.retrain_id if previous else None}"],
                "data_checksum": change.now.data_checksum,
            }
            self.record.pop("phase", None)
            return
        self.phase("dvc repro")
        changes.run_dvc(self.repo, ["repro", *self.cfg.targets])
        data = self.data_state()
        self.record["data_checksum"] = data.data_checksum
        self.gate_new_model()
        data.write(self.paths.state)  # consumed: the next run retrains only on newer data

    def fail(self, exc: BaseException) -> None:
        phase = self.record.get("phase", "start")
        self.record |= {"status": "failed", "reasons": [f"{phase} failed: {type(exc).__name__}: {exc}"]}
        if self.registry is not None and self.version is not None:
            try:  # the version stays pending: the next run evaluates it again
                self.registry.set_version_tags(self.version, {"retrain_error": str(exc)[:_MAX_TAG]})
            except Exception:  # the registry itself may be what failed
                log.warning("could not tag version %s with the error", self.version, exc_info=True)

    # -- 1-2: detection ----------------------------------------------------------------------------------

    def data_state(self) -> changes.DataState:
        manifest = _abs(self.cfg.source_manifest, self.repo) if self.cfg.source_manifest else None
        exclude = (self.cfg.refresh_stage,) if self.cfg.refresh_stage else ()
        return changes.current_state(self.repo, manifest, self.cfg.data_stages, exclude, self.record["retrain_id"])

    def detect(self) -> changes.DataChange:
        if self.cfg.refresh_stage:
            self.phase(f"refresh sources (stage {self.cfg.refresh_stage})")
            changes.run_dvc(self.repo, ["repro", "--force", "--single-item", self.cfg.refresh_stage])
        self.phase("detect changes")
        status = changes.stage_status(self.repo, self.cfg.data_stages)
        change = changes.detect(self.data_state(), changes.DataState.read(self.paths.state), status)
        self.record |= {"changes": list(change.reasons), "source_checksum": change.now.source_checksum}
        for reason in change.reasons:
            log.info("data changed: %s", reason)
        return change

    # -- 4-7: the new model ------------------------------------------------------------------------------

    def gate_new_model(self) -> None:
        self.registry = registry = tracking.ModelRegistry(self.params.tracking, base_dir=self.repo)
        self.phase("register the challenger")
        candidate = read_model_manifest(_abs(self.cfg.model_manifest, self.repo))
        self.version = version = self.challenger_version(candidate)
        registry.set_alias(tracking.ALIAS_CHALLENGER, version)
        champion = registry.version_for(tracking.ALIAS_CHAMPION)
        self.record |= {"challenger": {"version": version, **candidate}, "champion_before": champion}
        challenger_eval, champion_eval = self.evaluate(version, champion)
        self.phase("gate")
        result = decide(challenger_eval, champion_eval, self.cfg.gate)
        self.record |= {
            "status": "promoted" if result.passed else "rejected",
            "validation_status": "passed" if result.passed else "failed",
            "compared_to": result.compared_to,
            "reasons": result.reasons,
            "gate": result.to_dict(),
            "metrics": {
                "challenger": challenger_eval.to_dict(),
                "champion": None if champion_eval is None else champion_eval.to_dict(),
            },
        }
        self.phase("record the decision")
        run_id = self.record["mlflow_run_id"] = self.start_run(challenger_eval, champion_eval, result)
        registry.set_version_tags(version, self.version_tags(result))
        if result.passed:
            self.record["previous_champion"] = registry.promote(version)
        self.record["champion_after"] = registry.version_for(tracking.ALIAS_CHAMPION)
        self.record.pop("phase", None)
        client = tracking.make_client(self.params.tracking, self.repo)
        client.log_dict(run_id, self.record, "decision.json")
        client.set_terminated(run_id, "FINISHED")

    def challenger_version(self, candidate: dict[str, Any]) -> str:
        """A new version from the manifest's run; an undecided (pending) version of that run is reused."""
        assert self.registry is not None
        run_id = candidate["run_id"]
        found = self.registry.client.search_model_versions(f"name='{self.registry.name}' and run_id='{run_id}'")
        if found:
            mv = max(found, key=lambda v: int(v.version))
            status = mv.tags.get("validation_status")
            if status == "pending":
                log.info("version %s of run %s is still undecided: evaluating it again", mv.version, run_id)
                return str(mv.version)
            raise ValueError(
                f"the data changed but `dvc repro {' '.join(self.cfg.targets)}` trained no new model: "
                f"{self.cfg.model_manifest} still names run {run_id}, already version {mv.version} ({status}). "
                "Make the training stage depend on the changed data (e.g. the fetched sources in the stats "
                "stage's deps)"
            )
        tags = {"retrain_id": self.record["retrain_id"], "data_checksum": self.record["data_checksum"]}
        return self.registry.register(run_id, CHECKPOINT_ARTIFACT, tags | {"run_key": str(candidate.get("run_key"))})

    def evaluate(self, version: str, champion: str | None) -> tuple[Evaluation, Evaluation | None]:
        """Both models from the registry (what would be served), through the same evaluation."""
        assert self.registry is not None
        work = self.paths.work(self.record["retrain_id"])
        try:
            results = []
            for role, v in (("challenger", version), ("champion", champion)):
                if v is None:
                    results.append(None)
                    continue
                self.phase(f"evaluate the {role} (version {v})")
                ckpt = self.registry.download(v, work / f"v{v}")
                evaluation = self.resolved_evaluation()
                results.append(evaluate_checkpoint(ckpt, v, evaluation, confidence=self.cfg.gate.confidence))
        finally:
            shutil.rmtree(work, ignore_errors=True)
            if work.parent.is_dir() and not any(work.parent.iterdir()):
                work.parent.rmdir()
        return results[0], results[1]

    def resolved_evaluation(self) -> RetrainEvalConfig:
        """The retrain's evaluation with its closed loop resolved (evaluate's when unset), the gate re-checked."""
        evaluation = self.cfg.evaluation.resolved(self.params.evaluate)
        RetrainConfig.model_validate(self.cfg.model_copy(update={"evaluation": evaluation}).model_dump())
        return evaluation

    def version_tags(self, result: GateResult) -> dict[str, str]:
        r = self.record
        tags = {
            "validation_status": r["validation_status"],
            "compared_to": result.compared_to or "none",
            "reasons": "; ".join(r["reasons"])[:_MAX_TAG],
            "retrain_id": r["retrain_id"],
            "retrain_run_id": str(r.get("mlflow_run_id")),
            "data_checksum": r["data_checksum"],
            "decided_at": _now(),
        }
        if r.get("git_sha"):
            tags["git_sha"] = r["git_sha"]
        for c in result.criteria:
            shown = "none" if c.value is None else f"{c.value:.6g}"
            limit = "none" if c.threshold is None else f"{c.threshold:.6g}"
            tags[f"gate.{c.name}"] = f"{shown} (threshold {limit}): {'passed' if c.passed else 'failed'}"
        return tags

    def start_run(self, challenger: Evaluation, champion: Evaluation | None, result: GateResult) -> str:
        """The decision's MLflow run with both models' metrics and the gate's (the decision JSON comes last)."""
        from mlflow.entities import Metric

        cfg, r = self.params.tracking, self.record
        tags = {
            "stage": "retrain", "retrain_id": r["retrain_id"], "challenger_version": r["challenger"]["version"],
            "compared_to": result.compared_to or "none", "validation_status": r["validation_status"],
            "method": challenger.method,
        }  # fmt: skip
        run_id = tracking.create_run(cfg, f"retrain-{r['retrain_id']}", tags, repo_dir=self.repo)
        client = tracking.make_client(cfg, self.repo)
        values = {f"challenger/{k}": v for k, v in challenger.metrics().items()}
        values |= {f"champion/{k}": v for k, v in (champion.metrics() if champion else {}).items()}
        values["gate/passed"] = float(result.passed)
        if result.paired is not None:
            values |= {"gate/improvement": result.paired.improvement, "gate/p_value": result.paired.p_value()}
        stamp = int(dt.datetime.now(dt.UTC).timestamp() * 1000)
        metrics = [Metric(k, float(v), stamp, 0) for k, v in values.items()]
        for start in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[start : start + 1000])
        return run_id


def read_model_manifest(path: Path) -> dict[str, Any]:
    """The training stage's manifest: MLflow run id, checkpoint path, method, preset, run key, step."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the training manifest (retrain.model_manifest): {exc}") from None
    if not isinstance(doc, dict) or not doc.get("mlflow_run_id"):
        raise ValueError(f"{path}: no mlflow_run_id (was the training stage run with tracking.enabled: true?)")
    keys = ("checkpoint", "method", "preset", "run_key", "step")
    return {"run_id": doc["mlflow_run_id"], "manifest": str(path), **{k: doc.get(k) for k in keys}}
