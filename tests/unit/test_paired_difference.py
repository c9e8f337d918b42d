"""Newcombe's method-10 interval of a paired difference of proportions (lap/sim/async_run.paired_difference)."""

from __future__ import annotations

import math

import pytest

from lap.sim.async_run import paired_difference

Z = 1.959963984540054


def _wilson_half(p: float, n: int) -> float:
    return Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)


def test_all_concordant_at_one_half_by_hand():
    # a = d = 5, b = c = 0, n = 10: both rates 0.5, Wilson centre 0.5 and half-width h; phi = (25 - 5) / 25 = 0.8
    # (continuity-corrected), so delta = eps = h sqrt(2 - 2 * 0.8) = 0.16659.
    same = [True] * 5 + [False] * 5
    pd = paired_difference(same, same)
    h = _wilson_half(0.5, 10)
    assert h == pytest.approx(0.263407, abs=1e-6)
    assert (pd.both, pd.new_only, pd.ref_only, pd.diff) == (5, 0, 0, 0.0)
    assert pd.lower == pytest.approx(-h * math.sqrt(0.4), abs=1e-9)
    assert pd.upper == pytest.approx(h * math.sqrt(0.4), abs=1e-9)
    assert pd.lower == pytest.approx(-0.16659, abs=1e-5)
    assert pd.non_inferior(0.2) and not pd.non_inferior(0.1)


def test_discordant_pairs_and_uncorrelated_table_by_hand():
    # new succeeds on 0-3, reference on 2-5 of n = 8: a = 2, b = 2, c = 2, d = 2: ad - bc = 0, phi = 0, so the
    # interval is 0 -+ sqrt(2) h with h the Wilson half-width of 4/8 (the centre is 1/2).
    new = [True] * 4 + [False] * 4
    ref = [False] * 2 + [True] * 4 + [False] * 2
    pd = paired_difference(new, ref)
    assert (pd.n, pd.both, pd.new_only, pd.ref_only, pd.diff) == (8, 2, 2, 2, 0.0)
    h = _wilson_half(0.5, 8)
    assert pd.lower == pytest.approx(-math.sqrt(2) * h, abs=1e-9)
    assert pd.upper == pytest.approx(math.sqrt(2) * h, abs=1e-9)


def test_sign_follows_new_minus_reference():
    pd = paired_difference([True] * 8 + [False] * 2, [True] * 5 + [False] * 5)
    assert (pd.new_only, pd.ref_only) == (3, 0) and pd.diff == pytest.approx(0.3)
    assert pd.lower < 0.3 < pd.upper and pd.upper <= 1
    flipped = paired_difference([True] * 5 + [False] * 5, [True] * 8 + [False] * 2)
    assert flipped.diff == pytest.approx(-0.3)
    assert (flipped.lower, flipped.upper) == pytest.approx((-pd.upper, -pd.lower))


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        paired_difference([True], [True, False])
    with pytest.raises(ValueError):
        paired_difference([], [])


def test_newcombes_published_example():
    # Newcombe (1998), Stat Med 17:2635, Table II example (a): 36 both, 12 and 2 discordant, 0 neither, n = 50:
    # 0.2 with method 10's interval 0.0569 to 0.3404.
    new = [True] * 48 + [False] * 2
    ref = [True] * 36 + [False] * 12 + [True] * 2
    pd = paired_difference(new, ref)
    assert pd.diff == pytest.approx(0.2)
    assert (pd.lower, pd.upper) == pytest.approx((0.0569, 0.3404), abs=5e-5)
