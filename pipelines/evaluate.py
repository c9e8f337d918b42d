"""DVC stage `evaluate`: every compared method offline and in closed loop, the yardsticks, the analyses, all into
MLflow.

    python -m pipelines.evaluate [--params params.yaml]

Reads the `evaluate` section (and `tracking`), the pretrain manifests of evaluate.methods at
evaluate.preset, the size family's manifests and the finetune manifests. Closed loop first: the trials of
every compared method, of the blind expert (the scripted expert planning for the nominal cube) and of
every fine-tuned checkpoint are cut into blocks of consecutive seeds and run as Ray tasks, one core each
(lap/eval/closed_loop.py). Then per compared method: offline metrics per group and seen / unseen
(lap/eval/offline.py) and the t-SNE of its answer embeddings; the yardsticks a model must beat offline
(the training split's mean chunk and the zero chunk, predicted for every row; the no-motion answer and the
training split's most frequent answer, on the rows a model decodes), with bootstrap intervals over episodes of the
offline means and of each method's differences from its yardsticks; the size family offline
(scaling). The trial seeds are checked to be disjoint from every recorded demonstration's seed.

MLflow (experiment <prefix>-evaluate): one parent run (analyses.json) and a child per evaluated checkpoint
(evaluation.json, embeddings, videos). Outputs under evaluate.out_dir: metrics.json (dvc metrics: per
method, and blind_expert, mean_chunk, zero_chunk, constant_text, frequent_text; offline_interval/... and
offline_difference/... keys), plots/ (dvc plots CSVs), methods/<method>/
(evaluation.json, embeddings.npz), videos/, analyses.json and manifest.json (the MLflow run ids, the
stage's wall time).
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from lap.config import EvaluateConfig, LanguageActionConfig, Params
from lap.data.shard_files import load_manifest
from lap.eval import analyses as an
from lap.eval.closed_loop import ClosedLoopResult, PolicySource, TrialBlock, plan_blocks, run_blocks, summarize
from lap.eval.mlflow_log import EvalRuns
from lap.eval.offline import (
    OfflineResult,
    evaluate_constant_chunk,
    evaluate_constant_text,
    evaluate_offline,
    mean_training_chunk,
    offline_intervals,
    trivial_texts,
)
from lap.eval.report import ANALYSES_FILE, EVALUATION_FILE, METHOD_ROLE, yardstick_name
from lap.eval.runs import (
    CheckpointRef,
    compared_checkpoints,
    evaluation_record,
    finetune_checkpoints,
    flat_metrics,
    scaling_checkpoints,
    seed_checkpoints,
)
from lap.eval.seeds import seed_analysis
from lap.eval.stages import stage_seconds
from lap.tasks import task_runtime
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.evaluate")

BLIND = "blind_expert"
"""The closed-loop yardstick: lap.sim.policies.BlindScriptedPolicy on the compared methods' trials."""
TEXT_YARDSTICKS = ("constant_text", "frequent_text")
"""The decode yardsticks: constant answers on the rows a model decodes (lap.eval.offline.trivial_texts)."""


T = TypeVar("T")
U = TypeVar("U")


def _load(ref: CheckpointRef, cfg: EvaluateConfig) -> Any:
    from lap.serve.policy import resolve_device
    from lap.train.checkpoint import load_policy

    return load_policy(ref.path, use_ema=cfg.use_ema, device=resolve_device(cfg.device))


def _write_json(path: Path, doc: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, sort_keys=False))
    return path


# -- closed loop: every policy's trials in one pool of workers ------------------------------------------------


def _finetune_refs(runs: list[list[CheckpointRef]]) -> list[CheckpointRef]:
    """The fine-tuned checkpoints run in closed loop: every run's final one (data efficiency) and every kept one
    of each method's run with the most demonstrations (compute efficiency). Runs on a robot the simulator does
    not have (fine-tuned on your own data, finetune.mixture) have no closed loop."""
    from lap.sim.embodiments import EMBODIMENTS

    skipped = sorted({refs[0].embodiment for refs in runs if refs[0].embodiment not in EMBODIMENTS})
    if skipped:
        logger.info("evaluate: no closed loop for fine-tunes on %s (not simulated embodiments)", skipped)
    runs = [refs for refs in runs if refs[0].embodiment in EMBODIMENTS]
    largest: dict[str, list[CheckpointRef]] = {}
    for refs in runs:
        if refs[0].method not in largest or refs[0].num_episodes > largest[refs[0].method][0].num_episodes:
            largest[refs[0].method] = refs
    return [ref for refs in runs for ref in (refs if refs is largest[refs[0].method] else refs[:1])]


