"""Summaries of repeated runs, and the inference the evidence experiments' decisions rest on.

The unit of those experiments is a world seed: each method is pretrained once per world seed, and
every comparison is paired within it. A comparison is then a one-sample problem over units, the
units' paired differences: its mean, Student's t interval, the t test's p-value, and the minimum
detectable effect at 80 % power from the measured spread. Downstream seeds (data subsets, head
initialisations) are averaged within a unit first, so they narrow a unit's noise without being
counted as independent replicates. Several secondary comparisons are decided together under
Holm's step-down correction, which holds the family-wise error rate at the stated level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats

__all__ = ["UNIT_RULE", "UnitTest", "holm", "mean_std", "minimum_detectable_effect", "unit_test"]

# The evidence experiments' rule (world seeds as the unit), stated before any result is seen.
UNIT_RULE = (
    "Lower is better for every score. The unit is a world seed: each method is pretrained once per world "
    "seed, and a unit's score is its mean over the downstream seeds. A difference A - B is the mean over "
    "units of the units' paired differences, with Student's t interval over units (95 %) and the two-sided "
    "one-sample t test's p-value. The primary endpoint is decided alone at the 5 % level: A is better "
    "when the interval lies entirely below 0, worse when entirely above; otherwise the result is stated as "
    "a bound, |A - B| < the interval's largest absolute end. The secondaries are decided the same way on "
    "Holm-adjusted p-values (family-wise 5 %). A split whose positive control fails its gate is "
    "uninformative: nothing on it is decided.")


@dataclass(frozen=True)
class UnitTest:
    """A paired difference over experimental units: its mean, t interval, p-value, the spread of
    the units' differences and the minimum detectable effect at 80 % power."""

    mean: float
    lo: float
    hi: float
    p: float
    sd: float
    n: int
    mde: float

    def bound(self) -> float:
        """What a null result excludes: |difference| < this."""
        return max(abs(self.lo), abs(self.hi))


def minimum_detectable_effect(sd: float, n: int, level: float = 0.95, power: float = 0.8) -> float:
    """The smallest true mean difference that a two-sided one-sample t test over `n` units of
    standard deviation `sd` detects with probability `power` (the usual normal-shift
    approximation with t quantiles)."""
    if n < 2:
        return math.inf
    df = n - 1
    return float((scipy_stats.t.ppf(1 - (1 - level) / 2, df) + scipy_stats.t.ppf(power, df)) * sd / math.sqrt(n))


def unit_test(differences: np.ndarray, level: float = 0.95) -> UnitTest:
    """The t interval, p-value and minimum detectable effect of the mean of per-unit paired
    differences.

    Raises:
        ValueError: A difference is not finite.
    """
    d = np.asarray(differences, np.float64).ravel()
    if d.size == 0 or not np.isfinite(d).all():
        raise ValueError("unit differences must be finite, and at least one")
    n, mean = len(d), float(d.mean())
    if n < 2:
        return UnitTest(mean, -math.inf, math.inf, 1.0, math.nan, n, math.inf)
    sd = float(d.std(ddof=1))
    se = sd / math.sqrt(n)
    half = float(scipy_stats.t.ppf(1 - (1 - level) / 2, n - 1)) * se
    p = 1.0 if se == 0 and mean == 0 else 0.0 if se == 0 else float(2 * scipy_stats.t.sf(abs(mean) / se, n - 1))
    return UnitTest(mean, mean - half, mean + half, p, sd, n, minimum_detectable_effect(sd, n, level))


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given (family-wise error control)."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value) of repeated runs' scores."""
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1))
