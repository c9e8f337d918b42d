"""Offline evaluation of a checkpoint on the evaluation shards, per (split, dataset, embodiment) group.

Splits: `val` holds validation episodes of the training embodiments (seen); each `eval/<embodiment>`
holds a held-out embodiment (unseen). From the first `max_samples_per_split` robot rows of each split
(VQA rows are skipped and counted), batched within a group through the training Collator:

- flow_loss, ce_loss, token / number / direction token accuracy: LapModel.compute_loss with noise and
  flow times drawn from a seed of (eval seed, split, group, batch), the same for every method;
- action_l2, action_mse (normalized chunks) and translation_error_m, rotation_error_rad,
  gripper_error (unnormalized with the checkpoint's statistics): the chunk sampled from noise of the
  same seed against the true chunk (lap.eval.metrics);
- decode_* (language-action variants): the greedy answer of the first `decode_samples` rows of the
  group, parsed, against the true net motion;
- embeddings for the t-SNE: LapModel.answer_embeddings (mean pre-logits over the answer tokens) of
  the first `tsne_samples` rows of the group (variants with answer tokens).

Each pooled population (seen, unseen) also keeps the per-row values of ROW_METRICS with every row's episode
(`RowValues`), for the bootstrap over episodes (`offline_intervals`). The yardsticks a model is read against are
scored on exactly the same rows: constant chunks (`evaluate_constant_chunk`) and constant answers
(`evaluate_constant_text`: the no-motion text, the training split's most frequent text, `trivial_texts`).

True chunks are the shards' normalized chunks, clipped to [-1, 1] when they were written, so the
physical errors compare against the unnormalized clipped truth. Legend: B batch, A horizon, D 7, W width.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from lap.config import LanguageActionConfig, OfflineEvalConfig
from lap.data.collate import Collator
from lap.data.rows import row_to_sample
from lap.data.shard_files import iter_rows, load_manifest
from lap.eval.intervals import BootstrapInterval, paired_episode_bootstrap
from lap.eval.metrics import Sums, chunk_errors, decode_scores, physical_errors
from lap.language_action import NormStats, motion_to_text, unnormalize
from lap.methods import registry as methods
from lap.methods.lap import LapText
from lap.methods.vla0 import Vla0Digits
from lap.model.flow import sample_time
from lap.model.losses import answer_rows
from lap.types import ACTION_DIM, Batch, LASample, Tokenizer

logger = logging.getLogger(__name__)

PAD_MULTIPLE = 16
"""Text padding of evaluation batches: their longest sequence rounded up to this (lap.data.collate.Collator)."""
SEEN_SPLIT = "val"
UNSEEN_PREFIX = "eval/"
ROW_METRICS = ("action_l2", "action_mse", "decode_direction_accuracy")
"""The offline metrics whose per-row values are kept (`RowValues`) for intervals over episodes."""


class EvalPolicy(Protocol):
    """What the evaluation needs of a loaded checkpoint (lap.train.checkpoint.LoadedPolicy has these)."""

    model: Any  # lap.model.LapModel
    tokenizer: Tokenizer
    norm_stats: NormStats
    fast_tokenizer: Any  # lap.methods.pi05_fast.FastTokens of a FAST-target method, else None


@dataclasses.dataclass(frozen=True, kw_only=True)
class GroupResult:
    split: str
    dataset: str
    embodiment: str
    seen: bool
    num_samples: int
    metrics: dict[str, float | None]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Embeddings:
    """t-SNE inputs: one row per sample."""

    vectors: np.ndarray  # float32 [N, W]
    embodiment: np.ndarray  # str [N]
    seen: np.ndarray  # bool [N]

    def save(self, path: str | Path) -> Path:
        np.savez_compressed(path, vectors=self.vectors, embodiment=self.embodiment, seen=self.seen)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> Embeddings:
        with np.load(path, allow_pickle=False) as f:
            return cls(vectors=f["vectors"], embodiment=f["embodiment"].astype(str), seen=f["seen"].astype(bool))


@dataclasses.dataclass(frozen=True, kw_only=True)
class RowValues:
    """Per-row values of ROW_METRICS over a population's rows in read order, with each row's id and episode.

    Every method and yardstick reads the same rows in the same order, so equal `rows` pair them row by row."""

    rows: tuple[str, ...]  # split/dataset/embodiment/index in the group
    episodes: tuple[str, ...]  # dataset/embodiment/episode_id
    values: dict[str, np.ndarray]  # metric -> float64 [N], NaN where it was not computed (a row not decoded)

    @classmethod
    def empty(cls) -> RowValues:
        return cls(rows=(), episodes=(), values={m: np.zeros(0) for m in ROW_METRICS})

    @classmethod
    def of_group(cls, split: str, members: Sequence[LASample], values: dict[str, np.ndarray]) -> RowValues:
        rows = tuple(f"{split}/{s.dataset}/{s.embodiment}/{i}" for i, s in enumerate(members))
        episodes = tuple(f"{s.dataset}/{s.embodiment}/{s.episode_id}" for s in members)
        full = {m: np.asarray(values.get(m, np.full(len(members), np.nan)), np.float64) for m in ROW_METRICS}
        return cls(rows=rows, episodes=episodes, values=full)

    def concat(self, other: RowValues) -> RowValues:
        values = {m: np.concatenate([self.values[m], other.values[m]]) for m in ROW_METRICS}
        return RowValues(rows=self.rows + other.rows, episodes=self.episodes + other.episodes, values=values)


@dataclasses.dataclass(frozen=True, kw_only=True)
class OfflineResult:
    groups: tuple[GroupResult, ...]
    seen: dict[str, float | None]  # pooled over the seen groups' samples
    unseen: dict[str, float | None]
    skipped_vqa_rows: dict[str, int]  # split -> VQA rows passed over
    embeddings: Embeddings | None
    row_values: dict[str, RowValues] = dataclasses.field(default_factory=dict)  # "seen" / "unseen"

    def to_dict(self) -> dict[str, Any]:
        return {
            "groups": [g.to_dict() for g in self.groups],
            "seen": self.seen,
            "unseen": self.unseen,
            "skipped_vqa_rows": self.skipped_vqa_rows,
        }


def evaluation_splits(shards_dir: str | Path) -> list[str]:
    """`val` (when present) and every `eval/<embodiment>` split of a shards directory."""
    splits = sorted(load_manifest(shards_dir)["splits"])
    chosen = [s for s in splits if s == SEEN_SPLIT] + [s for s in splits if s.startswith(UNSEEN_PREFIX)]
    if not chosen:
        raise ValueError(f"{shards_dir}: no {SEEN_SPLIT!r} or {UNSEEN_PREFIX}<embodiment> split to evaluate on")
    return chosen


def read_split(shards_dir: str | Path, split: str, limit: int | None) -> tuple[list[LASample], int]:
    """The first `limit` robot rows of a split (all when None) and the number of VQA rows passed over."""
    manifest = load_manifest(shards_dir)
    files = manifest["splits"][split]["files"]
    samples, vqa = [], 0
    for row in iter_rows(Path(shards_dir), files, None, 2**62):
        if row["is_vqa"]:
            vqa += 1
            continue
        samples.append(row_to_sample(row))
        if limit is not None and len(samples) >= limit:
            break
    return samples, vqa


def make_collator(policy: EvalPolicy, shards_dir: str | Path, lang: LanguageActionConfig) -> Collator:
    """The training Collator of the checkpoint's variant (its own FAST tokenizer when it carries one)."""
    cfg = policy.model.config
    fmt = methods.make_target_format(
        cfg.variant, shards_dir=shards_dir, lang=lang, horizon=cfg.action_horizon, fast=policy.fast_tokenizer
    )
    return Collator(
        policy.tokenizer,
        fmt,
        max_token_len=cfg.max_token_len,
        action_horizon=cfg.action_horizon,
        state_bins=lang.state_bins,
        prompt_state=lang.prompt_state,
        truncation="count",
        pad_multiple=None if cfg.compile else PAD_MULTIPLE,
    )


