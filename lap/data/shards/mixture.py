"""Mixture weights -> how many times each training step of each source is written.

With n_i training steps in source i and weight w_i (times n_i when balance_weights, as the
reference), the target share is p_i = w_i / sum_j w_j. The stage writes N training rows: by default
the most the mixture allows without repeating any step, N = min_i n_i / p_i, or `num_samples`.
Source i is then written at rate r_i = p_i N / n_i copies per step (< 1 drops steps, > 1 repeats
them), realized exactly by systematic sampling: step j (0-based, in the source's fixed block and
episode order) gets floor((j + 1) r_i + u_i) - floor(j r_i + u_i) copies, with a seeded offset u_i in
[0, 1). The copies telescope, so source i gets exactly floor(n_i r_i + u_i) rows: every share is
within 1 / N of its target. Dropped steps are spread evenly over each episode instead of clustering.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from lap.data.config import DataConfig
from lap.hashing import stable_unit


@dataclasses.dataclass(frozen=True, kw_only=True)
class SourcePlan:
    """How one source enters the training split."""

    name: str
    weight: float  # as configured
    target: float  # p_i, the share of the training rows it should get
    train_steps: int  # n_i
    rate: float  # r_i, copies per step
    offset: float  # u_i
    rows: int  # exactly floor(n_i r_i + u_i)

    def copies(self, first_step: int, num_steps: int) -> np.ndarray:
        """[num_steps] copies of the source's training steps first_step .. first_step + num_steps - 1."""
        j = np.arange(first_step, first_step + num_steps + 1, dtype=np.float64)
        marks = np.floor(j * self.rate + self.offset).astype(np.int64)
        return np.diff(marks)


def _rows(train_steps: int, rate: float, offset: float) -> int:
    return int(np.floor(np.float64(train_steps) * rate + offset))


def plan_mixture(
    data: DataConfig, train_steps: Mapping[str, int], *, num_samples: int | None, seed: int
) -> dict[str, SourcePlan]:
    """One plan per source of the mixture (weight-0 sources get rate 0)."""
    weights = {}
    for source in data.sources:
        steps = int(train_steps.get(source.name, 0))
        if source.weight > 0 and steps == 0:
            raise ValueError(
                f"source {source.name!r} has weight {source.weight:g} but no training steps "
                "(all its episodes are held out, in validation, or skipped); a source that only evaluates or "
                "fine-tunes (every episode held out) takes weight: 0"
            )
        weights[source.name] = source.weight * (steps if data.balance_weights else 1.0)
    total = sum(weights.values())
    if total <= 0:
        raise ValueError(f"mixture {data.mixture!r}: every source has weight 0")
    targets = {name: w / total for name, w in weights.items()}
    if num_samples is None:
        num_samples_f = min(train_steps[n] / p for n, p in targets.items() if p > 0)
    else:
        num_samples_f = float(num_samples)
    plans = {}
    for source in data.sources:
        steps, p = int(train_steps.get(source.name, 0)), targets[source.name]
        rate = p * num_samples_f / steps if steps else 0.0
        if math.isclose(rate, round(rate), rel_tol=1e-12):
            rate = float(round(rate))  # integer rates (1: every step once) must not lose a row to rounding
        offset = stable_unit("mixture", seed, source.name)
        plans[source.name] = SourcePlan(
            name=source.name,
            weight=source.weight,
            target=p,
            train_steps=steps,
            rate=rate,
            offset=offset,
            rows=_rows(steps, rate, offset),
        )
    return plans
