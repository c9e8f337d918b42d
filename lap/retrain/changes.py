"""What the data is, whether it changed since the last retrain, and the DVC calls that find out.

Three signals, compared with the state the last completed retrain recorded (state.json):

- the source checksum: sha256 over the fetch manifest's sources and per-file sha256 (names, urls and
  file checksums only; timings and transfer counts change on every fetch and are left out);
- `dvc status` of the data stages: a stage whose deps, params or outs changed (e.g. new sim params,
  files edited under data/);
- the data stages' outputs in dvc.lock: data rebuilt by someone else's `dvc repro` since the last retrain.

The data checksum recorded with each decision hashes the source checksum and those dvc.lock outputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from lap.files import atomic_write_json

log = logging.getLogger(__name__)

STATE_FORMAT = "lap.retrain-state/1"


class StageFailed(RuntimeError):
    """A DVC command (status or repro) failed."""


# -- DVC -------------------------------------------------------------------------------------------------


def dvc_env() -> dict[str, str]:
    """This interpreter's bin directory first on PATH, so `python` in stage commands is the same environment."""
    bin_dir = str(Path(sys.executable).parent)
    return dict(os.environ) | {"PATH": os.pathsep.join([bin_dir, os.environ.get("PATH", "")])}


def run_dvc(repo: Path, args: Sequence[str], *, capture: bool = False) -> subprocess.CompletedProcess:
    """`dvc <args>` in `repo`; StageFailed (with DVC's own message) on a non-zero exit."""
    cmd = [sys.executable, "-m", "dvc", *args]
    log.info("$ dvc %s", " ".join(args))
    done = subprocess.run(cmd, cwd=repo, env=dvc_env(), capture_output=capture, text=True)
    if done.returncode != 0:
        detail = (done.stderr or done.stdout or "").strip()[-2000:] if capture else "see the output above"
        raise StageFailed(f"`dvc {' '.join(args)}` in {repo} exited with {done.returncode}: {detail}")
    return done


def stage_status(repo: Path, stages: Sequence[str]) -> dict[str, list[str]]:
    """Stage -> what `dvc status` says changed (e.g. 'changed deps: data/raw (modified)'); clean stages omitted."""
    if not stages:
        return {}
    done = run_dvc(repo, ["status", "--json", *stages], capture=True)
    try:
        raw = json.loads(done.stdout or "{}")
    except json.JSONDecodeError:
        raise StageFailed(f"`dvc status --json` in {repo} printed no JSON: {done.stdout[-500:]!r}") from None
    return {stage: [_describe(item) for item in items] for stage, items in raw.items() if items}


def _describe(item: Any) -> str:
    if isinstance(item, str):  # "always changed"
        return item
    parts = []
    for kind, paths in item.items():
        if isinstance(paths, dict):
            parts.append(f"{kind}: " + ", ".join(f"{p} ({what})" for p, what in sorted(paths.items())))
        else:
            parts.append(f"{kind}: {paths}")
    return "; ".join(parts)


def lock_outputs(repo: Path, stages: Sequence[str], exclude: Sequence[str] = ()) -> dict[str, str]:
    """`<stage>:<out path>` -> md5 from dvc.lock for the given stages (those not run yet are absent)."""
    path = repo / "dvc.lock"
    if not path.is_file():
        return {}
    try:
        lock = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {exc}") from None
    entries = lock.get("stages") or {}
    outs: dict[str, str] = {}
    for stage in stages:
        if stage in exclude:
            continue
        for out in (entries.get(stage) or {}).get("outs", []):
            outs[f"{stage}:{out['path']}"] = str(out.get("md5") or out.get("hash") or "")
    return outs


# -- sources ---------------------------------------------------------------------------------------------


def source_checksum(manifest_path: Path) -> str:
    """sha256 of the fetch manifest's sources: name, url, entry and every file's path and sha256."""
    if not manifest_path.is_file():
        raise ValueError(f"{manifest_path}: no source manifest; run the fetch stage (retrain.refresh_stage) first")
    try:
        manifest = json.loads(manifest_path.read_text())
        sources = [
            {
                "name": s["name"],
                "url": s["url"],
                "entry": s.get("entry"),
                "files": sorted((f["path"], f["sha256"]) for f in s["files"]),
            }
            for s in manifest["sources"]
        ]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{manifest_path}: not a fetch manifest (expected sources[].files[].sha256): {exc}") from None
    return _sha256(sorted(sources, key=lambda s: s["name"]))


def data_checksum(sources: str | None, outputs: dict[str, str]) -> str:
    """One checksum of the data a model was trained on: the sources and the data stages' outputs."""
    return _sha256({"sources": sources, "outputs": dict(sorted(outputs.items()))})


def _sha256(doc: Any) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


# -- the recorded state ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class DataState:
    """The data as one retrain saw it (after its `dvc repro`)."""

    source_checksum: str | None
    outputs: dict[str, str]
    retrain_id: str | None = None

    @property
    def data_checksum(self) -> str:
        return data_checksum(self.source_checksum, self.outputs)

    def to_dict(self) -> dict[str, Any]:
        return {"format": STATE_FORMAT, **dataclasses.asdict(self), "data_checksum": self.data_checksum}

    def write(self, path: Path) -> Path:
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def read(cls, path: Path) -> DataState | None:
        """The recorded state, or None when no retrain completed yet."""
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); delete it to retrain from scratch") from None
        if doc.get("format") != STATE_FORMAT:
            raise ValueError(f"{path}: format {doc.get('format')!r}, expected {STATE_FORMAT!r}")
        return cls(source_checksum=doc["source_checksum"], outputs=doc["outputs"], retrain_id=doc.get("retrain_id"))


def current_state(
    repo: Path, manifest: Path | None, stages: Sequence[str], exclude: Sequence[str], retrain_id: str | None = None
) -> DataState:
    """The data as it is now: the source checksum (when there is a manifest) and the data stages' outputs."""
    sources = source_checksum(manifest) if manifest is not None else None
    return DataState(source_checksum=sources, outputs=lock_outputs(repo, stages, exclude), retrain_id=retrain_id)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DataChange:
    """Whether to retrain, and why."""

    changed: bool
    reasons: tuple[str, ...]
    now: DataState
    status: dict[str, list[str]]


def detect(now: DataState, previous: DataState | None, status: dict[str, list[str]]) -> DataChange:
    """Compare the data now (and the stages' status) with what the last retrain recorded."""
    reasons = []
    if previous is None:
        reasons.append("no retrain recorded yet (no state.json)")
    else:
        if now.source_checksum != previous.source_checksum:
            reasons.append(f"source checksum {_short(previous.source_checksum)} -> {_short(now.source_checksum)}")
        for key in sorted(set(now.outputs) | set(previous.outputs)):
            if now.outputs.get(key) != previous.outputs.get(key):
                reasons.append(f"{key}: {_short(previous.outputs.get(key))} -> {_short(now.outputs.get(key))}")
    for stage, what in status.items():
        reasons.append(f"dvc status {stage}: {'; '.join(what)}")
    return DataChange(changed=bool(reasons), reasons=tuple(reasons), now=now, status=status)


def _short(value: str | None) -> str:
    return "none" if value is None else value[:12]
