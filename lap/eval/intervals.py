"""Finite-sample valid confidence intervals for a binomial success rate (k successes in n trials).

Two constructions, both exact binomial constructions (inversions of tests on the binomial law
itself, no normal approximation), so their coverage holds for every n and every p:

- Clopper-Pearson: the equal-tailed interval [Beta(a/2; k, n-k+1), Beta(1-a/2; k+1, n-k)], a = 1 -
  confidence. Conservative: coverage >= the confidence level, strictly above it for most p.
- The method the LAP paper cites (Vincent et al. 2024, "How Generalizable Is My Behavior Cloning
  Policy?"): tests on the randomized statistic T = K + U, U ~ Uniform(0, 1) drawn once per
  experiment. T has a continuous distribution function, so inverting its tests gives coverage
  exactly equal to the confidence level, and the optimal (uniformly most accurate) bounds:
  one-sided UMA bounds (`uma_bound`) and the two-sided uniformly most accurate unbiased interval
  (`umau_interval`, Eudey 1949; Lehmann & Romano sec. 4.2 and 5.5). With U fixed at its
  conservative end (0 for a lower bound, 1 for an upper bound) the UMA bounds are exactly the
  one-sided Clopper-Pearson bounds. docs/evaluation.md derives both.

Notation: K ~ Bin(n, p); F_p(t) = P(K + U <= t) = P(K < j) + (t - j) P(K = j) with j = floor(t),
piecewise linear on [0, n + 1]; G_p the same for Bin(n - 1, p). Every solver is a vectorized
bisection over p (monotone residuals, 60 halvings: |error| < 1e-15). Legend: M values solved at once,
J = n + 1 outcomes.

Offline metrics are means over correlated rows, not binomial counts: their intervals (end of this file) are a
percentile bootstrap that resamples episodes (`paired_episode_bootstrap`), approximate rather than exact.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from scipy import special, stats

DEFAULT_CONFIDENCE = 0.95
_HALVINGS = 60


def _check(k: np.ndarray, n: int, confidence: float) -> None:
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"trials n must be a positive integer, got {n!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    k = np.asarray(k)
    if np.any(k < 0) or np.any(k > n) or np.any(k != np.floor(k)):
        raise ValueError(f"successes k must be integers in [0, {n}], got {k.tolist()}")


def _check_u(u: np.ndarray) -> None:
    if np.any(~np.isfinite(u)) or np.any(u < 0.0) or np.any(u > 1.0):
        raise ValueError(f"randomization u must lie in [0, 1], got {np.asarray(u).tolist()}")


# --------------------------------------------------------------------------------------------------
# Clopper-Pearson
# --------------------------------------------------------------------------------------------------


def clopper_pearson(k: int, n: int, confidence: float = DEFAULT_CONFIDENCE) -> tuple[float, float]:
    """Equal-tailed exact interval: each tail has probability (1 - confidence) / 2 at most."""
    _check(np.asarray(k), n, confidence)
    tail = (1.0 - confidence) / 2.0
    low = 0.0 if k == 0 else float(stats.beta.ppf(tail, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1.0 - tail, k + 1, n - k))
    return low, high


def clopper_pearson_bound(
    k: int, n: int, side: Literal["lower", "upper"], confidence: float = DEFAULT_CONFIDENCE
) -> float:
    """One-sided exact bound: P(K >= k) = 1 - confidence at the lower, P(K <= k) = 1 - confidence at the upper."""
    _check(np.asarray(k), n, confidence)
    alpha = 1.0 - confidence
    if side == "lower":
        return 0.0 if k == 0 else float(stats.beta.ppf(alpha, k, n - k + 1))
    if side == "upper":
        return 1.0 if k == n else float(stats.beta.ppf(1.0 - alpha, k + 1, n - k))
    raise ValueError(f"side must be 'lower' or 'upper', got {side!r}")


# --------------------------------------------------------------------------------------------------
# The randomized statistic T = K + U
# --------------------------------------------------------------------------------------------------


def _pmf(n: int, p_M: np.ndarray) -> np.ndarray:
    """[M, n + 1] binomial probabilities for p in (0, 1), in log space (no overflow at n in the thousands)."""
    k_J = np.arange(n + 1)
    log_choose_J = special.gammaln(n + 1) - special.gammaln(k_J + 1) - special.gammaln(n - k_J + 1)
    p_M = np.clip(p_M, np.finfo(np.float64).tiny, np.nextafter(1.0, 0.0))  # bisection midpoints can round to 1
    log_p, log_q = np.log(p_M)[:, None], np.log1p(-p_M)[:, None]
    return np.exp(log_choose_J + k_J * log_p + (n - k_J) * log_q)


class _Law:
    """F_p and its inverse for T = K + U with K ~ Bin(n, p_M), one p per row."""

    def __init__(self, n: int, pmf_MJ: np.ndarray) -> None:
        self.n = n
        self.pmf_MJ = pmf_MJ
        self.below_MJ = np.cumsum(pmf_MJ, axis=1) - pmf_MJ  # P(K < j)

    @classmethod
    def binomial(cls, n: int, p_M: np.ndarray) -> _Law:
        return cls(n, _pmf(n, p_M))

    def shifted(self, p_M: np.ndarray) -> _Law:
        """The law of Bin(n - 1, p) + U, from bin(j; n - 1, p) = bin(j + 1; n, p) (j + 1) / (n p)."""
        j_J = np.arange(self.n)
        return _Law(self.n - 1, self.pmf_MJ[:, 1:] * (j_J + 1) / (self.n * p_M[:, None]))

    def cdf(self, t_M: np.ndarray) -> np.ndarray:
        t_M = np.clip(t_M, 0.0, self.n + 1.0)
        j_M = np.minimum(np.floor(t_M).astype(np.int64), self.n)[:, None]
        below = np.take_along_axis(self.below_MJ, j_M, 1)[:, 0]
        mass = np.take_along_axis(self.pmf_MJ, j_M, 1)[:, 0]
        return np.clip(below + (t_M - j_M[:, 0]) * mass, 0.0, 1.0)

    def quantile(self, y_M: np.ndarray) -> np.ndarray:
        """The smallest t with F(t) = y (F is continuous and piecewise linear)."""
        upto_MJ = self.below_MJ + self.pmf_MJ  # P(K <= j)
        j_M = np.minimum((upto_MJ < y_M[:, None]).sum(axis=1), self.n)[:, None]
        below = np.take_along_axis(self.below_MJ, j_M, 1)[:, 0]
        mass = np.take_along_axis(self.pmf_MJ, j_M, 1)[:, 0]
        frac = np.divide(y_M - below, mass, out=np.zeros_like(y_M), where=mass > 0)
        return j_M[:, 0] + np.clip(frac, 0.0, 1.0)


def _bisect(residual: Callable[[np.ndarray], np.ndarray], num: int) -> np.ndarray:
    """The p in [0, 1] where residual(p_M) turns from >= 0 (left of the root) to < 0, for num problems at once."""
    lo, hi = np.zeros(num), np.ones(num)
    for _ in range(_HALVINGS):
        mid = (lo + hi) / 2.0
        left = residual(mid) >= 0.0
        lo, hi = np.where(left, mid, lo), np.where(left, hi, mid)
    # A root at an end of [0, 1] leaves the other end 2^-60 away: report the end itself.
    return np.where(lo == 0.0, 0.0, np.where(hi == 1.0, 1.0, (lo + hi) / 2.0))


def _statistic(k: np.ndarray, u: np.ndarray) -> np.ndarray:
    k_M, u_M = np.broadcast_arrays(np.asarray(k, dtype=np.float64), np.asarray(u, dtype=np.float64))
    return (k_M + u_M).ravel()


def uma_bound(
    k: int | np.ndarray,
    n: int,
    u: float | np.ndarray,
    side: Literal["lower", "upper"],
    confidence: float = DEFAULT_CONFIDENCE,
) -> float | np.ndarray:
    """One-sided uniformly most accurate bound from t = k + u; coverage exactly `confidence`.

    lower: P_p(T >= t) = 1 - confidence; upper: P_p(T <= t) = 1 - confidence. u = 0 (lower) or
    u = 1 (upper) gives the one-sided Clopper-Pearson bound.
    """
    _check(np.asarray(k), n, confidence)
    _check_u(np.asarray(u))
    t_M, alpha = _statistic(k, u), 1.0 - confidence
    if side == "lower":
        out = _bisect(lambda p: alpha - (1.0 - _Law.binomial(n, p).cdf(t_M)), t_M.size)
    elif side == "upper":
        out = _bisect(lambda p: _Law.binomial(n, p).cdf(t_M) - alpha, t_M.size)
    else:
        raise ValueError(f"side must be 'lower' or 'upper', got {side!r}")
    return float(out[0]) if np.ndim(k) == 0 and np.ndim(u) == 0 else out.reshape(np.broadcast(k, u).shape)


# --------------------------------------------------------------------------------------------------
# UMAU: the two-sided interval
# --------------------------------------------------------------------------------------------------
#
# The unbiased test of p = p0 accepts T in [t1, t2] with (Lehmann & Romano, Theorem 4.4.1)
#     F_p0(t2) - F_p0(t1) = 1 - a                      (size)
#     E_p0[K; t1 <= T <= t2] = (1 - a) n p0            (unbiasedness: the power is flat at p0)
# Since k bin(k; n, p) = n p bin(k - 1; n - 1, p), the second condition reads
#     G_p0(t2 - 1) - G_p0(t1 - 1) = 1 - a.
# t1(p0) and t2(p0) increase with p0, so the interval for an observed t is [p_lo, p_hi] with
# t2(p_lo) = t and t1(p_hi) = t. For p_lo we fix t2 = t, take t1 from the size condition and bisect
# on the unbiasedness residual: it is >= 0 below p_lo (the window lies right of the unbiased one, where
# G gains mass faster than F, since bin(k-1; n-1, p) / bin(k; n, p) = k / (n p) grows with k) and
# <= 0 above. p_hi is the mirror image with t1 = t.


def _umau_lower(t_M: np.ndarray, n: int, alpha: float) -> np.ndarray:
    def residual(p_M: np.ndarray) -> np.ndarray:
        f = _Law.binomial(n, p_M)
        g = f.shifted(p_M)
        start = f.cdf(t_M) - (1.0 - alpha)
        t1_M = f.quantile(np.maximum(start, 0.0))
        r = g.cdf(t_M - 1.0) - g.cdf(t1_M - 1.0) - (1.0 - alpha)
        return np.where(start >= 0.0, r, -1.0)  # no window of mass 1 - a ends at t: p is past p_lo

    return _bisect(residual, t_M.size)


def _umau_upper(t_M: np.ndarray, n: int, alpha: float) -> np.ndarray:
    def residual(p_M: np.ndarray) -> np.ndarray:
        f = _Law.binomial(n, p_M)
        g = f.shifted(p_M)
        end = f.cdf(t_M) + (1.0 - alpha)
        t2_M = f.quantile(np.minimum(end, 1.0))
        r = g.cdf(t2_M - 1.0) - g.cdf(t_M - 1.0) - (1.0 - alpha)
        return np.where(end <= 1.0, r, 1.0)  # no window of mass 1 - a starts at t: p is below p_hi

    return _bisect(residual, t_M.size)


def umau_interval(
    k: int | np.ndarray, n: int, u: float | np.ndarray, confidence: float = DEFAULT_CONFIDENCE
) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
    """Two-sided uniformly most accurate unbiased interval from t = k + u; coverage exactly `confidence`."""
    _check(np.asarray(k), n, confidence)
    _check_u(np.asarray(u))
    t_M, alpha = _statistic(k, u), 1.0 - confidence
    low, high = _umau_lower(t_M, n, alpha), _umau_upper(t_M, n, alpha)
    if np.ndim(k) == 0 and np.ndim(u) == 0:
        return float(low[0]), float(high[0])
    shape = np.broadcast(k, u).shape
    return low.reshape(shape), high.reshape(shape)


# --------------------------------------------------------------------------------------------------
# What the report shows for one (method, embodiment, task)
# --------------------------------------------------------------------------------------------------


def randomization(seed: int, *parts: str) -> float:
    """The experiment's one draw of U in [0, 1): a hash of the evaluation seed and the experiment's name.

    Drawn before the trials run and never redrawn: choosing among several draws would void the coverage.
    """
    digest = hashlib.sha256("\x1f".join([str(int(seed)), *parts]).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


@dataclasses.dataclass(frozen=True, kw_only=True)
class SuccessEstimate:
    """A success rate with both 95% intervals."""

    successes: int
    trials: int
    confidence: float
    cp_low: float  # Clopper-Pearson
    cp_high: float
    umau_low: float  # Vincent et al. 2024 (randomized, exact coverage)
    umau_high: float
    u: float  # the randomization draw the UMAU interval used

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    def to_dict(self) -> dict[str, float | int]:
        return {"rate": self.rate, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, float | int]) -> SuccessEstimate:
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls)})


def estimate_success(
    successes: int, trials: int, *, u: float, confidence: float = DEFAULT_CONFIDENCE
) -> SuccessEstimate:
    """k / n with the Clopper-Pearson and the UMAU interval (u: this experiment's `randomization`)."""
    cp_low, cp_high = clopper_pearson(successes, trials, confidence)
    umau_low, umau_high = umau_interval(successes, trials, u, confidence)
    return SuccessEstimate(
        successes=int(successes),
        trials=int(trials),
        confidence=confidence,
        cp_low=cp_low,
        cp_high=cp_high,
        umau_low=umau_low,
        umau_high=umau_high,
        u=float(u),
    )


# --------------------------------------------------------------------------------------------------
# Offline metrics: the bootstrap over episodes
# --------------------------------------------------------------------------------------------------
#
# The rows of one episode are consecutive windows of one demonstration: strongly correlated, so a bootstrap
# over rows would treat ~100 rows of 2 episodes as 100 independent draws. The unit resampled is the episode
# (a cluster bootstrap): draw E episodes with replacement from the E observed, take every row of each draw,
# and recompute the pooled mean over rows (sum of the drawn rows' values / their count, the point estimate's
# own formula). The interval is the percentile interval of those resampled means. Legend: N rows, E episodes,
# R resamples.


@dataclasses.dataclass(frozen=True, kw_only=True)
class BootstrapInterval:
    """A mean over rows with its percentile interval from resampling episodes."""

    estimate: float
    low: float
    high: float
    confidence: float
    episodes: int
    rows: int
    resamples: int

    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


def _episode_index(episodes_N: Sequence[str]) -> tuple[np.ndarray, int]:
    names, index_N = np.unique(np.asarray(episodes_N, dtype=str), return_inverse=True)
    return index_N, len(names)


def episode_resamples(num_episodes: int, resamples: int, seed: int) -> np.ndarray:
    """int [R, E]: how often each episode is drawn in each resample (E draws with replacement out of E)."""
    if resamples < 1:
        raise ValueError(f"bootstrap resamples must be >= 1, got {resamples}")
    draws_RE = np.random.default_rng(seed).integers(0, num_episodes, size=(resamples, num_episodes))
    flat = (draws_RE + num_episodes * np.arange(resamples)[:, None]).ravel()  # resample r's bins start at r E
    return np.bincount(flat, minlength=resamples * num_episodes).reshape(resamples, num_episodes)


def paired_episode_bootstrap(
    a_N: np.ndarray,
    b_N: np.ndarray | None,
    episodes_N: Sequence[str],
    *,
    resamples: int,
    seed: int,
    confidence: float = DEFAULT_CONFIDENCE,
) -> BootstrapInterval | None:
    """mean(a) - mean(b) over the rows where both are finite (b None: mean(a) alone), with its percentile interval
    from resampling episodes; both means are taken over the same drawn rows, so the interval is paired. None when
    fewer than 2 episodes have such rows (one episode gives no spread between episodes)."""
    a_N = np.asarray(a_N, dtype=np.float64)
    b_N = np.zeros_like(a_N) if b_N is None else np.asarray(b_N, dtype=np.float64)
    if not (a_N.shape == b_N.shape == (len(episodes_N),)):
        raise ValueError(f"bootstrap: values {a_N.shape}, {b_N.shape} and episodes [{len(episodes_N)}] must be [N]")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    keep = np.isfinite(a_N) & np.isfinite(b_N)
    index_N, num = _episode_index(np.asarray(episodes_N, dtype=str)[keep])
    if num < 2:
        return None
    diff_N = a_N[keep] - b_N[keep]
    sums_E = np.bincount(index_N, weights=diff_N, minlength=num)
    counts_E = np.bincount(index_N, minlength=num).astype(np.float64)
    weights_RE = episode_resamples(num, resamples, seed)
    means_R = (weights_RE @ sums_E) / (weights_RE @ counts_E)  # every episode here has >= 1 row: no 0 / 0
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(means_R, [tail, 1.0 - tail])
    return BootstrapInterval(estimate=float(diff_N.mean()), low=float(low), high=float(high), confidence=confidence,
                             episodes=num, rows=int(keep.sum()), resamples=resamples)  # fmt: skip


def episode_bootstrap(
    values_N: np.ndarray,
    episodes_N: Sequence[str],
    *,
    resamples: int,
    seed: int,
    confidence: float = DEFAULT_CONFIDENCE,
) -> BootstrapInterval | None:
    """The mean of the finite values over rows, with its percentile interval from resampling episodes."""
    return paired_episode_bootstrap(values_N, None, episodes_N, resamples=resamples, seed=seed, confidence=confidence)