def _seed(*parts: object) -> int:
    return int.from_bytes(hashlib.sha256("\x1f".join(map(str, parts)).encode()).digest()[:8], "big") >> 1


def _chunks(items: Sequence[LASample], size: int) -> Iterator[tuple[int, Sequence[LASample]]]:
    for i in range(0, len(items), size):
        yield i // size, items[i : i + size]


class _GroupEval:
    """Metric sums and embeddings of one group, batch by batch."""

    def __init__(self, policy: EvalPolicy, collator: Collator, cfg: OfflineEvalConfig, lang: LanguageActionConfig):
        self.policy, self.collator, self.cfg, self.lang = policy, collator, cfg, lang
        self.sums = Sums()
        self.embeddings: list[np.ndarray] = []
        self.decoded = 0
        self.per_row: dict[str, list[float]] = {m: [] for m in ROW_METRICS}  # NaN where not computed

    def _keep_rows(self, start: int, values: dict[str, np.ndarray]) -> None:
        """Per-row values of the batch's rows from `start` (its first rows, for the decoded ones)."""
        for name in ROW_METRICS:
            if name in values:
                v = np.asarray(values[name], dtype=np.float64)
                self.per_row[name][start : start + len(v)] = v.tolist()

    def batch(self, samples: Sequence[LASample], seed: int) -> None:
        model, mc = self.policy.model, self.policy.model.config
        device = next(model.parameters()).device
        batch = self.collator.collate(samples).to(device)
        for column in self.per_row.values():
            column.extend([float("nan")] * len(samples))
        # Noise and flow times from the batch's seed (CPU generator: the same numbers on any device).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            noise = torch.randn(len(samples), mc.action_horizon, mc.action_dim).to(device)
            time = sample_time(len(samples), mc.time_beta, mc.time_min, device=torch.device("cpu")).to(device)
        _, metrics = model.compute_loss(batch, noise=noise, time=time)
        self._losses(batch, metrics)
        if mc.has_expert:
            self._actions(model.sample_actions(batch, num_steps=self.cfg.flow_steps, noise=noise), batch)
        elif isinstance(self.collator.target_format, Vla0Digits):
            self._actions(self._vla0_chunks(batch, self.collator.target_format), batch)
        if isinstance(self.collator.target_format, LapText) and self.decoded < self.cfg.decode_samples:
            self._decode(batch, samples)
        have = sum(len(e) for e in self.embeddings)
        if mc.has_ce and have < self.cfg.tsne_samples:
            vectors = model.answer_embeddings(batch).float().cpu().numpy()
            self.embeddings.append(vectors[: self.cfg.tsne_samples - have])

    def _losses(self, batch: Batch, metrics: dict[str, torch.Tensor]) -> None:
        counted_B = batch.ce_weight > 0
        rows_BL = answer_rows(batch.token_valid, batch.target_mask) & counted_B[:, None]
        has_answer_B = rows_BL.any(dim=1)
        if self.policy.model.config.has_expert:
            self.sums.add_mean("flow_loss", float(metrics["flow_loss"]), int((batch.flow_weight > 0).sum()))
        if self.policy.model.config.has_ce:
            self.sums.add_mean("ce_loss", float(metrics["ce_loss"]), int((counted_B & has_answer_B).sum()))
            targets = batch.tokens[:, 1:][rows_BL]
            self.sums.add_mean("token_accuracy", float(metrics["token_accuracy"]), targets.numel())
            classes = self.policy.model.token_classes
            for name in ("number", "direction"):
                n = int(getattr(classes, name).to(targets.device)[targets].sum()) if classes is not None else 0
                self.sums.add_mean(f"{name}_token_accuracy", float(metrics[f"{name}_token_accuracy"]), n)

    def _vla0_chunks(self, batch: Batch, fmt: Vla0Digits) -> torch.Tensor:
        """VLA-0's chunks: the greedy answers decoded; an answer that is not H x 7 integers scores as the
        all-zero (mid-range) chunk, and decode_parsed counts how many did parse."""
        ids = self.policy.model.generate(batch, max_new_tokens=self.policy.model.config.max_token_len)
        chunks, parsed = np.zeros((batch.batch_size, fmt.horizon, fmt.dim)), np.zeros(batch.batch_size)
        for b, row in enumerate(ids.cpu().tolist()):
            try:
                chunks[b], parsed[b] = fmt.decode_text(self.policy.tokenizer.decode(row).strip()), 1.0
            except ValueError:
                parsed[b] = 0.0
        self.sums.add({"decode_parsed": parsed})
        return torch.from_numpy(chunks)

    def _actions(self, pred_BAD: torch.Tensor, batch: Batch) -> None:
        pred = pred_BAD.float().cpu().numpy()
        true = batch.actions[:, : pred.shape[1]].float().cpu().numpy()  # VLA-0 predicts the first 10 steps
        stats = self.policy.norm_stats["actions"]
        errors = chunk_errors(pred, true)
        self.sums.add(errors)
        self._keep_rows(len(self.per_row["action_l2"]) - len(pred), errors)
        self.sums.add(physical_errors(unnormalize(pred, stats), unnormalize(true, stats)))

    def _decode(self, batch: Batch, samples: Sequence[LASample]) -> None:
        take = min(len(samples), self.cfg.decode_samples - self.decoded)
        rows = torch.arange(take, device=batch.tokens.device)
        sub = Batch(**{f.name: _rows(getattr(batch, f.name), rows) for f in dataclasses.fields(Batch)})
        ids = self.policy.model.generate(sub, max_new_tokens=self.cfg.decode_max_tokens).cpu().tolist()
        texts = [self.policy.tokenizer.decode(row).strip() for row in ids]
        truth = np.stack([s.motion for s in samples[:take]])
        scores = decode_scores(texts, truth, self.lang)
        self.sums.add(scores)
        self._keep_rows(len(self.per_row["action_l2"]) - len(samples), scores)
        self.decoded += take


