"""Tango's paired score test of non-inferiority (lap.eval.paired.PairedTrials.noninferiority) on counts whose
statistic can be worked out by hand."""

from __future__ import annotations

import math

import pytest

from lap.eval.paired import PairedTrials


def _pairs(n: int, b: int, c: int) -> PairedTrials:
    return PairedTrials(trials=n, challenger_successes=b, champion_successes=c, challenger_only=b, champion_only=c)


def test_no_discordant_pairs():
    # b = c = 0, delta0 = -d: q = d, variance n (2d - d - d^2) = n d (1 - d), Z = n d / sqrt(n d (1 - d))
    p = _pairs(60, 0, 0)
    assert p.tango_z(-0.1) == pytest.approx(6 / math.sqrt(5.4))
    ni = p.noninferiority(0.10)
    assert ni["z"] == pytest.approx(2.5819889)
    assert ni["p_value"] == pytest.approx(0.0049116, abs=1e-6) and ni["noninferior"]
    # lower bound: sqrt(n d / (1 - d)) = z_0.95 -> d = z^2 / (n + z^2)
    z = 1.6448536
    assert ni["lower_bound"] == pytest.approx(-(z * z) / (60 + z * z), abs=1e-6)


def test_at_zero_difference_the_statistic_is_mcnemars():
    assert _pairs(60, 9, 1).tango_z(0.0) == pytest.approx(8 / math.sqrt(10))
    assert _pairs(40, 2, 5).tango_z(0.0) == pytest.approx(-3 / math.sqrt(7))


def test_a_clear_loss_is_not_noninferior():
    ni = _pairs(10, 0, 2).noninferiority(0.10)
    assert ni["difference"] == pytest.approx(-0.2)
    assert not ni["noninferior"] and ni["p_value"] > 0.5 and ni["lower_bound"] < -0.1
    # the test rejects exactly when the bound is above -margin
    for b, c in [(0, 0), (3, 5), (1, 9), (5, 5)]:
        ni = _pairs(60, b, c).noninferiority(0.10)
        assert ni["noninferior"] == (ni["lower_bound"] > -0.10), (b, c, ni)


def test_bad_arguments():
    with pytest.raises(ValueError, match="margin"):
        _pairs(10, 0, 0).noninferiority(0.0)
    with pytest.raises(ValueError, match="delta0"):
        _pairs(10, 0, 0).tango_z(1.0)


def test_paired_outcomes_count_the_four_cells_in_seed_order():
    from lap.eval.paired import paired_outcomes

    joint = [True, True, False, False, True]
    osc = [True, False, True, False, False]
    p = paired_outcomes(joint, osc)
    assert (p.trials, p.challenger_successes, p.champion_successes) == (5, 3, 2)
    assert (p.challenger_only, p.champion_only) == (2, 1)
    with pytest.raises(ValueError, match="equally long, non-empty"):
        paired_outcomes(joint, osc[:4])
    with pytest.raises(ValueError, match="equally long, non-empty"):
        paired_outcomes([], [])
