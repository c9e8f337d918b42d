"""MLflow tracking: the driver creates runs, rank 0 logs into them, the registry carries aliases.

The split follows how Ray Train retries work. A retried worker group is a new set of processes, so a
run started inside the workers would be a new, orphaned run on every attempt. Instead the driver
creates the run once (`create_run`) and passes its id to the workers; rank 0 reopens it with
`mlflow.start_run(run_id=...)` on every attempt (`Tracker`), so a retry appends to the same run and
metric steps stay continuous. The driver sets the final status (`set_terminated`).

Naming, so that the UI's compare view shows LAP and the baselines side by side: one experiment per
stage family (`lap-pretrain`, `lap-finetune`, ...), run names `<method>-<preset>-<run_id>`, and the
tags method / preset / stage / dataset on every run. Sweeps are a parent run with one child per trial.

mlflow is imported inside the functions: ranks other than 0, disabled configs and the CLI never pay
for it, and nothing happens at import time.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import subprocess
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from pydantic import BaseModel

from lap.config import TrackingConfig

if TYPE_CHECKING:
    from mlflow import MlflowClient

log = logging.getLogger(__name__)

ALIAS_CHAMPION = "champion"
ALIAS_CHALLENGER = "challenger"
ALIAS_PREVIOUS_CHAMPION = "previous-champion"
VALIDATION_STATUSES = ("pending", "passed", "failed")
TERMINAL_STATUSES = ("FINISHED", "FAILED", "KILLED")
RUN_KEY_TAG = "lap.run_key"
PARENT_TAG = "mlflow.parentRunId"

_REMOTE_SCHEMES = ("http://", "https://", "databricks")
_TAG_KEY_UNSAFE = re.compile(r"[^\w./\- :]")
_RUN_KEY = re.compile(r"[\w.:@+-]+")
_MAX_LINEAGE_OUTS = 100


# -- where the store is ------------------------------------------------------------------------------


def resolve_tracking_uri(cfg: TrackingConfig, base_dir: Path | None = None) -> str:
    """`tracking.uri`, else $MLFLOW_TRACKING_URI, else sqlite:///<base_dir>/<store_dir>/mlflow.db."""
    if cfg.uri:
        return cfg.uri
    if env_uri := os.environ.get("MLFLOW_TRACKING_URI"):
        return env_uri
    store = store_path(cfg, base_dir)
    store.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{store / 'mlflow.db'}"


def store_path(cfg: TrackingConfig, base_dir: Path | None = None) -> Path:
    """Absolute local store directory (the SQLite file and artifacts/)."""
    path = Path(cfg.store_dir).expanduser()
    return path if path.is_absolute() else (base_dir or Path.cwd()).resolve() / path


def make_client(cfg: TrackingConfig, base_dir: Path | None = None) -> MlflowClient:
    """A client on the resolved store; the registry lives in the same store."""
    from mlflow import MlflowClient

    uri = resolve_tracking_uri(cfg, base_dir)
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


# -- naming --------------------------------------------------------------------------------------------


def experiment_name(cfg: TrackingConfig, stage: str) -> str:
    """One experiment per stage family, shared by LAP and every baseline."""
    if not stage:
        raise ValueError("stage must be a non-empty string (pretrain, finetune, evaluate, ...)")
    return f"{cfg.experiment_prefix}-{stage}"


def run_name(method: str, preset: str, run_id: str) -> str:
    """`<method>-<preset>-<run_id>`, e.g. `lap-tiny-20260101T000000Z`."""
    return f"{method}-{preset}-{run_id}"


def run_tags(*, method: str, preset: str, stage: str, dataset: str, **extra: Any) -> dict[str, str]:
    """The tags the UI groups and filters on, plus any extra ones."""
    return {"method": method, "preset": preset, "stage": stage, "dataset": dataset} | {
        k: str(v) for k, v in extra.items()
    }


# -- lineage: git sha and dvc.lock ------------------------------------------------------------------