def _finetune_name(ref: CheckpointRef) -> str:
    return f"finetune-{ref.method}-{ref.embodiment}-{ref.num_episodes}-step{ref.step}"


def _closed_loop(
    compared: Sequence[CheckpointRef], finetuned: Sequence[CheckpointRef], cfg: EvaluateConfig, out: Path,
    seed_refs: dict[str, CheckpointRef],
) -> dict[str, ClosedLoopResult]:  # fmt: skip
    """Closed-loop results by name: each compared method, each other training seed (its run name), BLIND, and
    each fine-tuned checkpoint (_finetune_name)."""
    if not cfg.closed_loop.enabled:
        return {}
    cl = cfg.closed_loop
    plans: dict[str, list[TrialBlock]] = {}
    for ref in compared:
        videos = out / "videos" / ref.method
        shutil.rmtree(videos, ignore_errors=True)  # no stale rollouts of an earlier run
        source = PolicySource(checkpoint=str(ref.path), use_ema=cfg.use_ema)
        plans[ref.method] = plan_blocks(ref.method, source, cl, video_dir=videos)
    no_videos = cl.model_copy(update={"trials": cl.trials.model_copy(update={"num_videos": 0})})
    for name, ref in seed_refs.items():  # the same trials as the method's own run
        plans[name] = plan_blocks(ref.method, PolicySource(checkpoint=str(ref.path), use_ema=cfg.use_ema), no_videos)
    if cfg.blind_expert:  # the scripted expert does not look: no images, no videos
        blind_cfg = cl.model_copy(update={"trials": cl.trials.model_copy(update={"render": False, "num_videos": 0})})
        plans[BLIND] = plan_blocks(BLIND, PolicySource(builtin="blind"), blind_cfg)
    trials = cfg.finetune_trials or cl.trials.num_trials
    for ref in finetuned:
        source = PolicySource(checkpoint=str(ref.path), use_ema=cfg.use_ema)
        plans[_finetune_name(ref)] = plan_blocks(
            ref.method, source, cl.model_copy(update={"trials": cl.trials.model_copy(update={"num_videos": 0})}),
            embodiments=[(ref.embodiment, False)], num_trials=trials,
        )  # fmt: skip
    blocks = [b for plan in plans.values() for b in plan]
    # Run grouped by (embodiment, task), so that a worker's next block reuses its open env; results in plan order.
    order = sorted(range(len(blocks)), key=lambda i: (blocks[i].embodiment, blocks[i].task))
    start = time.perf_counter()
    ran = run_blocks([blocks[i] for i in order], executor=cl.executor, num_cpus=cl.num_cpus, progress=cfg.progress)
    by_index = dict(zip(order, ran, strict=True))
    outcomes = iter(by_index[i] for i in range(len(blocks)))
    logger.info("evaluate: %d closed-loop trials in %.0f s", sum(b.num_trials for b in blocks),
                time.perf_counter() - start)  # fmt: skip
    return {
        name: summarize(plan, [next(outcomes) for _ in plan], confidence=cfg.confidence) for name, plan in plans.items()
    }


def _seeds(
    compared: Sequence[CheckpointRef], seed_refs: dict[str, CheckpointRef], closed: dict[str, ClosedLoopResult],
    cfg: EvaluateConfig,
) -> dict[str, Any] | None:  # fmt: skip
    """Each compared method's training seeds in closed loop (its own run is seed 0) and every pair of methods
    compared over seeds and trials, Holm-corrected per population (lap.eval.seeds); None without closed loop."""
    if not closed:
        return None
    runs = {ref.method: [(ref.training_seed, closed[ref.method])] for ref in compared}
    for name, ref in seed_refs.items():
        runs[ref.method].append((ref.training_seed, closed[name]))
    doc = seed_analysis(runs, resamples=cfg.offline.bootstrap_resamples, seed=cfg.offline.seed,
                        confidence=cfg.confidence)  # fmt: skip
    return doc | {"runs": {name: ref.method for name, ref in seed_refs.items()}}


