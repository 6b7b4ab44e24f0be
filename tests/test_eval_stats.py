"""Wilson intervals and Fisher's exact test against published and hand-computed values."""

import math

import pytest

from tasa_data.evaluation.stats import fisher_exact, rate, wilson_interval


def test_wilson_seven_of_ten_matches_published_interval():
    low, high = wilson_interval(7, 10)
    assert low == pytest.approx(0.3968, abs=1e-4)
    assert high == pytest.approx(0.8922, abs=1e-4)


def test_wilson_boundaries_stay_inside_unit_interval():
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    low, high = wilson_interval(10, 10)
    assert high == 1.0 and low == pytest.approx(0.7225, abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_wilson_rejects_impossible_counts():
    with pytest.raises(ValueError, match="k=11 out of n=10"):
        wilson_interval(11, 10)


def _fisher_two_sided(a: int, b: int, c: int, d: int) -> float:
    """Hand-rolled two-sided Fisher p: sum of hypergeometric tables no more likely than the observed one."""
    row1, col1, n = a + b, a + c, a + b + c + d

    def p(x: int) -> float:
        return math.comb(col1, x) * math.comb(n - col1, row1 - x) / math.comb(n, row1)

    observed = p(a)
    lo, hi = max(0, row1 + col1 - n), min(row1, col1)
    return sum(p(x) for x in range(lo, hi + 1) if p(x) <= observed * (1 + 1e-7))


def test_fisher_on_paper_clip_totals():
    res = fisher_exact(42, 60, 57, 60)
    assert res.p_value == pytest.approx(_fisher_two_sided(42, 18, 57, 3), rel=1e-9)
    assert res.p_value == pytest.approx(5.07e-4, rel=1e-2)
    assert res.odds_ratio == pytest.approx((42 * 3) / (18 * 57))


def test_fisher_one_sided_and_rate_dict():
    less = fisher_exact(66, 250, 146, 250, alternative="less")
    assert less.p_value < 1e-12
    r = rate(7, 10).to_dict()
    assert r["k"] == 7 and r["n"] == 10 and r["rate"] == pytest.approx(0.7)
