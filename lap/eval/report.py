"""The comparison report: built from one evaluate run in MLflow alone, written as Markdown and static HTML.

The evaluate stage logs a parent run (role `parent`, artifact analyses.json: curves, scaling, the
evaluate config) and one child run per compared method (role `method`, artifact evaluation.json:
offline metrics per group and pooled seen / unseen, closed-loop success with both intervals, the
t-SNE map). `load_report_data` reads exactly those; `write_report` draws the figures (lap.eval.plots)
and writes report.md and report.html beside a figures/ folder. The numbers are the runs' numbers.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lap.eval import plots
from lap.eval.page import Block, Figure, Heading, Inline, Link, Paragraph, Table, to_html, to_markdown

logger = logging.getLogger(__name__)

ROLE_TAG = "lap.eval.role"
PARENT_ROLE, METHOD_ROLE = "parent", "method"
EVALUATION_FILE, ANALYSES_FILE = "evaluation.json", "analyses.json"
YARDSTICKS = {
    "blind_expert": "scripted expert planning for the cube at its nominal place (no vision)",
    "mean_chunk": "the training split's mean normalized chunk, for every row",
    "zero_chunk": "the zero (mid-range) normalized chunk, for every row",
    "constant_text": "the no-motion answer (gripper as the train texts state most often), on every decoded row",
    "frequent_text": "the train split's most frequent language-action, on every decoded row",
}
"""What each yardstick row is (the evaluate stage's analyses.json `yardsticks`; `<name>_h<N>`: its first N steps)."""
ALPHA = 0.05
"""Family-wise error rate of the closed-loop comparisons (Holm-corrected) and 1 - the offline intervals' level."""
SUMMARY_METRICS = ("flow_loss", "ce_loss", "token_accuracy", "action_l2", "translation_error_m", "decode_exact")
OFFLINE_COLUMNS = (
    "flow_loss", "ce_loss", "token_accuracy", "number_token_accuracy", "direction_token_accuracy", "action_l2",
    "action_mse", "translation_error_m", "rotation_error_rad", "gripper_error", "decode_parsed", "decode_exact",
    "decode_direction_accuracy",
)  # fmt: skip


@dataclasses.dataclass(frozen=True, kw_only=True)
class MethodResult:
    run_id: str
    evaluation: dict[str, Any]  # evaluation.json

    @property
    def method(self) -> str:
        return self.evaluation["method"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReportData:
    parent_run_id: str
    experiment_id: str
    tags: dict[str, str]
    analyses: dict[str, Any]  # analyses.json
    methods: tuple[MethodResult, ...]
    curves: dict[str, dict[str, list[tuple[int, float]]]] = dataclasses.field(default_factory=dict)
    # method -> metric key (val/flow_loss, ...) -> [(step, value)] from its training run's metric history

    @property
    def yardsticks(self) -> dict[str, dict[str, Any]]:
        return self.analyses.get("yardsticks") or {}


# -- reading MLflow -------------------------------------------------------------------------------------


def _json_artifact(client: Any, run_id: str, name: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run_id, name, tmp)
        except Exception as exc:  # MlflowException or an OSError from the artifact store
            raise ValueError(f"MLflow run {run_id}: cannot read artifact {name!r}: {exc}") from None
        return json.loads(Path(path).read_text())


def latest_parent_run(client: Any, experiment: str) -> str:
    """The newest finished evaluate parent run of an experiment."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"no MLflow experiment {experiment!r}: run the evaluate stage first")
    runs = client.search_runs(
        [exp.experiment_id],
        filter_string=f"tags.`{ROLE_TAG}` = '{PARENT_ROLE}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    if not runs:
        raise ValueError(f"MLflow experiment {experiment!r} has no finished evaluate run")
    return runs[0].info.run_id


def load_report_data(client: Any, parent_run_id: str) -> ReportData:
    """The parent run's analyses and every method child's evaluation, in the order the parent lists."""
    parent = client.get_run(parent_run_id)
    if parent.data.tags.get(ROLE_TAG) != PARENT_ROLE:
        raise ValueError(f"MLflow run {parent_run_id} is not an evaluate parent run (tag {ROLE_TAG}={PARENT_ROLE})")
    analyses = _json_artifact(client, parent_run_id, ANALYSES_FILE)
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{parent_run_id}' and tags.`{ROLE_TAG}` = '{METHOD_ROLE}'",
    )
    by_method = {}
    for run in children:
        result = MethodResult(
            run_id=run.info.run_id, evaluation=_json_artifact(client, run.info.run_id, EVALUATION_FILE)
        )
        by_method[result.method] = result
    missing = [m for m in analyses["methods"] if m not in by_method]
    if missing:
        raise ValueError(f"evaluate run {parent_run_id}: no child run for methods {missing}")
    methods = tuple(by_method[m] for m in analyses["methods"])
    return ReportData(
        parent_run_id=parent_run_id,
        experiment_id=parent.info.experiment_id,
        tags=dict(parent.data.tags),
        analyses=analyses,
        methods=methods,
        curves={r.method: learning_curves(client, r.evaluation.get("source_run_id")) for r in methods},
    )


def learning_curves(client: Any, run_id: str | None) -> dict[str, list[tuple[int, float]]]:
    """The training run's validation history: metric key -> [(step, value)] (empty without a run)."""
    if not run_id:
        return {}
    out = {}
    for key, _ in plots.LEARNING_METRICS:
        history = client.get_metric_history(run_id, key)
        out[key] = sorted((int(m.step), float(m.value)) for m in history)
    return out


# -- formatting -----------------------------------------------------------------------------------------


def _num(value: Any, digits: int = 4) -> str:
    if value is None:
        return "n/a"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _interval(e: dict[str, Any] | None, kind: str) -> str:
    return "n/a" if e is None else f"[{e[f'{kind}_low']:.2f}, {e[f'{kind}_high']:.2f}]"


def _success(e: dict[str, Any] | None) -> str:
    return "not run" if e is None else f"{e['successes']}/{e['trials']} ({100 * e['rate']:.0f}%)"


class _Links:
    def __init__(self, ui_url: str | None, experiment_id: str) -> None:
        self.ui_url, self.experiment_id = (ui_url or "").rstrip("/"), experiment_id

    def run(self, run_id: str | None, experiment_id: str | None = None) -> Inline:
        if not run_id:
            return "n/a"
        if not self.ui_url:
            return run_id
        exp = experiment_id or self.experiment_id
        return Link(run_id[:12], f"{self.ui_url}/#/experiments/{exp}/runs/{run_id}")

    def training(self, evaluation: dict[str, Any]) -> Inline:
        return self.run(evaluation.get("source_run_id"), evaluation.get("source_experiment_id"))


# -- sections -------------------------------------------------------------------------------------------


def _weights(ev: dict[str, Any]) -> str:
    w = ev.get("weights")
    if not w:
        return f"{ev.get('preset')} step {ev.get('step')}"
    if w["weights"] == "ema" and w.get("ema"):
        e = w["ema"]
        return f"{ev.get('preset')} step {w['step']}, EMA {e['decay']:.4g} from step {e['start_step']}"
    return f"{ev.get('preset')} step {w['step']}, raw weights"


def _comparison(data: ReportData, links: _Links) -> list[Block]:
    headers = ["method", "weights evaluated", "seen success", "seen 95% CP", "seen 95% UMAU", "unseen success",
               "unseen 95% CP", "unseen 95% UMAU", *(f"unseen {m}" for m in SUMMARY_METRICS), "training run",
               "evaluate run"]  # fmt: skip
    rows = []
    for r in data.methods:
        ev, cl = r.evaluation, r.evaluation.get("closed_loop") or {}
        seen, unseen = cl.get("seen"), cl.get("unseen")
        offline = ev["offline"]["unseen"]
        rows.append(
            [ev["method"], _weights(ev), _success(seen), _interval(seen, "cp"),
             _interval(seen, "umau"), _success(unseen), _interval(unseen, "cp"), _interval(unseen, "umau"),
             *(_num(offline.get(m)) for m in SUMMARY_METRICS), links.training(ev), links.run(r.run_id)]
        )  # fmt: skip
    for name, doc in data.yardsticks.items():
        cl, offline = doc.get("closed_loop") or {}, (doc.get("offline") or {}).get("unseen") or {}
        seen, unseen = cl.get("seen"), cl.get("unseen")
        rows.append(
            [name, yardstick_description(name), _success(seen) if cl else "n/a", _interval(seen, "cp"),
             _interval(seen, "umau"), _success(unseen) if cl else "n/a", _interval(unseen, "cp"),
             _interval(unseen, "umau"), *(_num(offline.get(m)) for m in SUMMARY_METRICS), "n/a", "n/a"]
        )  # fmt: skip
    return [
        Heading("Comparison of methods"),
        Paragraph(
            "Closed-loop success pools the trials of the seen (training) and unseen (held-out) embodiments; "
            "intervals are 95% Clopper-Pearson (CP) and the randomized UMAU interval of Vincent et al. (2024) "
            "that the LAP paper uses (docs/evaluation.md). The UMAU interval has exact coverage because it is "
            "randomized by one uniform draw per experiment; with few trials and a small draw it can be very short "
            "(even [0.00, 0.00] at 0 successes): CP is the conservative, non-randomized reading. Offline metrics "
            "are on the held-out embodiments' shards."
        ),
        Table(headers, rows, id="comparison"),
        *_pairs_table(data),
    ]


def _pairs_table(data: ReportData) -> list[Block]:
    pairs = paired_comparisons(data)
    if not pairs:
        return []
    headers = ["embodiments", "policy A", "policy B", "A success", "B success", "only A", "only B", "raw p",
               "Holm p", f"different at {ALPHA:g} (Holm)"]  # fmt: skip
    rows = [[p["population"], p["a"], p["b"], f"{p['a_successes']}/{p['trials']}", f"{p['b_successes']}/{p['trials']}",
             str(p["a_only"]), str(p["b_only"]), f"{p['p']:.3g}", f"{p['holm_p']:.3g}",
             "yes" if p["holm_p"] < ALPHA else "no"] for p in pairs]  # fmt: skip
    return [
        Paragraph(
            "Paired closed-loop comparisons: two-sided exact McNemar tests on the same seeded trials. The family, "
            "fixed by the evaluate config before the run, is every pair of the policies run in closed loop (the "
            "methods and the blind expert) within one population (seen embodiments; held-out embodiments pooled); "
            f"Holm's step-down method corrects each family at a family-wise error rate of {ALPHA:g}. Only the Holm "
            "p-value is read."
        ),
        Table(headers, rows, id="pairs"),
    ]


def seeds_sentence(analyses: dict[str, Any]) -> str:
    """Which trial seeds every closed-loop table here was run on, and their role (evaluate.seed_ranges)."""
    seeds = analyses.get("trial_seeds") or {}
    if not seeds.get("trial_seeds"):
        return "Trial seeds: not recorded."
    first, last = seeds["trial_seeds"]
    role = seeds.get("role", "unrecorded")
    ranges = seeds.get("seed_ranges") or {}
    what = {"test": "test seeds: nothing was chosen on them", "tuning": "tuning seeds: not a result"}.get(role, role)
    text = f"Trial seeds {first}-{last} (trial i of every (embodiment, task) starts from seed first + i), {what}"
    if ranges:
        text += f" (tuning {ranges['tuning'][0]}-{ranges['tuning'][1]}, test {ranges['test'][0]}-{ranges['test'][1]})"
    return text + f"; none is any of the {seeds.get('recorded_seeds_checked', 0)} recorded demonstrations' seeds."


def _closed_loop(data: ReportData, figure: str | None) -> list[Block]:
    blocks: list[Block] = [Heading("Closed-loop success per embodiment and task")]
    results = closed_loop_results(data)
    if not any(results.values()):
        return blocks + [Paragraph("Not run (evaluate.closed_loop.enabled is false).")]
    blocks.append(Paragraph(seeds_sentence(data.analyses)))
    keys = []
    for cl in results.values():
        for t in (cl or {}).get("tasks", []):
            if (t["embodiment"], t["task"], t["seen"]) not in keys:
                keys.append((t["embodiment"], t["task"], t["seen"]))
    headers = ["embodiment", "task", "seen"] + [f"{m} {c}" for m in results for c in ("success", "95% CP", "95% UMAU")]
    rows = []
    for emb, task, seen in sorted(keys, key=lambda k: (not k[2], k[0], k[1])):
        row: list[Inline] = [emb, task, "yes" if seen else "no"]
        for cl in results.values():
            found = [t["estimate"] for t in (cl or {}).get("tasks", []) if (t["embodiment"], t["task"]) == (emb, task)]
            e = found[0] if found else None
            row += [_success(e), _interval(e, "cp"), _interval(e, "umau")]
        rows.append(row)
    blocks.append(Table(headers, rows, id="closed-loop"))
    if figure:
        blocks.append(Figure(figure, "Success rate per (embodiment, task) and pooled, with 95% intervals"))
    return blocks


def _training_seeds(data: ReportData) -> list[Block]:
    """Each method's training seeds in closed loop, their mean and spread, and the pairs compared over seeds and
    trials (lap.eval.seeds), read only after Holm's correction."""
    doc = data.analyses.get("seeds")
    if not doc:
        return []
    blocks: list[Block] = [Heading("Training seeds")]
    populations = [w for w in ("seen", "unseen") if doc.get(w)]
    most = max((m["seeds"] for w in populations for m in doc[w]["methods"].values()), default=0)
    if most <= 1:
        return blocks + [Paragraph(
            "One training seed per method (evaluate.seed_runs is empty): every comparison above counts the variance "
            "of the trials only, not of the training seed; a different initialisation may rank the methods "
            "differently. The seeds profile (`make run PROFILE=seeds`) trains more."
        )]  # fmt: skip
    headers = ["embodiments", "method", "seeds", "successes per seed", "mean rate", "sd over seeds", "range"]
    rows = []
    for which in populations:
        trials = doc[which]["trials"]
        for method, m in doc[which]["methods"].items():
            per_seed = ", ".join(f"{r['successes']}/{trials} (seed {r['seed']})" for r in m["per_seed"])
            rows.append([which, method, str(m["seeds"]), per_seed, f"{m['mean_rate']:.3f}", f"{m['sd_rate']:.3f}",
                         f"{m['min_rate']:.3f}-{m['max_rate']:.3f}"])  # fmt: skip
    blocks.append(Table(headers, rows, id="training-seeds"))
    headers = ["embodiments", "A", "B", "seeds A/B", "A - B", f"{doc['confidence']:.0%} interval", "raw p", "Holm p",
               f"different at {ALPHA:g} (Holm)"]  # fmt: skip
    pairs = [(which, c) for which in populations for c in doc[which]["comparisons"]]
    rows = [[which, c["a"], c["b"], f"{c['seeds'][0]}/{c['seeds'][1]}", f"{c['difference']:+.3f}",
             f"[{c['low']:+.3f}, {c['high']:+.3f}]", f"{c['p_value']:.3g}", f"{c['p_holm']:.3g}",
             "yes" if c["p_holm"] < ALPHA else "no"] for which, c in pairs]  # fmt: skip
    read = [f"{c['a']} {'above' if c['difference'] > 0 else 'below'} {c['b']} ({which}, Holm p {c['p_holm']:.3g})"
            for which, c in pairs if c["p_holm"] < ALPHA]  # fmt: skip
    blocks += [
        Paragraph(
            "Each pair compared over both sources of variance: a two-level bootstrap that draws each method's "
            f"training seeds, then the shared trials ({doc['resamples']} resamples, lap/eval/seeds.py, "
            f"docs/evaluation.md); the family is {doc['family']}, corrected by Holm's method. "
            + (
                "Different after correction: " + "; ".join(read) + "."
                if read
                else "No pair is different after correction."
            )
            + " With three seeds the seed level is estimated from three models: a spread it did not draw is not "
            "in the interval."
        ),  # fmt: skip
        Table(headers, rows, id="seed-comparisons"),
    ]
    return blocks


def yardstick_name(base: str, horizon: int | None, full: int | None) -> str:
    """The yardstick `base` scored over a model's `horizon` steps: `base` itself when that is the whole chunk of
    `full` steps (or either is unknown), else `<base>_h<horizon>` (the evaluate stage writes both)."""
    return base if horizon is None or full is None or horizon >= full else f"{base}_h{horizon}"


def yardstick_description(name: str) -> str:
    """YARDSTICKS[name]; `mean_chunk_h4` is the mean chunk scored on the first 4 steps (a 4-step model's)."""
    base, _, steps = name.rpartition("_h")
    if base in YARDSTICKS and steps.isdigit():
        return f"{YARDSTICKS[base]}, its first {steps} steps (read against models with {steps}-step chunks)"
    return YARDSTICKS.get(name, "")


def closed_loop_results(data: ReportData) -> dict[str, dict[str, Any] | None]:
    """Closed-loop results by name: every method's, then the blind expert's (when it ran)."""
    results = {r.method: r.evaluation.get("closed_loop") for r in data.methods}
    for name, doc in data.yardsticks.items():
        if doc.get("closed_loop"):
            results[name] = doc["closed_loop"]
    return results


def offline_results(data: ReportData) -> dict[str, dict[str, Any]]:
    """Offline results by name: every method's, then the yardsticks' (mean and zero chunk)."""
    results = {r.method: r.evaluation["offline"] for r in data.methods}
    results |= {name: doc["offline"] for name, doc in data.yardsticks.items() if doc.get("offline")}
    return results


def _offline(data: ReportData, figure: str | None) -> list[Block]:
    headers = ["method", "embodiments", *OFFLINE_COLUMNS]
    pooled = [[name, which, *(_num(result[which].get(c)) for c in OFFLINE_COLUMNS)]
              for name, result in offline_results(data).items() for which in ("seen", "unseen")]  # fmt: skip
    groups = [
        [r.method, f"{g['split']}: {g['dataset']}/{g['embodiment']} (n={g['num_samples']})",
         *(_num(g["metrics"].get(c)) for c in OFFLINE_COLUMNS)]
        for r in data.methods for g in r.evaluation["offline"]["groups"]
    ]  # fmt: skip
    blocks: list[Block] = [
        Heading("Offline metrics: seen vs unseen embodiments"),
        Paragraph(
            "Validation split of the training embodiments (seen) and the held-out embodiments' shards (unseen): "
            "losses and token accuracy of the training forward, action prediction error of sampled chunks "
            "(normalized, and in metres / radians), and the greedy language-action decoded against the true motion. "
            "mean_chunk and zero_chunk predict one chunk for every row (the training split's mean normalized chunk, "
            "and the mid-range zero chunk), constant_text and frequent_text write one answer on every decoded row (the "
            "no-motion text, and the training split's most frequent text): a model that looks at its inputs must do "
            "better."
        ),
        Table(headers, pooled, id="offline"),
        *_offline_intervals(data),
    ]
    if figure:
        blocks.append(Figure(figure, "Offline metrics, seen vs unseen embodiments"))
    blocks += [Heading("Per dataset and embodiment", 3), Table(headers, groups, id="offline-groups")]
    return blocks


def _ci(iv: dict[str, Any] | None) -> str:
    return "n/a (< 2 episodes)" if not iv else f"{iv['estimate']:.4g} [{iv['low']:.4g}, {iv['high']:.4g}]"


def _offline_intervals(data: ReportData) -> list[Block]:
    """Each offline mean the report reads with its interval over episodes, and each method's paired difference from
    its yardsticks on the same rows."""
    rows = []
    named = [(r.method, r.evaluation.get("offline_intervals")) for r in data.methods]
    named += [(n, d.get("offline_intervals")) for n, d in data.yardsticks.items() if d.get("offline_intervals")]
    for name, ivs in named:
        for which in ("seen", "unseen"):
            for metric, iv in ((ivs or {}).get(which) or {}).items():
                diffs = ((ivs or {}).get("differences", {}).get(which) or {}).get(metric) or {}
                against = "; ".join(f"{n}: {_ci(d)}" for n, d in diffs.items()) or "-"
                episodes = str(iv["episodes"]) if iv else "n/a"
                rows.append([name, which, metric, _ci(iv), episodes, against])
    if not rows:
        return [Paragraph("No offline intervals were recorded (an evaluate run before they existed).")]
    level = _interval_level(data)
    return [
        Heading("Offline intervals over episodes", 3),
        Paragraph(
            f"{level} percentile bootstrap intervals that resample validation episodes, not rows (the rows of one "
            "episode are consecutive windows of one demonstration), with the seed and resample count of "
            "evaluate.offline; a difference is the method's mean minus the yardstick's on the same rows, resampled "
            "together (paired). A difference is read only when its interval excludes zero."
        ),
        Table(
            ["method", "embodiments", "metric", "mean [interval]", "episodes", "difference from [interval]"],
            rows,
            id="offline-intervals",
        ),  # fmt: skip
    ]


def _interval_level(data: ReportData) -> str:
    for r in data.methods:
        if conf := (r.evaluation.get("offline_intervals") or {}).get("confidence"):
            return f"{conf:.0%}"
    return f"{1 - ALPHA:.0%}"


def _curve(title: str, rows: Sequence[dict[str, Any]], xname: str, figure: str | None, links: _Links) -> list[Block]:
    blocks: list[Block] = [Heading(title)]
    if not rows:
        return blocks + [Paragraph("Not run: the finetune stage produced no checkpoints for this analysis.")]
    table = [[r["method"], _num(r["x"]), f"{r['successes']}/{r['trials']} ({100 * r['success_rate']:.0f}%)",
              f"[{r['cp_low']:.2f}, {r['cp_high']:.2f}]", f"[{r['umau_low']:.2f}, {r['umau_high']:.2f}]",
              links.run(r.get("run_id"))] for r in rows]  # fmt: skip
    blocks.append(Table(["method", xname, "success", "95% CP", "95% UMAU", "evaluate run"], table))
    if figure:
        blocks.append(Figure(figure, f"{title}: success against {xname}"))
    return blocks


def _scaling(rows: Sequence[dict[str, Any]], figure: str | None, links: _Links) -> list[Block]:
    blocks: list[Block] = [Heading("Scaling with model size")]
    if not rows:
        return blocks + [Paragraph("Not run: no pre-trained checkpoints of the size family were found.")]
    headers = ["method", "preset", "parameters", "token val loss", "% drop vs smallest", "flow val loss", "run"]
    table = [[r["method"], r["preset"], f"{r['num_parameters']:,}", _num(r["token_val_loss"]),
              _num(r["token_loss_drop_pct"], 3), _num(r["flow_val_loss"]), links.run(r.get("run_id"))]
             for r in rows]  # fmt: skip
    blocks.append(Table(headers, table, id="scaling"))
    if figure:
        blocks.append(Figure(figure, "Token validation loss as % drop vs the smallest model, and flow validation loss"))
    return blocks


def _tsne(data: ReportData, figure: str | None) -> list[Block]:
    blocks: list[Block] = [Heading("Embodiment representations (t-SNE)")]
    rows = []
    for r in data.methods:
        o = (r.evaluation.get("tsne") or {}).get("overlap")
        if o:
            rows.append([r.method, f"{o['overlap']:.3f}", f"{o['chance']:.3f}", _num(o["k"])])
    if not rows:
        return blocks + [Paragraph("No method with answer tokens was evaluated (the t-SNE embeds their pre-logits).")]
    blocks.append(Paragraph(
        "Mean VLM pre-logits over each sample's answer tokens, seen (circles) and unseen (crosses) embodiments. "
        "Overlap: share of an unseen sample's nearest neighbours (embedding space) that are seen samples; "
        "chance is that share with no embodiment structure."
    ))  # fmt: skip
    blocks.append(Table(["method", "overlap", "chance", "k"], rows, id="tsne"))
    if figure:
        blocks.append(Figure(figure, "t-SNE of answer embeddings, colored by embodiment"))
    return blocks


def _learning(data: ReportData, figure: str | None) -> list[Block]:
    blocks: list[Block] = [Heading("Learning curves")]
    rows = []
    for method, curves in data.curves.items():
        flow, acc = curves.get("val/flow_loss") or [], curves.get("val/token_accuracy") or []
        if flow or acc:
            rows.append([method, _num(flow[-1][0] if flow else acc[-1][0]), _num(flow[0][1] if flow else None),
                         _num(flow[-1][1] if flow else None), _num(acc[-1][1] if acc else None)])  # fmt: skip
    if not rows:
        return blocks + [Paragraph("No validation history in the training runs (tracking was off?).")]
    blocks.append(Paragraph(
        "Validation flow loss and token accuracy on the val split (seen embodiments) against the training step, "
        "from each method's training run in MLflow."
    ))  # fmt: skip
    blocks.append(Table(["method", "last step", "first val flow loss", "last val flow loss",
                         "last val token accuracy"], rows, id="learning"))  # fmt: skip
    if figure:
        blocks.append(Figure(figure, "Validation flow loss and token accuracy against the training step"))
    return blocks


def _stage_times(data: ReportData) -> list[Block]:
    times = data.analyses.get("stage_seconds") or {}
    blocks: list[Block] = [Heading("Where the time went")]
    if not times:
        return blocks + [Paragraph("The stage manifests recorded no wall times.")]
    rows = [[stage, f"{seconds:.0f}", f"{seconds / 60:.1f}"] for stage, seconds in times.items()]
    rows.append(["total", f"{sum(times.values()):.0f}", f"{sum(times.values()) / 60:.1f}"])
    blocks.append(Paragraph(
        "Wall time of each stage's work, from its manifest (interpreter start-up, a few seconds per stage, and "
        "the report itself are not included)."
    ))  # fmt: skip
    blocks.append(Table(["stage", "seconds", "minutes"], rows, id="stage-times"))
    return blocks + _trial_times(data)


def _trial_times(data: ReportData) -> list[Block]:
    """Closed-loop seconds per policy: the sum of its trials' own wall times (one core each, in parallel)."""
    rows = []
    for name, doc in closed_loop_results(data).items():
        trials = [t for task in (doc or {}).get("tasks", []) for t in task["trials"]]
        walls = [t["wall_seconds"] for t in trials if "wall_seconds" in t]
        if walls:
            rows.append([name, str(len(walls)), f"{sum(walls):.0f}", f"{sum(walls) / len(walls):.1f}"])
    if not rows:
        return []
    return [
        Paragraph("Closed-loop trials per policy: the sum of the trials' wall times (core-seconds; the trials run "
                  "in parallel, one core each) and the mean per trial (a trial ends at success or the time limit)."),
        Table(["policy", "trials", "core-seconds", "per trial"], rows, id="trial-times"),
    ]  # fmt: skip


def _reading(data: ReportData) -> list[Block]:
    return [Heading("What the numbers say"), Paragraph(" ".join(significance_sentences(data)))]


def paired_comparisons(data: ReportData) -> list[dict[str, Any]]:
    """Every pair of closed-loop policies (the methods in order, then the blind expert) per population (seen; held-out
    pooled): the two-sided exact McNemar p-value on the paired trials and its Holm adjustment within the population's
    family (all its pairs; the family follows from the evaluate config, not from the results)."""
    from lap.eval.closed_loop import ClosedLoopResult
    from lap.eval.paired import holm, pair_trials

    results = {k: ClosedLoopResult.from_dict(v) for k, v in closed_loop_results(data).items() if v}
    names, out = list(results), []
    for which in ("seen", "unseen"):
        family = []
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                if results[a].tasks and getattr(results[a], which) and getattr(results[b], which):
                    paired = pair_trials(results[a], results[b], which)
                    family.append({"population": which, "a": a, "b": b, "trials": paired.trials,
                                   "a_successes": paired.challenger_successes, "b_successes": paired.champion_successes,
                                   "a_only": paired.challenger_only, "b_only": paired.champion_only,
                                   "p": paired.two_sided_p_value()})  # fmt: skip
        for pair, adjusted in zip(family, holm([p["p"] for p in family]), strict=True):
            out.append(pair | {"holm_p": adjusted, "family_size": len(family)})
    return out


def significance_sentences(data: ReportData) -> list[str]:
    """What the numbers support, read only from corrected or interval-checked results: the closed-loop pairs that
    differ after Holm's correction of their population's family, and the offline differences from the yardsticks
    whose intervals over episodes exclude zero."""
    out = []
    pairs = paired_comparisons(data)
    for which in ("seen", "unseen"):
        family = [p for p in pairs if p["population"] == which]
        if not family:
            continue
        different = [_pair_text(p) for p in family if p["holm_p"] < ALPHA]
        same = [_pair_text(p) for p in family if p["holm_p"] >= ALPHA]
        out.append(
            f"Closed loop on the {which} embodiments (the same seeded trials for every policy, two-sided exact "
            f"McNemar tests; family: all {len(family)} pairs of policies on these embodiments, Holm-corrected at a "
            f"family-wise error rate of {ALPHA:g}): different after correction: {'; '.join(different) or 'none'}. "
            f"Not shown different: {'; '.join(same) or 'none'}."
        )
    out += _offline_sentences(data)
    return out or ["Nothing was evaluated in closed loop or offline."]


def _pair_text(p: dict[str, Any]) -> str:
    a, b, n = p["a"], p["b"], p["trials"]
    return f"{a} {p['a_successes']}/{n} vs {b} {p['b_successes']}/{n} (Holm p = {p['holm_p']:.3g})"


def _read_difference(name: str, value: float | None, iv: dict[str, Any] | None, lower_is_better: bool) -> str:
    shown = name if value is None else f"{name} {value:.3g}"
    if not iv:
        return f"{shown} (not read: no interval)"
    better = (iv["high"] < 0) if lower_is_better else (iv["low"] > 0)
    worse = (iv["low"] > 0) if lower_is_better else (iv["high"] < 0)
    verdict = "better" if better else "worse" if worse else "no difference shown"
    return f"{shown} ({verdict}: difference {iv['estimate']:+.3g} [{iv['low']:+.3g}, {iv['high']:+.3g}])"


def _offline_sentences(data: ReportData) -> list[str]:
    """Per population, each method's action_mse against its mean chunk and its decode direction accuracy against
    the constant answers, read through the paired intervals over episodes."""
    return [line for which in ("seen", "unseen") for line in _offline_population(data, which)]


def _offline_population(data: ReportData, which: str) -> list[str]:
    level, out, where = _interval_level(data), [], {"seen": "seen", "unseen": "held-out"}[which]
    full = (data.yardsticks.get("mean_chunk") or {}).get("action_horizon")
    mse, decode = [], {n: [] for n in ("constant_text", "frequent_text")}
    for r in data.methods:
        diffs = ((r.evaluation.get("offline_intervals") or {}).get("differences") or {}).get(which) or {}
        value = r.evaluation["offline"][which].get("action_mse")
        if value is not None:
            name = yardstick_name("mean_chunk", r.evaluation.get("action_horizon"), full)
            label = r.method if name == "mean_chunk" else f"{r.method} (against {name})"
            mse.append(_read_difference(label, value, (diffs.get("action_mse") or {}).get(name), True))
        accuracy = r.evaluation["offline"][which].get("decode_direction_accuracy")
        for base, found in decode.items():
            if accuracy is not None:
                iv = (diffs.get("decode_direction_accuracy") or {}).get(base)
                found.append(_read_difference(r.method, accuracy, iv, False))
    mean = _pooled(data.yardsticks.get("mean_chunk") or {}, which, "action_mse")
    if mse and mean is not None:
        out.append(
            f"Offline on the {where} embodiments, action_mse against the mean-chunk predictor's {mean:.3g} (the "
            f"paired difference and its {level} interval over episodes; read only where it excludes zero): "
            f"{'; '.join(mse)}."
        )
    texts = {base: (data.yardsticks.get(base) or {}).get("text") or base for base in decode}
    for base, found in decode.items():
        score = _pooled(data.yardsticks.get(base) or {}, which, "decode_direction_accuracy")
        same = base == "frequent_text" and texts[base] == texts["constant_text"]
        if found and score is not None and not same:  # one answer is one yardstick, however it was chosen
            also = " = frequent_text, the train split's most frequent answer" if (
                base == "constant_text" and texts[base] == texts["frequent_text"]) else ""  # fmt: skip
            out.append(
                f"Decode direction accuracy on the {where} embodiments against the constant answer {texts[base]!r} "
                f"({base}{also}, {score:.3g} on the same rows; {level} paired intervals over episodes): "
                f"{'; '.join(found)}."
            )
    return out


def _pooled(doc: dict[str, Any], which: str, metric: str) -> float | None:
    return ((doc.get("offline") or {}).get(which) or {}).get(metric)


# -- the report -----------------------------------------------------------------------------------------


def _figures(data: ReportData, fig_dir: Path) -> dict[str, str | None]:
    closed = {name: result for name, result in closed_loop_results(data).items() if result}
    offline = offline_results(data)
    tsne = {r.method: r.evaluation.get("tsne") for r in data.methods}
    a = data.analyses
    drawn = {
        "success": plots.plot_success(closed, fig_dir / "success.png"),
        "offline": plots.plot_offline(offline, fig_dir / "offline.png"),
        "data_efficiency": plots.plot_curve(a.get("data_efficiency", []), fig_dir / "data_efficiency.png",
                                            xlabel="demonstrations", title="Data efficiency"),
        "compute_efficiency": plots.plot_curve(a.get("compute_efficiency", []), fig_dir / "compute_efficiency.png",
                                               xlabel="fine-tuning steps", title="Compute efficiency"),
        "scaling": plots.plot_scaling(a.get("scaling", []), fig_dir / "scaling.png"),
        "tsne": plots.plot_tsne(tsne, fig_dir / "tsne.png"),
        "learning": plots.plot_learning_curves(data.curves, fig_dir / "learning.png"),
    }  # fmt: skip
    return {k: None if p is None else f"{fig_dir.name}/{p.name}" for k, p in drawn.items()}


def build_blocks(data: ReportData, figures: dict[str, str | None], ui_url: str | None) -> list[Block]:
    links = _Links(ui_url, data.experiment_id)
    a = data.analyses
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    intro: list[Inline] = ["Evaluate run ", links.run(data.parent_run_id), f"; report written {when}"]
    if sha := data.tags.get("git_sha"):
        intro.append(f"; code {sha[:12]}{' (dirty)' if data.tags.get('git_dirty') == 'true' else ''}")
    intro.append(f". Methods: {', '.join(r.method for r in data.methods)}.")
    return [
        Paragraph(intro),
        *_reading(data),
        *_comparison(data, links),
        *_closed_loop(data, figures["success"]),
        *_training_seeds(data),
        *_offline(data, figures["offline"]),
        *_learning(data, figures.get("learning")),
        *_curve("Data efficiency", a.get("data_efficiency", []), "demonstrations", figures["data_efficiency"], links),
        *_curve("Compute efficiency", a.get("compute_efficiency", []), "steps", figures["compute_efficiency"], links),
        *_scaling(a.get("scaling", []), figures["scaling"], links),
        *_tsne(data, figures["tsne"]),
        *_stage_times(data),
    ]


def write_report(data: ReportData, out_dir: str | Path, *, title: str, ui_url: str | None) -> dict[str, Path]:
    """report.md, report.html and figures/*.png under out_dir; returns their paths."""
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for old in fig_dir.glob("*.png"):  # a figure with nothing to draw this time must not linger
        old.unlink()
    figures = _figures(data, fig_dir)
    blocks = build_blocks(data, figures, ui_url)
    paths = {"markdown": out / "report.md", "html": out / "report.html"}
    paths["markdown"].write_text(to_markdown(title, blocks))
    paths["html"].write_text(to_html(title, blocks))
    logger.info(
        "report: %s, %s and %d figures", paths["markdown"], paths["html"], sum(1 for f in figures.values() if f)
    )
    return paths | {f"figure_{k}": out / v for k, v in figures.items() if v}
