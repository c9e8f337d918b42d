"""Holm's step-down correction (lap.eval.paired.holm) on hand-checked numbers, on generated outcomes with known
answers, and against statsmodels' multipletests when it is installed (it is not a dependency)."""

from __future__ import annotations

import numpy as np
import pytest

from lap.eval.paired import holm


def test_holm_matches_the_hand_computation():
    # sorted: 0.005 x4 = 0.02; 0.01 x3 = 0.03; 0.03 x2 = 0.06; 0.04 x1 = 0.04 -> raised to the running max 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=1e-15)
    # the case: 0.021 and 0.023 in a family of 15 pairs do not survive (0.315 and 0.322)
    family = [0.021, 0.023] + [0.5] * 13
    assert holm(family)[:2] == pytest.approx([0.315, 0.322])
    assert holm([0.3, 0.9]) == pytest.approx([0.6, 0.9]) and holm([0.6, 0.9]) == [1.0, 1.0]  # 1.2 capped at 1
    assert holm([0.2]) == [0.2] and holm([]) == []


def test_holm_rejects_what_the_sequential_procedure_rejects_and_never_less_than_raw():
    rng = np.random.default_rng(3)
    for _ in range(200):
        p = rng.uniform(0, 0.1, size=int(rng.integers(1, 12)))
        adjusted = np.array(holm(p))
        order, m = np.argsort(p), len(p)
        rejected = np.zeros(m, bool)
        for i, j in enumerate(order):  # Holm 1979: compare p_(i) with alpha / (m - i) and stop at the first failure
            if p[j] >= 0.05 / (m - i):
                break
            rejected[j] = True
        assert np.array_equal(adjusted < 0.05, rejected)
        assert np.all(adjusted >= p - 1e-15) and np.all(adjusted <= 1.0)


def test_holm_controls_the_family_wise_error_under_the_null():
    """15 true null hypotheses (uniform p-values): raw tests at 0.05 make >= 1 false rejection in ~54% of families;
    Holm in at most 5%."""
    p = np.random.default_rng(7).uniform(size=(4000, 15))
    raw = (p < 0.05).any(axis=1).mean()
    corrected = np.mean([min(holm(row)) < 0.05 for row in p])
    assert raw > 0.45 and corrected <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / 4000)


def test_holm_refuses_what_is_not_a_p_value():
    with pytest.raises(ValueError, match=r"holm: expected a list of p-values in \[0, 1\], got \[0.1, 1.5\]"):
        holm([0.1, 1.5])


def test_holm_matches_statsmodels():
    multitest = pytest.importorskip("statsmodels.stats.multitest")
    rng = np.random.default_rng(11)
    for size in (1, 2, 5, 15):
        p = rng.uniform(0, 0.2, size=size)
        _, expected, _, _ = multitest.multipletests(p, alpha=0.05, method="holm")
        np.testing.assert_allclose(holm(p), expected, rtol=0, atol=1e-12)