def _check_language_action(refs: Sequence[CheckpointRef], params: Params) -> None:
    """Each checkpoint is evaluated with its own language_action settings; a params file that sets another value
    is refused before any work (lap.train.checkpoint.checkpoint_language_action)."""
    from lap.train.checkpoint import checkpoint_language_action, read_config

    for ref in refs:
        checkpoint_language_action(read_config(ref.path), params.language_action, what=f"evaluating {ref.path}")


def check_trial_seeds(cfg: EvaluateConfig) -> dict[str, Any]:
    """The three seed ranges, checked before any trial runs: every trial seed lies in the range of the
    evaluation's role (evaluate.role: test for the tables reported as results, tuning for choosing a lever;
    EvaluateConfig refuses it at load, this refuses it again for a config built otherwise), and differs from
    every recorded demonstration's (cfg.sim_dir's episode_seeds): a trial that starts where a demonstration
    started would test memory, not the policy."""
    first, last = cfg.trial_seeds
    role = cfg.seed_ranges.role_of(first, last)
    if role != cfg.role:
        lo, hi = getattr(cfg.seed_ranges, cfg.role)
        raise ValueError(
            f"evaluate.closed_loop.trials.seed: trial seeds {first}-{last} are {role or 'outside both'} seeds, but "
            f"evaluate.role is {cfg.role!r} (evaluate.seed_ranges.{cfg.role}: {lo}-{hi}); results are read on test "
            "seeds only, levers are chosen on tuning seeds only"
        )
    trial = set(range(first, last + 1))
    recorded: set[int] = set()
    sim_dir = Path(cfg.sim_dir) if cfg.sim_dir else None
    for meta in sorted(sim_dir.glob("*/meta/lap.json")) if sim_dir and sim_dir.is_dir() else []:
        recorded |= {int(s) for s in json.loads(meta.read_text()).get("episode_seeds", [])}
    shared = sorted(trial & recorded)
    if shared:
        raise ValueError(
            f"evaluate.closed_loop.trials.seed: trial seeds {shared[:5]} are also recorded demonstrations' seeds "
            f"(under {sim_dir}); move trials.seed so the trials start from states no demonstration started from"
        )
    return {"trial_seeds": [first, last], "role": cfg.role, "seed_ranges": cfg.seed_ranges.model_dump(mode="json"),
            "recorded_seeds_checked": len(recorded), "sim_dir": cfg.sim_dir}  # fmt: skip


# -- per method: offline, t-SNE, the record --------------------------------------------------------------------


def _beside(background: Callable[[], T], foreground: Callable[[], U], *, threaded: bool) -> tuple[T, U]:
    """(background(), foreground()): the first on a thread while the second runs here when `threaded`, else one
    after the other. An error in either is raised once both have finished."""
    if not threaded:
        return background(), foreground()
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(background)
        front = foreground()
        return future.result(), front


def _offline_part(ref: CheckpointRef, cfg: EvaluateConfig, out: Path) -> dict[str, Any]:
    """The model's share of a method's record: its offline metrics on the shards and the t-SNE of its answers
    (run while the closed-loop trials use the other cores)."""
    policy = _load(ref, cfg)
    lang = policy.config.language_action
    offline = evaluate_offline(policy, cfg.shards_dir, cfg.offline, lang, name=ref.method, progress=cfg.progress)
    tsne, files = None, []
    if offline.embeddings is not None and len(offline.embeddings.vectors) >= 3:
        emb = offline.embeddings
        tsne = an.tsne_analysis(emb.vectors, emb.embodiment, emb.seen, cfg.tsne)
        folder = out / "methods" / ref.method
        folder.mkdir(parents=True, exist_ok=True)
        files.append(emb.save(folder / "embeddings.npz"))
    return {"offline": offline, "tsne": tsne, "files": files, "num_parameters": policy.model.num_parameters(),
            "weights": policy.weights, "step": policy.step,
            "action_horizon": policy.model.config.action_horizon}  # fmt: skip


