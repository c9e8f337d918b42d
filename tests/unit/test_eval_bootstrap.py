"""The bootstrap over episodes (lap.eval.intervals.paired_episode_bootstrap) on generated rows with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from lap.eval.intervals import episode_bootstrap, episode_resamples, paired_episode_bootstrap


def test_two_episodes_give_the_hand_computed_interval():
    """Episodes of values 0 and 1 (10 rows each): a resample draws {0,0}, {0,1} or {1,1} (1/4, 1/2, 1/4), so the
    95% percentile interval is [0, 1] with the mean 0.5 in the middle; a bootstrap over the 20 rows would give
    about [0.3, 0.7]."""
    values, episodes = np.repeat([0.0, 1.0], 10), np.repeat(["a", "b"], 10)
    iv = episode_bootstrap(values, episodes, resamples=4000, seed=0)
    assert (iv.estimate, iv.low, iv.high, iv.episodes, iv.rows, iv.confidence) == (0.5, 0.0, 1.0, 2, 20, 0.95)
    means = episode_resamples(2, 4000, 0) @ np.array([0.0, 10.0]) / 20.0
    assert np.mean(means == 0.5) == pytest.approx(0.5, abs=0.03)
    assert not iv.excludes_zero()


def test_rows_weigh_by_their_count_and_nan_rows_are_left_out():
    """The estimate is the pooled mean over rows (an episode with more rows weighs more), as the point estimate."""
    values = np.array([1.0, 1.0, 1.0, 0.0, np.nan, 4.0])
    episodes = ["a", "a", "a", "b", "b", "c"]
    iv = episode_bootstrap(values, episodes, resamples=500, seed=1)
    assert iv.estimate == pytest.approx(7 / 5) and iv.rows == 5 and iv.episodes == 3
    assert 0.0 <= iv.low <= iv.estimate <= iv.high <= 4.0
    assert episode_bootstrap([1.0, 2.0, np.nan], ["a", "a", "b"], resamples=100, seed=0) is None  # one episode


def test_paired_differences_cancel_what_the_episodes_share():
    """A method that is the yardstick plus 0.1 on every row differs by exactly 0.1 in every resample, however much
    the episodes vary; unpaired, each mean's interval is wide."""
    rng = np.random.default_rng(2)
    episodes = np.repeat([f"e{i}" for i in range(8)], 12)
    yardstick = np.repeat(rng.normal(0, 1, 8), 12) + rng.normal(0, 0.01, 96)
    iv = paired_episode_bootstrap(yardstick + 0.1, yardstick, episodes, resamples=1000, seed=0)
    assert iv.estimate == pytest.approx(0.1) and iv.low == pytest.approx(0.1) and iv.high == pytest.approx(0.1)
    assert iv.excludes_zero()
    alone = episode_bootstrap(yardstick + 0.1, episodes, resamples=1000, seed=0)
    assert alone.high - alone.low > 0.5


def test_coverage_over_episodes_holds_where_a_bootstrap_over_rows_fails():
    """Rows within an episode share its effect (sd 1, row noise sd 0.2), true mean 0: the interval over episodes
    covers 0 in about 95% of 300 generated data sets (30 episodes x 10 rows); resampling rows covers far less."""
    rng = np.random.default_rng(5)
    episodes = np.repeat(np.arange(30).astype(str), 10)
    cover_episodes = cover_rows = 0
    for _ in range(300):
        values = np.repeat(rng.normal(0, 1, 30), 10) + rng.normal(0, 0.2, 300)
        iv = episode_bootstrap(values, episodes, resamples=400, seed=int(rng.integers(2**31)))
        cover_episodes += iv.low <= 0.0 <= iv.high
        rows = episode_bootstrap(values, np.arange(300).astype(str), resamples=400, seed=0)
        cover_rows += rows.low <= 0.0 <= rows.high
    assert 0.88 <= cover_episodes / 300 <= 0.99
    assert cover_rows / 300 < 0.6


def test_the_same_seed_draws_the_same_resamples_and_bad_input_is_refused():
    a = episode_bootstrap(np.arange(12.0), np.repeat(list("abcd"), 3), resamples=300, seed=9)
    b = episode_bootstrap(np.arange(12.0), np.repeat(list("abcd"), 3), resamples=300, seed=9)
    assert a == b and episode_resamples(4, 300, 9).sum(axis=1).tolist() == [4] * 300
    with pytest.raises(ValueError, match=r"values \(3,\), \(3,\) and episodes \[2\] must be \[N\]"):
        episode_bootstrap(np.zeros(3), ["a", "b"], resamples=10, seed=0)
    with pytest.raises(ValueError, match="confidence must lie in"):
        episode_bootstrap(np.zeros(3), ["a", "b", "c"], resamples=10, seed=0, confidence=1.5)
