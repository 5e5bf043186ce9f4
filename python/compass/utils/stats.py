"""Summaries of repeated runs, and the inference the experiments' decisions rest on.

Scores of one method form a (pretraining seed, downstream seed) grid: each pretraining seed is
one pretrained encoder, each downstream seed one probe or fine-tuning run from it (its data
subset, head initialisation and batch order, the same for every method). Two methods are
compared on the paired difference of their grids, cell by cell, and the uncertainty of its mean
comes from a hierarchical bootstrap: pretraining seeds resampled first, then downstream seeds
within each, so that both sources of variance are in the interval.

With few pretraining seeds the bootstrap alone is liberal: resampling three pretrained encoders
sees too little of their spread, and on grids shaped like the experiments' (3 x 10) it claimed a
difference that was not there 17 % of the time with a modest pretraining-seed variance and 29 %
with a large one (tests/test_stats.py measures the rule's rate). So the interval the rule
reads is the union of the bootstrap's and Student's t interval over the pretraining seeds' mean
differences (P - 1 degrees of freedom), which holds its level when pretraining variance
dominates; with many pretraining seeds the two agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats

__all__ = ["DECISION_RULE", "UNIT_RULE", "Interval", "UnitTest", "decide", "hierarchical_bootstrap", "holm",
           "mean_std", "minimum_detectable_effect", "paired_difference", "seed_t_interval", "unit_test",
           "unpaired_difference"]

# Stated before any result is seen, and printed in every results header that applies it.
DECISION_RULE = (
    "Lower is better for every score. A is better than B when the 95 % interval of the mean paired "
    "difference A - B lies entirely below 0, worse when it lies entirely above 0; otherwise no "
    "difference is claimed. The interval is the union of a hierarchical bootstrap's (pretraining "
    "seeds resampled, then downstream seeds within each; 10,000 resamples) and Student's t interval "
    "over the pretraining seeds' mean differences. A finding is stated only where it holds on both "
    "world seeds; each is reported.")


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


@dataclass(frozen=True)
class Interval:
    """A mean and its bootstrap interval."""

    mean: float
    lo: float
    hi: float
    level: float = 0.95

    def __str__(self) -> str:
        return f"{self.mean:+.4f} [{self.lo:+.4f}, {self.hi:+.4f}]"


def _grid(values: np.ndarray) -> np.ndarray:
    grid = np.asarray(values, np.float64)
    if grid.ndim == 1:
        grid = grid[None, :]
    if grid.ndim != 2 or grid.size == 0:
        raise ValueError(f"scores must be a (pretraining seeds, downstream seeds) grid, got shape {grid.shape}")
    if not np.isfinite(grid).all():
        raise ValueError("scores hold NaN or inf: every cell must be a finite score")
    return grid


def _resampled_means(grid: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """Means of `resamples` hierarchical resamples of `grid` (rows, then columns within each row)."""
    rows, cols = grid.shape
    pick_rows = rng.integers(rows, size=(resamples, rows))
    pick_cols = rng.integers(cols, size=(resamples, rows, cols))
    return np.asarray(grid[pick_rows[:, :, None], pick_cols].mean(axis=(1, 2)))


def hierarchical_bootstrap(values: np.ndarray, resamples: int = 10_000, level: float = 0.95, seed: int = 0) -> Interval:
    """The mean of a (pretraining seed, downstream seed) grid and its percentile interval from a
    hierarchical bootstrap; a 1-D array is one pretraining seed."""
    grid = _grid(values)
    boot = _resampled_means(grid, resamples, np.random.default_rng(seed))
    lo, hi = np.quantile(boot, [(1 - level) / 2, 1 - (1 - level) / 2])
    return Interval(float(grid.mean()), float(lo), float(hi), level)


def seed_t_interval(values: np.ndarray, level: float = 0.95) -> Interval:
    """Student's t interval of the mean over the rows' (pretraining seeds') means; with one row,
    the interval of its downstream seeds."""
    grid = _grid(values)
    means = grid.mean(axis=1) if grid.shape[0] > 1 else grid[0]
    n = len(means)
    if n < 2:
        return Interval(float(means[0]), -math.inf, math.inf, level)
    half = float(scipy_stats.t.ppf(1 - (1 - level) / 2, n - 1)) * float(means.std(ddof=1)) / math.sqrt(n)
    return Interval(float(grid.mean()), float(grid.mean()) - half, float(grid.mean()) + half, level)


def _union(a: Interval, b: Interval) -> Interval:
    return Interval(a.mean, min(a.lo, b.lo), max(a.hi, b.hi), a.level)


def paired_difference(a: np.ndarray, b: np.ndarray, resamples: int = 10_000, level: float = 0.95,
                      seed: int = 0) -> Interval:
    """The mean of A - B over cells paired by (pretraining seed, downstream seed), with the
    interval the decision rule reads: the union of the hierarchical bootstrap's and the t
    interval over pretraining seeds (see the module's docstring)."""
    ga, gb = _grid(a), _grid(b)
    if ga.shape != gb.shape:
        raise ValueError(f"paired grids differ in shape: {ga.shape} and {gb.shape}")
    return _union(hierarchical_bootstrap(ga - gb, resamples, level, seed), seed_t_interval(ga - gb, level))


def unpaired_difference(a: np.ndarray, b: np.ndarray, resamples: int = 10_000, level: float = 0.95,
                        seed: int = 0) -> Interval:
    """The difference of the means of A and B resampled independently (what a comparison that
    ignores the pairing would report; wider when pairs share variance), widened as
    :func:`paired_difference` is, by Welch's t interval over the pretraining seeds' means."""
    ga, gb = _grid(a), _grid(b)
    rng = np.random.default_rng(seed)
    boot = _resampled_means(ga, resamples, rng) - _resampled_means(gb, resamples, rng)
    lo, hi = np.quantile(boot, [(1 - level) / 2, 1 - (1 - level) / 2])
    out = Interval(float(ga.mean() - gb.mean()), float(lo), float(hi), level)
    ma, mb = ga.mean(axis=1), gb.mean(axis=1)
    if len(ma) > 1 and len(mb) > 1:
        va, vb = ma.var(ddof=1) / len(ma), mb.var(ddof=1) / len(mb)
        df = (va + vb) ** 2 / max(va**2 / (len(ma) - 1) + vb**2 / (len(mb) - 1), 1e-300)
        half = float(scipy_stats.t.ppf(1 - (1 - level) / 2, df)) * math.sqrt(va + vb)
        out = _union(out, Interval(out.mean, out.mean - half, out.mean + half, level))
    return out


def decide(difference: Interval) -> str:
    """The decision rule (:data:`DECISION_RULE`) on the interval of A - B: ``better``,
    ``worse`` or ``no difference``."""
    if difference.hi < 0:
        return "better"
    if difference.lo > 0:
        return "worse"
    return "no difference"