def _offline_parts(
    compared: Sequence[CheckpointRef], cfg: EvaluateConfig, out: Path, lang: LanguageActionConfig
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Every compared method's offline part with its intervals over episodes, then the offline yardsticks (constant
    chunks at every horizon the methods predict, constant answers)."""
    parts = {ref.method: _offline_part(ref, cfg, out) for ref in compared}
    constant = _constant_chunks(cfg, [p["action_horizon"] for p in parts.values()], lang)
    for part in parts.values():
        part["intervals"] = _method_intervals(part, constant, cfg)
    return parts, constant


def _compared(
    ref: CheckpointRef, cfg: EvaluateConfig, out: Path, ml: EvalRuns, closed: ClosedLoopResult | None,
    part: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    folder, videos = out / "methods" / ref.method, out / "videos" / ref.method
    with ml.child_run(ref.method, ref, METHOD_ROLE) as run_id:
        record = evaluation_record(ref, num_parameters=part["num_parameters"], offline=part["offline"],
                                   closed_loop=closed, tsne=part["tsne"], weights=part["weights"],
                                   action_horizon=part["action_horizon"])  # fmt: skip
        record["offline_intervals"] = part["intervals"]
        path = _write_json(folder / EVALUATION_FILE, record)
        ml.log(run_id, flat_metrics(record), [path, *part["files"]])
        if videos.is_dir():
            ml.log(run_id, {}, [videos], "videos")
    weights, step = part["weights"]["weights"], part["step"]
    logger.info("evaluate: %s (%s weights of step %d) -> %s", ref.method, weights, step, path)
    return record


def _constant_chunks(
    cfg: EvaluateConfig, horizons: Sequence[int], lang: LanguageActionConfig
) -> dict[str, dict[str, Any]]:
    """What a policy must beat offline, scored on the methods' rows (`result`: its OfflineResult): the training
    split's mean chunk and the zero (mid-range) chunk predicted for every row, also over the first H steps only for
    each shorter horizon a compared model predicts (`mean_chunk_h4`, ...: lap.eval.report.yardstick_name), so that
    each is read against its own steps; and the constant answers (TEXT_YARDSTICKS, lap.eval.offline.trivial_texts)
    on the rows a model decodes."""
    import numpy as np

    from lap.language_action import NormStats

    norm = NormStats.load(Path(cfg.shards_dir) / "stats" / "global.json")
    mean = mean_training_chunk(cfg.shards_dir)
    out = {}
    for h in sorted({len(mean), *(min(h, len(mean)) for h in horizons)}, reverse=True):
        for base, chunk in (("mean_chunk", mean), ("zero_chunk", np.zeros_like(mean))):
            result = evaluate_constant_chunk(chunk, norm, cfg.shards_dir, cfg.offline, horizon=h)
            out[yardstick_name(base, h, len(mean))] = {"result": result, "action_horizon": h}
    for name, text in trivial_texts(cfg.shards_dir, lang).items():
        out[name] = {"result": evaluate_constant_text(text, cfg.shards_dir, cfg.offline, lang), "text": text}
    return out


def _intervals(result: OfflineResult, against: dict[str, dict[str, OfflineResult]], cfg: EvaluateConfig) -> dict:
    return offline_intervals(result, against, resamples=cfg.offline.bootstrap_resamples, seed=cfg.offline.seed,
                             confidence=cfg.confidence)  # fmt: skip


def _method_intervals(part: dict[str, Any], constant: dict[str, dict[str, Any]], cfg: EvaluateConfig) -> dict:
    """A method's offline intervals over episodes, and of its differences from the mean chunk over its own steps
    (action_l2, action_mse) and from the constant answers (decode_direction_accuracy), on the same rows."""
    mean = yardstick_name("mean_chunk", part["action_horizon"], constant["mean_chunk"]["action_horizon"])
    against = {m: {mean: constant[mean]["result"]} for m in ("action_l2", "action_mse")}
    against["decode_direction_accuracy"] = {n: constant[n]["result"] for n in TEXT_YARDSTICKS}
    return _intervals(part["offline"], against, cfg)


def _yardsticks(
    constant: dict[str, dict[str, Any]], blind: ClosedLoopResult | None, cfg: EvaluateConfig
) -> dict[str, dict[str, Any]]:
    """The offline yardsticks (JSON: offline metrics, their intervals over episodes) and, in closed loop, the blind
    expert on the same trials."""
    out = {}
    for name, doc in constant.items():
        extra = {k: v for k, v in doc.items() if k != "result"}
        intervals = _intervals(doc["result"], {}, cfg)
        out[name] = {"offline": doc["result"].to_dict(), **extra, "offline_intervals": intervals}
    if blind is not None:
        out[BLIND] = {"closed_loop": blind.to_dict()}
    return out


def _interval_metrics(intervals: dict[str, Any] | None) -> dict[str, float]:
    """metrics.json keys of the offline intervals: offline_interval/{seen,unseen}/<metric>/{low,high} and
    offline_difference/{seen,unseen}/<metric>/<yardstick>/{estimate,low,high} (none where an interval is None)."""
    out: dict[str, float] = {}
    for which in ("seen", "unseen"):
        for metric, iv in ((intervals or {}).get(which) or {}).items():
            if iv:
                out |= {f"offline_interval/{which}/{metric}/{k}": iv[k] for k in ("low", "high")}
        for metric, by_name in ((intervals or {}).get("differences", {}).get(which) or {}).items():
            for name, iv in by_name.items():
                keys = ("estimate", "low", "high") if iv else ()
                out |= {f"offline_difference/{which}/{metric}/{name}/{k}": iv[k] for k in keys}
    return out


def _yardstick_metrics(name: str, doc: dict[str, Any]) -> dict[str, float]:
    """metrics.json keys of a yardstick: offline/{seen,unseen}/... or closed_loop/{seen,unseen,...}/..., and its
    offline intervals (_interval_metrics)."""
    record = {"offline": doc.get("offline") or {"seen": {}, "unseen": {}, "groups": []}}
    record["closed_loop"] = doc.get("closed_loop")
    flat = flat_metrics(record)
    keep = ("offline/seen/", "offline/unseen/", "closed_loop/")
    return {k: v for k, v in flat.items() if k.startswith(keep)} | _interval_metrics(doc.get("offline_intervals"))


def _scaling(families: dict[str, list[CheckpointRef]], cfg: EvaluateConfig, ml: EvalRuns) -> list[dict[str, Any]]:
    """Offline losses of the size family on the val split (decoding and embeddings off)."""
    offline_cfg = cfg.offline.model_copy(update={"decode_samples": 0, "tsne_samples": 0})
    points = []
    for ref in (r for refs in families.values() for r in refs):
        with ml.child_run(f"scaling-{ref.method}-{ref.preset}", ref, "scaling") as run_id:
            policy = _load(ref, cfg)
            res = evaluate_offline(policy, cfg.shards_dir, offline_cfg, policy.config.language_action,
                                   name=f"{ref.method}-{ref.preset}", progress=cfg.progress)  # fmt: skip
            ml.log(run_id, {f"offline/seen/{k}": v for k, v in res.seen.items() if v is not None})
        points.append(
            an.ScalingPoint(method=ref.method, preset=ref.preset, num_parameters=policy.model.num_parameters(),
                            token_val_loss=res.seen.get("ce_loss"), flow_val_loss=res.seen.get("flow_loss"),
                            run_id=run_id)
        )  # fmt: skip
    return an.scaling_rows(points)


def _finetuned(runs: list[list[CheckpointRef]], closed: dict[str, ClosedLoopResult], ml: EvalRuns) -> tuple[list, list]:
    """The fine-tuned checkpoints' closed-loop results as data-efficiency and compute-efficiency points."""
    chosen = {id(r) for r in _finetune_refs(runs)}
    runs = [refs for refs in runs if any(id(r) in chosen for r in refs)]
    largest = {}
    for refs in runs:
        if refs[0].method not in largest or refs[0].num_episodes > largest[refs[0].method][0].num_episodes:
            largest[refs[0].method] = refs
    data_points, compute_points = [], []
    for refs in runs:
        for ref in (r for r in refs if id(r) in chosen):
            name = _finetune_name(ref)
            if name not in closed:  # closed loop disabled
                continue
            result = closed[name]
            extra = {"embodiment": ref.embodiment, "num_episodes": ref.num_episodes, "step": ref.step}
            with ml.child_run(name, ref, "finetune", **extra) as run_id:
                ml.log(run_id, {f"closed_loop/{k}": v for k, v in result.unseen.to_dict().items()})
            point = {"method": ref.method, "estimate": result.unseen, "run_id": run_id}
            if ref is refs[0]:
                data_points.append(an.CurvePoint(x=ref.num_episodes, **point))
            if refs is largest[ref.method] and ref.step is not None:
                compute_points.append(an.CurvePoint(x=ref.step, **point))
    return an.curve_rows(data_points), an.curve_rows(compute_points)