def _rows(value: Any, rows: torch.Tensor) -> Any:
    return None if value is None else value.index_select(0, rows)


def _groups(samples: Sequence[LASample]) -> dict[tuple[str, str], list[LASample]]:
    out: dict[tuple[str, str], list[LASample]] = {}
    for s in samples:
        out.setdefault((s.dataset, s.embodiment), []).append(s)
    return dict(sorted(out.items()))


@torch.no_grad()
def evaluate_offline(
    policy: EvalPolicy,
    shards_dir: str | Path,
    cfg: OfflineEvalConfig,
    lang: LanguageActionConfig,
    *,
    name: str = "checkpoint",
    progress: bool = True,
) -> OfflineResult:
    """Every metric of the module docstring, per group and pooled over seen and unseen groups."""
    policy.model.eval()
    collator = make_collator(policy, shards_dir, lang)
    groups, pooled, skipped = [], {True: Sums(), False: Sums()}, {}
    rows = {True: RowValues.empty(), False: RowValues.empty()}
    vectors, labels, seen_flags = [], [], []
    for split in evaluation_splits(shards_dir):
        samples, skipped[split] = read_split(shards_dir, split, cfg.max_samples_per_split)
        seen = split == SEEN_SPLIT
        for (dataset, embodiment), members in _groups(samples).items():
            ev = _GroupEval(policy, collator, cfg, lang)
            chunks = _chunks(members, cfg.batch_size)
            total = -(-len(members) // cfg.batch_size)
            for i, chunk in tqdm(chunks, total=total, desc=f"{name} {split} {embodiment}", disable=not progress):
                ev.batch(chunk, _seed(cfg.seed, split, dataset, embodiment, i))
            groups.append(
                GroupResult(split=split, dataset=dataset, embodiment=embodiment, seen=seen,
                            num_samples=len(members), metrics=ev.sums.means())
            )  # fmt: skip
            pooled[seen] = pooled[seen].merge(ev.sums)
            per_row = {m: np.asarray(v, np.float64) for m, v in ev.per_row.items()}
            rows[seen] = rows[seen].concat(RowValues.of_group(split, members, per_row))
            for e in ev.embeddings:
                vectors.append(e)
                labels += [embodiment] * len(e)
                seen_flags += [seen] * len(e)
            logger.info("%s: %s %s/%s: %d samples", name, split, dataset, embodiment, len(members))
    if collator.num_truncated:
        logger.warning("%s: %d token sequences cut at max_token_len", name, collator.num_truncated)
    embeddings = None
    if vectors:
        embeddings = Embeddings(
            vectors=np.concatenate(vectors).astype(np.float32), embodiment=np.array(labels), seen=np.array(seen_flags)
        )
    return OfflineResult(
        groups=tuple(groups),
        seen=pooled[True].means(),
        unseen=pooled[False].means(),
        skipped_vqa_rows=skipped,
        embeddings=embeddings,
        row_values={"seen": rows[True], "unseen": rows[False]},
    )


# -- predictors that ignore the observation: what a model's offline error must beat ------------------------


def mean_training_chunk(shards_dir: str | Path, max_rows: int | None = None) -> np.ndarray:
    """float32 [A, D]: the mean normalized chunk of the train split's robot rows (the first max_rows; all when None)."""
    manifest = load_manifest(shards_dir)
    files = manifest["splits"]["train"]["files"]
    total, n = None, 0
    for row in iter_rows(Path(shards_dir), files, ["actions", "is_vqa"], max_rows or 2**62):
        if row["is_vqa"]:
            continue
        chunk = np.asarray(row["actions"], dtype=np.float64)
        total = chunk if total is None else total + chunk
        n += 1
    if not n:
        raise ValueError(f"{shards_dir}: the train split has no robot rows to average")
    return (total / n).reshape(-1, ACTION_DIM).astype(np.float32)


def _constant_answer(
    shards_dir: str | Path, cfg: OfflineEvalConfig,
    score: Callable[[Sequence[LASample]], tuple[Sums, dict[str, np.ndarray]]],
) -> OfflineResult:  # fmt: skip
    """An answer that ignores the observation, scored on evaluate_offline's rows, groups and pooling: `score`
    gives a group's sums and its per-row values (the intervals' rows)."""
    groups, pooled, skipped = [], {True: Sums(), False: Sums()}, {}
    rows = {True: RowValues.empty(), False: RowValues.empty()}
    for split in evaluation_splits(shards_dir):
        samples, skipped[split] = read_split(shards_dir, split, cfg.max_samples_per_split)
        seen = split == SEEN_SPLIT
        for (dataset, embodiment), members in _groups(samples).items():
            sums, per_row = score(members)
            rows[seen] = rows[seen].concat(RowValues.of_group(split, members, per_row))
            groups.append(GroupResult(split=split, dataset=dataset, embodiment=embodiment, seen=seen,
                                      num_samples=len(members), metrics=sums.means()))  # fmt: skip
            pooled[seen] = pooled[seen].merge(sums)
    return OfflineResult(
        groups=tuple(groups),
        seen=pooled[True].means(),
        unseen=pooled[False].means(),
        skipped_vqa_rows=skipped,
        embeddings=None,
        row_values={"seen": rows[True], "unseen": rows[False]},
    )


def evaluate_constant_chunk(
    chunk_AD: np.ndarray, norm: NormStats, shards_dir: str | Path, cfg: OfflineEvalConfig, *, horizon: int | None = None
) -> OfflineResult:
    """The chunk errors (normalized and physical) of predicting `chunk_AD` (normalized) for every row, on the same
    rows, groups and pooling as evaluate_offline: the yardstick a model's offline error is read against.
    `horizon` scores the first steps only (a model with a shorter chunk, VLA-0's, is read against the same)."""
    stats = norm["actions"]

    def score(members: Sequence[LASample]) -> tuple[Sums, dict[str, np.ndarray]]:
        sums = Sums()
        true = np.stack([s.actions for s in members]).astype(np.float64)[:, :horizon]
        pred = np.broadcast_to(np.asarray(chunk_AD, np.float64)[: true.shape[1]], true.shape)
        errors = chunk_errors(pred, true)
        sums.add(errors)
        sums.add(physical_errors(unnormalize(pred, stats), unnormalize(true, stats)))
        return sums, errors

    return _constant_answer(shards_dir, cfg, score)


# -- answers that ignore the observation: what a model's decode scores must beat ------------------------------


def training_answers(shards_dir: str | Path, lang: LanguageActionConfig, max_rows: int | None = None) -> dict[str, Any]:
    """The train split's robot rows' language-action texts (the first max_rows rows in file order; all when None):
    the counts of each text and how many state an open gripper (motion gripper >= lang.gripper_threshold)."""
    files = load_manifest(shards_dir)["splits"]["train"]["files"]
    counts: dict[str, int] = {}
    rows = opened = 0
    for row in iter_rows(Path(shards_dir), files, ["target_text", "motion", "is_vqa"], max_rows or 2**62):
        if row["is_vqa"]:
            continue
        counts[row["target_text"]] = counts.get(row["target_text"], 0) + 1
        opened += float(row["motion"][6]) >= lang.gripper_threshold
        rows += 1
    if not rows:
        raise ValueError(f"{shards_dir}: the train split has no robot rows whose texts to count")
    return {"counts": counts, "rows": rows, "open_gripper_rows": opened}


def trivial_texts(shards_dir: str | Path, lang: LanguageActionConfig, max_rows: int | None = None) -> dict[str, str]:
    """The two constant answers a model's decode scores are read against, both chosen on the train split only:
    constant_text: the text the encoder writes for zero motion, with the gripper state the train texts state most
    often (open on a tie); frequent_text: the train split's most frequent text (the alphabetically first on a tie).
    """
    answers = training_answers(shards_dir, lang, max_rows)
    gripper = 1.0 if 2 * answers["open_gripper_rows"] >= answers["rows"] else 0.0
    still = motion_to_text(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, gripper]), lang)
    frequent = min(answers["counts"].items(), key=lambda kv: (-kv[1], kv[0]))[0]
    return {"constant_text": str(still), "frequent_text": frequent}


