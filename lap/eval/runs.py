"""What the evaluate stage evaluates: checkpoints named by the training stages' manifests, and the
JSON-ready record of one evaluated checkpoint.

A training manifest (lap/train/driver.py; pretrain: <pretrain_dir>/<method>-<preset>.json, finetune:
<finetune_dir>/<method>-<preset>-<embodiment>-<n>.json) names the MLflow run (mlflow_run_id), the final
checkpoint and its step; a fine-tuning manifest also names the embodiment and num_episodes. The other
checkpoints a fine-tuning run kept beside its final one (train.ray.num_to_keep) give the points of the
compute-efficiency curve.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lap.eval.closed_loop import ClosedLoopResult
from lap.eval.offline import OfflineResult


@dataclasses.dataclass(frozen=True, kw_only=True)
class CheckpointRef:
    """One checkpoint to evaluate, with where it came from."""

    method: str
    preset: str
    path: Path
    step: int | None
    run_id: str | None  # the training run in MLflow
    experiment_id: str | None
    manifest: Path
    embodiment: str | None = None  # fine-tuning target
    num_episodes: int | None = None  # fine-tuning demonstrations
    training_seed: int = 0  # a run of pretrain_seeds.runs (<method>-seed<N>): N


def _read(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the training manifest: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def _field(doc: Mapping[str, Any], path: Path, *names: str) -> Any:
    for name in names:
        if doc.get(name) is not None:
            return doc[name]
    raise ValueError(f"{path}: missing field {' / '.join(names)!r}")


def _resolve(value: str, base: Path) -> Path:
    p = Path(value)
    if p.is_absolute():
        return p
    return base / p


def _earlier_checkpoints(final: Path) -> list[tuple[int, Path]]:
    """(step, dir) of the other finished checkpoints kept beside the final one (training keeps num_to_keep)."""
    from lap.train.checkpoint import TrainerState
    from lap.train.session import complete_checkpoints

    return [(TrainerState.read(p).step, p) for p in complete_checkpoints(final.parent) if p != final]


def read_manifest(path: str | Path, *, base_dir: str | Path = ".", earlier: bool = False) -> list[CheckpointRef]:
    """The final checkpoint of a training manifest, then (with `earlier`) the run's other kept checkpoints."""
    path, base = Path(path), Path(base_dir)
    doc = _read(path)
    common = {
        "method": str(_field(doc, path, "method")),
        "preset": str(_field(doc, path, "preset")),
        "run_id": doc.get("mlflow_run_id") or doc.get("run_id"),
        "experiment_id": doc.get("experiment_id"),
        "manifest": path,
        "embodiment": doc.get("embodiment"),
        "num_episodes": doc.get("num_episodes"),
        "training_seed": int(doc.get("training_seed") or 0),
    }
    final = _resolve(str(_field(doc, path, "checkpoint")), base)
    if not final.is_dir():
        raise ValueError(f"{path}: checkpoint {final} does not exist")
    refs = [CheckpointRef(path=final, step=doc.get("step"), **common)]
    if earlier:
        refs += [CheckpointRef(path=p, step=step, **common) for step, p in _earlier_checkpoints(final)]
    return refs


def compared_checkpoints(pretrain_dir: str | Path, methods: tuple[str, ...], preset: str) -> list[CheckpointRef]:
    """The final pre-trained checkpoint of every compared method at `preset`; a missing one is an error."""
    out = []
    for method in methods:
        path = Path(pretrain_dir) / f"{method}-{preset}.json"
        if not path.is_file():
            raise ValueError(
                f"{path}: missing: evaluate.methods lists {method!r} but the pretrain stage did not train it"
            )
        out.append(read_manifest(path)[0])
    return out


def seed_checkpoints(pretrain_dir: str | Path, runs: tuple[str, ...], preset: str) -> dict[str, CheckpointRef]:
    """Run name -> the final checkpoint of each run of evaluate.seed_runs (<method>-seed<N>) at `preset`."""
    out = {}
    for run in runs:
        path = Path(pretrain_dir) / f"{run}-{preset}.json"
        if not path.is_file():
            raise ValueError(f"{path}: missing: evaluate.seed_runs lists {run!r} but pretrain_seeds did not train it")
        out[run] = read_manifest(path)[0]
    return out


