"""Success-rate statistics: Wilson score intervals on k/n and Fisher's exact test between two policies.

The paper reports bare k/10 per condition; with ten trials a rate is uncertain by tens of percent, so
every table the toolkit writes carries a Wilson interval, and a comparison of two policies a Fisher test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy import stats as _scipy_stats


@dataclass(frozen=True)
class Rate:
    """k successes out of n trials with its Wilson interval."""

    k: int
    n: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.k / self.n if self.n else float("nan")

    def to_dict(self) -> dict:
        return {"k": self.k, "n": self.n, "rate": self.rate, "wilson_low": self.low, "wilson_high": self.high}


def _check_counts(k: int, n: int) -> None:
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"success count k={k} out of n={n} trials: need 0 <= k <= n")


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k/n; (nan, nan) when n is 0.

    Unlike the normal (Wald) interval it stays inside [0, 1] and is sensible at k = 0 or k = n, which
    is where the paper's 10/10 and 0/10 cells are.
    """
    _check_counts(k, n)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return (float("nan"), float("nan"))
    z = float(_scipy_stats.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the bound is exactly 0 (1) in exact arithmetic: do not report the rounding error.
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return (low, high)


def rate(k: int, n: int, confidence: float = 0.95) -> Rate:
    """A `Rate` (k/n with its Wilson interval)."""
    low, high = wilson_interval(k, n, confidence)
    return Rate(k=int(k), n=int(n), low=low, high=high)


@dataclass(frozen=True)
class FisherResult:
    """Fisher's exact test on a 2 x 2 table [[k_a, n_a - k_a], [k_b, n_b - k_b]]."""

    odds_ratio: float
    p_value: float
    alternative: str

    def to_dict(self) -> dict:
        return {"odds_ratio": self.odds_ratio, "p_value": self.p_value, "alternative": self.alternative}


def fisher_exact(k_a: int, n_a: int, k_b: int, n_b: int, alternative: str = "two-sided") -> FisherResult:
    """Fisher's exact test of policy A (k_a/n_a) against policy B (k_b/n_b).

    alternative: "two-sided", "less" (A's success odds below B's) or "greater".
    """
    _check_counts(k_a, n_a)
    _check_counts(k_b, n_b)
    if alternative not in ("two-sided", "less", "greater"):
        raise ValueError(f"alternative must be two-sided, less or greater, got {alternative!r}")
    table = [[k_a, n_a - k_a], [k_b, n_b - k_b]]
    res = _scipy_stats.fisher_exact(table, alternative=alternative)
    return FisherResult(odds_ratio=float(res.statistic), p_value=float(res.pvalue), alternative=alternative)