def _key(cfg: EvaluateConfig, refs: Sequence[CheckpointRef]) -> str:
    """The logical run: the config and every manifest's bytes (a retried stage reuses its MLflow runs)."""
    h = hashlib.sha256(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode())
    for ref in sorted({r.manifest for r in refs}):
        h.update(ref.read_bytes())
    return h.hexdigest()[:20]


def _csv(path: Path, rows: Sequence[dict[str, Any]], fields: Sequence[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


CURVE_FIELDS = ("x", "success_rate", "cp_low", "cp_high", "umau_low", "umau_high", "successes", "trials")
ESTIMATE_FIELDS = ("group", "rate", "cp_low", "cp_high", "umau_low", "umau_high", "successes", "trials")
SCALING_FIELDS = ("num_parameters", "preset", "token_val_loss", "token_loss_drop_pct", "flow_val_loss")


def _per_method_csv(folder: Path, rows: Sequence[dict[str, Any]], fields: Sequence[str], methods: Sequence[str]):
    """One CSV per method (dvc plots draws one line per file); header-only for a method without points, so
    the files dvc.yaml names always exist."""
    for old in folder.glob("*.csv") if folder.is_dir() else []:
        old.unlink()
    for method in sorted(set(methods) | {r["method"] for r in rows}):
        _csv(folder / f"{method}.csv", [r for r in rows if r["method"] == method], fields)


def _dvc_outputs(out: Path, records: dict[str, dict], analyses: dict[str, Any]) -> dict[str, Any]:
    """metrics.json (per method: seen / unseen summaries; the yardsticks; scaling) and the dvc plots CSVs."""
    metrics: dict[str, Any] = {}
    closed_rows, offline_rows = [], []
    for method, rec in records.items():
        summary = flat_metrics(rec).items()
        metrics[method] = {k: v for k, v in summary if k.split("/")[1] in ("seen", "unseen") or k.startswith("tsne/")}
        metrics[method] |= _interval_metrics(rec.get("offline_intervals"))
        for which in ("seen", "unseen"):
            offline_rows.append({"method": method, "embodiments": which, **rec["offline"][which]})
        for t in (rec.get("closed_loop") or {}).get("tasks", []):
            closed_rows.append({"method": method, "group": f"{t['embodiment']}/{t['task']}", **t["estimate"]})
    for name, doc in analyses["yardsticks"].items():
        metrics[name] = _yardstick_metrics(name, doc)
        for which in ("seen", "unseen") if doc.get("offline") else ():
            offline_rows.append({"method": name, "embodiments": which, **doc["offline"][which]})
    offline_fields = ["method", "embodiments"] + sorted(
        {k for r in offline_rows for k in r} - {"method", "embodiments"}
    )
    _csv(out / "plots" / "offline.csv", offline_rows, offline_fields)
    methods = analyses["methods"]
    _per_method_csv(out / "plots" / "closed_loop", closed_rows, ESTIMATE_FIELDS, methods)
    _per_method_csv(out / "plots" / "data_efficiency", analyses["data_efficiency"], CURVE_FIELDS, methods)
    _per_method_csv(out / "plots" / "compute_efficiency", analyses["compute_efficiency"], CURVE_FIELDS, methods)
    _per_method_csv(out / "plots" / "scaling", analyses["scaling"], SCALING_FIELDS, methods)
    for row in analyses["scaling"]:
        metrics.setdefault("scaling", {})[f"{row['method']}/{row['preset']}"] = {
            k: row[k] for k in ("token_val_loss", "token_loss_drop_pct", "flow_val_loss") if row[k] is not None
        }
    _write_json(out / "metrics.json", metrics)
    return metrics


def run(params: Params) -> dict[str, Any]:
    """The stage body, shared by DVC, `ray job submit` and `lap eval`."""
    started = time.perf_counter()
    cfg = params.evaluate
    if cfg.num_threads:
        import torch

        torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out_dir)
    compared = compared_checkpoints(cfg.pretrain_dir, cfg.methods, cfg.preset)
    seed_refs = seed_checkpoints(cfg.pretrain_dir, cfg.seed_runs, cfg.preset)
    families = scaling_checkpoints(cfg.pretrain_dir, cfg.scaling_presets)
    finetuned = finetune_checkpoints(cfg.finetune_dir)
    every = compared + list(seed_refs.values()) + [r for f in families.values() for r in f]
    every += [r for run in finetuned for r in run]
    _check_language_action(every, params)
    seeds = check_trial_seeds(cfg) if cfg.closed_loop.enabled else None
    dataset = ",".join(sorted(load_manifest(cfg.shards_dir)["mixture"]))
    ml = EvalRuns(params.tracking, _key(cfg, every), dataset)
    ml.start(cfg.preset, cfg)
    try:
        # With Ray, the trials (a task per core) are driven from a thread while this one computes every method's
        # offline metrics, so no core waits for the other part; in process (executor local), one after the other.
        cl = cfg.closed_loop
        with task_runtime(cl.executor, cl.num_cpus):
            closed, (parts, constant) = _beside(
                lambda: _closed_loop(compared, _finetune_refs(finetuned), cfg, out, seed_refs),
                lambda: _offline_parts(compared, cfg, out, params.language_action),
                threaded=cl.enabled and cl.executor == "ray",
            )
        records = {
            ref.method: _compared(ml.with_experiment(ref), cfg, out, ml, closed.get(ref.method), parts[ref.method])
            for ref in compared
        }
        yardsticks = _yardsticks(constant, closed.get(BLIND), cfg)
        data_rows, compute_rows = _finetuned(finetuned, closed, ml)
        analyses = {
            "methods": list(cfg.methods),
            "yardsticks": yardsticks,
            "data_efficiency": data_rows,
            "compute_efficiency": compute_rows,
            "scaling": _scaling(families, cfg, ml),
            "trial_seeds": seeds,
            "seeds": _seeds(compared, seed_refs, closed, cfg),
            "stage_seconds": stage_seconds(params) | {"evaluate": round(time.perf_counter() - started, 1)},
            "config": cfg.model_dump(mode="json"),
        }
        analyses_path = _write_json(out / "parent" / ANALYSES_FILE, analyses)
        _write_json(out / ANALYSES_FILE, analyses)
        metrics = _dvc_outputs(out, records, analyses)
        ml.log(ml.parent, {f"{m}/{k}": v for m, d in metrics.items() if m != "scaling" for k, v in d.items()},
               [analyses_path, out / "metrics.json"])  # fmt: skip
        ml.end(ml.parent)
    except BaseException:
        ml.end(ml.parent, "FAILED")
        raise
    manifest = {
        "parent_run_id": ml.parent,
        "children": ml.children,
        "tracking_uri": None if ml.client is None else ml.client.tracking_uri,
        "methods": list(cfg.methods),
        "metrics": str(out / "metrics.json"),
        "seconds": round(time.perf_counter() - started, 1),
    }
    _write_json(out / "manifest.json", manifest)
    return manifest


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    args = stage_parser("evaluate", __doc__, executors=None).parse_args(argv)
    manifest = run(stage_params(args)[0])
    logger.info("evaluate: MLflow parent run %s; %s", manifest["parent_run_id"], manifest["metrics"])


if __name__ == "__main__":
    sys.exit(main())