def evaluate_constant_text(
    text: str, shards_dir: str | Path, cfg: OfflineEvalConfig, lang: LanguageActionConfig
) -> OfflineResult:
    """The decode scores of answering `text` on every row a model decodes (the first `decode_samples` rows of each
    group of evaluate_offline's rows), against the same true motions, pooled the same way."""

    def score(members: Sequence[LASample]) -> tuple[Sums, dict[str, np.ndarray]]:
        sums, decoded = Sums(), members[: cfg.decode_samples]
        if not decoded:
            return sums, {}
        scores = decode_scores([text] * len(decoded), np.stack([s.motion for s in decoded]), lang)
        sums.add(scores)
        pad = np.full(len(members) - len(decoded), np.nan)
        return sums, {m: np.concatenate([v, pad]) for m, v in scores.items()}

    return _constant_answer(shards_dir, cfg, score)


# -- intervals over episodes -----------------------------------------------------------------------------------


def _paired_rows(mine: RowValues, theirs: RowValues, what: str) -> None:
    if mine.rows != theirs.rows:
        raise ValueError(f"offline intervals: {what} was scored on other rows than the method ({len(theirs.rows)} "
                         f"against {len(mine.rows)}); the yardsticks must read evaluate_offline's rows")  # fmt: skip


def offline_intervals(
    result: OfflineResult,
    against: dict[str, dict[str, OfflineResult]],
    *,
    resamples: int,
    seed: int,
    confidence: float,
) -> dict[str, Any]:
    """Bootstrap intervals over episodes (lap.eval.intervals.paired_episode_bootstrap) of each ROW_METRICS mean,
    per population, and of its paired difference (result - yardstick, on the same rows) against each yardstick of
    `against` (metric -> yardstick name -> its OfflineResult). The same seed for every metric and method, so every
    mean over one set of episodes is resampled with the same draws. An interval is None with < 2 episodes."""
    out: dict[str, Any] = {"confidence": confidence, "resamples": resamples, "seed": seed, "unit": "episode"}
    out["differences"] = {}
    for which, mine in result.row_values.items():
        means, diffs = {}, {}
        for metric in ROW_METRICS:
            values = mine.values[metric]
            if not np.isfinite(values).any():
                continue
            means[metric] = _as_dict(paired_episode_bootstrap(values, None, mine.episodes, resamples=resamples,
                                                              seed=seed, confidence=confidence))  # fmt: skip
            for name, yard in against.get(metric, {}).items():
                theirs = yard.row_values[which]
                _paired_rows(mine, theirs, f"{which} {metric} of {name}")
                diffs.setdefault(metric, {})[name] = _as_dict(paired_episode_bootstrap(
                    values, theirs.values[metric], mine.episodes, resamples=resamples, seed=seed,
                    confidence=confidence))  # fmt: skip
        out[which], out["differences"][which] = means, diffs
    return out


def _as_dict(interval: BootstrapInterval | None) -> dict[str, Any] | None:
    return None if interval is None else interval.to_dict()