def scaling_checkpoints(pretrain_dir: str | Path, presets: tuple[str, ...]) -> dict[str, list[CheckpointRef]]:
    """Per method, its pre-trained checkpoints at the family's presets, when it has two of them or more (the
    method's own runs: not its other training seeds)."""
    by_method: dict[str, list[CheckpointRef]] = {}
    for path in sorted(Path(pretrain_dir).glob("*.json")) if Path(pretrain_dir).is_dir() else []:
        ref = read_manifest(path)[0]
        if ref.preset in presets and not ref.training_seed:
            by_method.setdefault(ref.method, []).append(ref)
    return {m: refs for m, refs in by_method.items() if len({r.preset for r in refs}) >= 2}


def finetune_checkpoints(finetune_dir: str | Path | None) -> list[list[CheckpointRef]]:
    """Each fine-tuning run's checkpoints (final first); [] when there is no finetune directory."""
    if finetune_dir is None or not Path(finetune_dir).is_dir():
        return []
    runs = []
    for path in sorted(Path(finetune_dir).glob("*.json")):
        refs = read_manifest(path, earlier=True)
        if refs[0].num_episodes is None or refs[0].embodiment is None:
            raise ValueError(f"{path}: a fine-tuning manifest needs num_episodes and embodiment")
        runs.append(refs)
    return runs


def evaluation_record(
    ref: CheckpointRef,
    *,
    num_parameters: int,
    offline: OfflineResult,
    closed_loop: ClosedLoopResult | None,
    tsne: dict[str, Any] | None,
    weights: dict[str, Any] | None = None,
    action_horizon: int | None = None,
) -> dict[str, Any]:
    """evaluation.json of one compared method; `weights`: which weights were evaluated (EMA or raw, step);
    `action_horizon`: the steps its chunks (and so its offline errors) cover."""
    return {
        "method": ref.method,
        "preset": ref.preset,
        "action_horizon": action_horizon,
        "checkpoint": str(ref.path),
        "step": ref.step,
        "weights": weights,
        "source_run_id": ref.run_id,
        "source_experiment_id": ref.experiment_id,
        "num_parameters": num_parameters,
        "offline": offline.to_dict(),
        "closed_loop": None if closed_loop is None else closed_loop.to_dict(),
        "tsne": tsne,
    }


def flat_metrics(evaluation: Mapping[str, Any]) -> dict[str, float]:
    """MLflow metric keys of an evaluation.json (finite numbers only)."""
    out: dict[str, float] = {}
    offline = evaluation["offline"]
    for which in ("seen", "unseen"):
        out |= {f"offline/{which}/{k}": v for k, v in offline[which].items()}
    for g in offline["groups"]:
        out |= {f"offline/{g['split']}/{g['dataset']}/{k}": v for k, v in g["metrics"].items()}
    cl = evaluation.get("closed_loop")
    if cl:
        for which in ("seen", "unseen"):
            if cl[which]:
                out |= {f"closed_loop/{which}/{k}": v for k, v in _estimate_metrics(cl[which]).items()}
        for t in cl["tasks"]:
            out |= {
                f"closed_loop/{t['embodiment']}/{t['task']}/{k}": v for k, v in _estimate_metrics(t["estimate"]).items()
            }
    overlap = (evaluation.get("tsne") or {}).get("overlap")
    if overlap:
        out |= {"tsne/overlap": overlap["overlap"], "tsne/chance": overlap["chance"]}
    return {k: float(v) for k, v in out.items() if isinstance(v, int | float) and math.isfinite(v)}


def _estimate_metrics(e: Mapping[str, Any]) -> dict[str, float]:
    keys = ("rate", "cp_low", "cp_high", "umau_low", "umau_high", "successes", "trials")
    return {("success_rate" if k == "rate" else k): e[k] for k in keys}