def _git(repo_dir: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(repo_dir), *args], capture_output=True, text=True, timeout=15)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def _lock_outs(lock_path: Path) -> list[dict[str, Any]]:
    """The `outs` entries of every stage in dvc.lock (each a mapping with at least a path), read once."""
    try:
        lock = yaml.safe_load(lock_path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{lock_path}: not valid YAML: {exc}") from None
    stages = lock.get("stages", {}) if isinstance(lock, dict) else None
    if not isinstance(stages, dict):
        raise ValueError(f"{lock_path}: expected a mapping under 'stages', got {type(stages).__name__}")
    return [out for stage in stages.values() for out in ((stage or {}).get("outs") or [])
            if isinstance(out, dict) and "path" in out]  # fmt: skip


def _dvc_out_tags(lock_path: Path, outs: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    tags = {f"dvc.out.{_TAG_KEY_UNSAFE.sub('_', str(out['path']))}": str(out["md5"]) for out in outs if "md5" in out}
    if len(tags) > _MAX_LINEAGE_OUTS:
        log.warning("%s lists %d outs; tagging the first %d", lock_path, len(tags), _MAX_LINEAGE_OUTS)
        tags = dict(list(tags.items())[:_MAX_LINEAGE_OUTS])
    return tags


_MAX_TAG_CHARS = 4000


def _porcelain_paths(status: str) -> list[str]:
    """The paths of `git status --porcelain` lines "XY path" (the new name of a rename; _git strips the first
    line's leading space)."""
    return [line[2:].lstrip().split(" -> ")[-1].strip('"') for line in status.splitlines() if len(line) > 2]


def lineage_tags(repo_dir: Path) -> dict[str, str]:
    """git_sha / git_dirty (or $LAP_GIT_SHA), dvc_lock_md5, `dvc.out.<path>` md5s, dvc_exp; each when present.
    git_dirty counts edits to tracked files other than the pipeline's own records (dvc.lock and its outputs, which
    a run rewrites as it goes); git_dirty_paths names them."""
    tags: dict[str, str] = {}
    lock_path = repo_dir / "dvc.lock"
    outs = _lock_outs(lock_path) if lock_path.is_file() else []
    # what a run of the pipeline itself rewrites in a clean checkout: dvc.lock and the outputs it lists (the
    # git-tracked metrics files); a change there is the run's own record, not an edit to the code it ran
    records = {str(out["path"]) for out in outs} | ({lock_path.name} if lock_path.is_file() else set())
    if sha := _git(repo_dir, "rev-parse", "HEAD"):
        tags["git_sha"] = sha
        changed = _git(repo_dir, "status", "--porcelain", "--untracked-files=no")
        if changed is not None:
            edited = sorted(set(_porcelain_paths(changed)) - records)
            tags["git_dirty"] = "true" if edited else "false"
            if edited:
                tags["git_dirty_paths"] = " ".join(edited)[:_MAX_TAG_CHARS]
    elif sha := os.environ.get("LAP_GIT_SHA"):  # a `ray job submit` working_dir copy has no .git
        tags["git_sha"] = sha
    if lock_path.is_file():
        tags["dvc_lock_md5"] = hashlib.md5(lock_path.read_bytes()).hexdigest()
        tags |= _dvc_out_tags(lock_path, outs)
    if exp := os.environ.get("DVC_EXP_NAME"):  # set by `dvc exp run` for the stage commands
        tags["dvc_exp"] = exp
    return tags


# -- the driver side --------------------------------------------------------------------------------


def _experiment_id(client: MlflowClient, cfg: TrackingConfig, name: str, base_dir: Path | None) -> str:
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(name)
    if exp is None:
        location = None
        if not client.tracking_uri.startswith(_REMOTE_SCHEMES):  # a server picks its own artifact root
            location = (store_path(cfg, base_dir) / "artifacts" / name).as_uri()
        try:
            return client.create_experiment(name, artifact_location=location)
        except MlflowException:  # another driver created it first
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
    if exp.lifecycle_stage != "active":
        raise ValueError(f"MLflow experiment {name!r} is deleted; restore it or set tracking.experiment_prefix")
    return exp.experiment_id


def create_run(
    cfg: TrackingConfig,
    run_name: str,
    tags: Mapping[str, str],
    parent_run_id: str | None = None,
    *,
    experiment: str | None = None,
    run_key: str | None = None,
    repo_dir: Path | None = None,
) -> str:
    """Create the run that workers will reopen, and return its id.

    The experiment is `experiment`, else the parent's, else `<prefix>-<tags["stage"]>`. With `run_key`
    (the pipeline's own id for this logical run) an existing run with the same key is reused, so a
    retried driver does not leave a duplicate. Lineage tags (git sha, dvc.lock) and dvc.lock itself
    (artifact `lineage/dvc.lock`) are added from `repo_dir` (default: the working directory).
    """
    repo_dir = (repo_dir or Path.cwd()).resolve()
    client = make_client(cfg, repo_dir)
    all_tags = lineage_tags(repo_dir) | dict(tags)
    if parent_run_id:
        parent = client.get_run(parent_run_id)
        exp_id = parent.info.experiment_id if experiment is None else None
        all_tags[PARENT_TAG] = parent_run_id
    else:
        exp_id = None
        if experiment is None and not tags.get("stage"):
            raise ValueError(f"run {run_name!r}: pass experiment= or a 'stage' tag (experiments are <prefix>-<stage>)")
    if exp_id is None:
        exp_id = _experiment_id(client, cfg, experiment or experiment_name(cfg, tags["stage"]), repo_dir)
    if run_key:
        if not _RUN_KEY.fullmatch(run_key):
            raise ValueError(f"run_key must match {_RUN_KEY.pattern} (it goes into a search filter), got {run_key!r}")
        all_tags[RUN_KEY_TAG] = run_key
        found = client.search_runs([exp_id], filter_string=f"tags.`{RUN_KEY_TAG}` = '{run_key}'", max_results=1)
        if found:
            log.info("reusing MLflow run %s for run key %s", found[0].info.run_id, run_key)
            return found[0].info.run_id
    run = client.create_run(exp_id, run_name=run_name, tags=all_tags)
    if (repo_dir / "dvc.lock").is_file():
        client.log_artifact(run.info.run_id, str(repo_dir / "dvc.lock"), "lineage")
    log.info("created MLflow run %s (%s) in experiment %s", run.info.run_id, run_name, exp_id)
    return run.info.run_id


def set_terminated(cfg: TrackingConfig, run_id: str, status: str = "FINISHED", base_dir: Path | None = None) -> None:
    """Mark a run finished / failed / killed; the driver calls this once the whole fit is over."""
    if status not in TERMINAL_STATUSES:
        raise ValueError(f"status must be one of {TERMINAL_STATUSES}, got {status!r}")
    make_client(cfg, base_dir).set_terminated(run_id, status)


def unlogged(client: MlflowClient, run_id: str, metrics: Sequence[Any]) -> list[Any]:
    """The mlflow Metrics whose (key, step) the run does not hold yet, so that a rerun of a stage that reuses its
    run (same run key) logs nothing twice."""
    held = client.get_run(run_id).data.metrics  # the keys with any value
    steps: dict[str, dict[int, float]] = {}
    for key in {m.key for m in metrics} & set(held):
        steps[key] = {h.step: h.value for h in client.get_metric_history(run_id, key)}
    fresh = [m for m in metrics if m.step not in steps.get(m.key, {})]
    changed = [m.key for m in metrics if steps.get(m.key, {}).get(m.step, m.value) != m.value]
    if changed:
        log.warning("MLflow run %s keeps its earlier values of %s (this rerun computed others)", run_id, changed[:5])
    if len(fresh) < len(metrics):
        log.info("MLflow run %s already holds %d of these metrics: not logged twice", run_id, len(metrics) - len(fresh))
    return fresh


# -- the worker side ----------------------------------------------------------------------------------


class ParamConflictError(ValueError):
    """A param is already logged on the run with a different value (MLflow params are immutable)."""


def flatten_params(params: BaseModel | Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested mappings (or a pydantic config) as dotted keys with MLflow's string values."""
    if isinstance(params, BaseModel):
        params = params.model_dump(mode="json")
    flat: dict[str, str] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat |= flatten_params(value, prefix=f"{name}.")
        else:
            flat[name] = str(value)
    return flat


def _chunks(items: Sequence[Any], size: int) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


class Tracker:
    """MLflow logging for one training process: real on rank 0 of an enabled config, a no-op elsewhere.

    Use as a context manager (or `start()` / `close()`). Every call names the run explicitly, so
    logging does not depend on mlflow's global active run; `start()` still reopens it with
    `mlflow.start_run(run_id=...)` so that mlflow calls in user code land in the same run.
    """

    def __init__(self, cfg: TrackingConfig, run_id: str | None, *, rank: int = 0, base_dir: Path | None = None):
        self.cfg = cfg
        self.run_id = run_id
        self.enabled = cfg.enabled and rank == 0
        self._base_dir = base_dir
        self._client: MlflowClient | None = None
        self._params: dict[str, str] = {}
        self._last_step: dict[str, int] = {}  # metric key -> highest step the run holds
        self._monitor: Any = None
        if self.enabled and not run_id:
            raise ValueError("tracking is enabled but no run_id was given: the driver creates the run (create_run)")

    def __enter__(self) -> Tracker:
        return self.start()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close("FAILED" if exc_type else "FINISHED")

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            raise RuntimeError("Tracker.start() was not called")
        return self._client

    def start(self) -> Tracker:
        """Reopen the driver's run (every attempt calls this) and start system metrics."""
        if not self.enabled or self._client is not None:
            return self
        import mlflow
        from mlflow.exceptions import MlflowException

        uri = resolve_tracking_uri(self.cfg, self._base_dir)
        mlflow.set_tracking_uri(uri)  # so mlflow.* calls in user code reach the same store
        self._client = mlflow.MlflowClient(tracking_uri=uri, registry_uri=uri)
        active = mlflow.active_run()
        if active is not None and active.info.run_id != self.run_id:
            raise ValueError(f"another MLflow run ({active.info.run_id}) is active in this process")
        try:
            if active is None:
                mlflow.start_run(run_id=self.run_id, log_system_metrics=False)
            data = self._client.get_run(self.run_id).data
            self._params = dict(data.params)
            # The run's latest value of each metric is the one at its highest step (MLflow keeps that one).
            self._last_step = {m.key: m.step for m in data.to_proto().metrics}
        except MlflowException as exc:
            raise ValueError(f"MLflow run {self.run_id} cannot be reopened at {uri}: {exc.message}") from None
        if self.cfg.log_system_metrics:
            from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

            self._monitor = SystemMetricsMonitor(
                self.run_id, sampling_interval=self.cfg.system_metrics_interval_s, resume_logging=True, tracking_uri=uri
            )
            self._monitor.start()
        log.info("tracking into MLflow run %s at %s", self.run_id, uri)
        return self

    def close(self, status: str = "FINISHED") -> None:
        """Stop system metrics and end this process's hold on the run; the driver sets the final status."""
        if not self.enabled or self._client is None:
            return
        import mlflow

        if self._monitor is not None:
            self._monitor.finish()
            self._monitor = None
        active = mlflow.active_run()
        if active is not None and active.info.run_id == self.run_id:
            mlflow.end_run(status=status)
        self._client = None

    def log_params(self, params: BaseModel | Mapping[str, Any]) -> dict[str, str]:
        """Log params once: keys already logged with the same value are skipped; a changed value is an error.

        Returns the params this call logged.
        """
        if not self.enabled:
            return {}
        from mlflow.entities import Param
        from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

        flat = flatten_params(params)
        changed = [
            f"  {k}: logged {self._params[k]!r}, now {v!r}" for k, v in flat.items() if self._params.get(k, v) != v
        ]
        if changed:
            raise ParamConflictError(
                f"MLflow run {self.run_id}: params cannot change within a run (start a new run_id for a new config):\n"
                + "\n".join(changed)
            )
        new = {k: v for k, v in flat.items() if k not in self._params}
        too_long = [k for k, v in new.items() if len(v) > MAX_PARAM_VAL_LENGTH]
        if too_long:
            raise ValueError(f"params longer than MLflow's {MAX_PARAM_VAL_LENGTH} characters: {too_long}")
        for chunk in _chunks([Param(k, v) for k, v in new.items()], 100):  # MLflow's batch limit
            self.client.log_batch(self.run_id, params=chunk)
        self._params |= new
        return new

    def log_metrics(self, values: Mapping[str, float], step: int) -> None:
        """Log scalars at a training step (floats or 0-d tensors), each step once per key.

        A value at or below the highest step the run already holds for its key is dropped: a restarted
        worker group resumes from its last checkpoint and repeats the steps between it and the fault,
        which the run logged before the fault (a deterministic resume computes the same values).
        """
        if not self.enabled:
            return
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        from mlflow.entities import Metric

        fresh = {key: value for key, value in values.items() if step > self._last_step.get(key, -1)}
        if len(fresh) < len(values):
            log.info(
                "step %d: %d metrics already in run %s, not logged twice", step, len(values) - len(fresh), self.run_id
            )
        now_ms = int(time.time() * 1000)
        metrics = [Metric(key, float(value), now_ms, step) for key, value in fresh.items()]
        for chunk in _chunks(metrics, 1000):
            self.client.log_batch(self.run_id, metrics=chunk)
        self._last_step |= dict.fromkeys(fresh, step)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> str | None:
        """Upload a file or a directory; return where it landed in the run's artifacts.

        A directory's contents go under `artifact_path` (default: the directory's name).
        """
        if not self.enabled:
            return None
        path = Path(path)
        if path.is_dir():
            dest = artifact_path or path.name
            self.client.log_artifacts(self.run_id, str(path), dest)
            return dest
        if path.is_file():
            self.client.log_artifact(self.run_id, str(path), artifact_path)
            return f"{artifact_path}/{path.name}" if artifact_path else path.name
        raise FileNotFoundError(f"cannot log artifact {path}: no such file or directory")

    def log_config(
        self, config: BaseModel | Mapping[str, Any], name: str = "resolved_config.yaml", *, as_params: bool = True
    ) -> None:
        """The resolved config as a YAML artifact under config/ (and, by default, as flattened params)."""
        if not self.enabled:
            return
        raw = config.model_dump(mode="json") if isinstance(config, BaseModel) else dict(config)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            path.write_text(yaml.safe_dump(raw, sort_keys=False))
            self.client.log_artifact(self.run_id, str(path), "config")
        if as_params:
            self.log_params(raw)


# -- model registry -----------------------------------------------------------------------------------


class ModelRegistry:
    """Versions of one registered model, made from checkpoint directories logged as run artifacts.

    A version's files are our own checkpoint layout, so they reload through our own loader after
    `download()`, never through mlflow.pytorch (whose 3.x default, pt2, returns a GraphModule).
    Aliases replace the deprecated stages: champion, challenger, previous-champion.
    """

    def __init__(self, cfg: TrackingConfig, name: str | None = None, *, base_dir: Path | None = None):
        self.name = name or cfg.registered_model
        self.client = make_client(cfg, base_dir)

    def register(self, run_id: str, artifact_path: str, tags: Mapping[str, str] | None = None) -> str:
        """New version from `runs:/<run_id>/<artifact_path>`; returns the version number."""
        from mlflow.exceptions import MlflowException

        if not self.client.list_artifacts(run_id, artifact_path):
            raise ValueError(f"run {run_id} has no artifacts under {artifact_path!r}: log the checkpoint dir first")
        try:
            self.client.create_registered_model(self.name)
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
        run_tags_ = self.client.get_run(run_id).data.tags
        version_tags = {"validation_status": "pending"} | (
            {"git_sha": run_tags_["git_sha"]} if "git_sha" in run_tags_ else {}
        )
        mv = self.client.create_model_version(
            self.name, source=f"runs:/{run_id}/{artifact_path}", run_id=run_id, tags=version_tags | dict(tags or {})
        )
        log.info("registered %s version %s from run %s:%s", self.name, mv.version, run_id, artifact_path)
        return str(mv.version)

    def set_alias(self, alias: str, version: str) -> None:
        self.client.set_registered_model_alias(self.name, alias, str(version))

    def delete_alias(self, alias: str) -> None:
        self.client.delete_registered_model_alias(self.name, alias)

    def version_for(self, alias: str) -> str | None:
        """The version an alias points at, or None when the alias (or the model) does not exist."""
        from mlflow.exceptions import MlflowException

        try:
            return str(self.client.get_model_version_by_alias(self.name, alias).version)
        except MlflowException as exc:
            if exc.error_code in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE"):
                return None
            raise

    def aliases(self) -> dict[str, str]:
        """alias -> version (read from the registered model: search_model_versions omits aliases)."""
        return {k: str(v) for k, v in self.client.get_registered_model(self.name).aliases.items()}

    def set_version_tags(self, version: str, tags: Mapping[str, Any]) -> None:
        """Record a decision on a version: validation_status (pending|passed|failed), compared_to, git_sha, ..."""
        status = tags.get("validation_status")
        if status is not None and status not in VALIDATION_STATUSES:
            raise ValueError(f"validation_status must be one of {VALIDATION_STATUSES}, got {status!r}")
        for key, value in tags.items():
            self.client.set_model_version_tag(self.name, str(version), key, str(value))

    def version_tags(self, version: str) -> dict[str, str]:
        return dict(self.client.get_model_version(self.name, str(version)).tags)

    def run_id(self, version: str) -> str:
        """The run a version was registered from (its params and metrics)."""
        return self.client.get_model_version(self.name, str(version)).run_id

    def promote(self, version: str) -> str | None:
        """Point champion at `version`, keeping the old champion as previous-champion; returns the old one."""
        previous = self.version_for(ALIAS_CHAMPION)
        if previous == str(version):
            return previous
        if previous is not None:
            self.set_alias(ALIAS_PREVIOUS_CHAMPION, previous)
        self.set_alias(ALIAS_CHAMPION, str(version))
        log.info("%s: champion %s -> %s", self.name, previous, version)
        return previous

    def download(self, ref: str, dst: str | Path) -> Path:
        """Fetch a version (a number or an alias) into `dst`; returns the checkpoint directory."""
        from mlflow.artifacts import download_artifacts

        version = ref if str(ref).isdigit() else self.version_for(ref)
        if version is None:
            raise ValueError(f"registered model {self.name!r} has no alias {ref!r}")
        uri = self.client.get_model_version_download_uri(self.name, version)
        Path(dst).mkdir(parents=True, exist_ok=True)
        return Path(download_artifacts(artifact_uri=uri, dst_path=str(dst), tracking_uri=self.client.tracking_uri))
