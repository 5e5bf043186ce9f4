"""The unit-level rule on synthetic per-unit differences: a planted difference is found in either
direction, a null one is claimed at about the stated rate (alone, and under Holm's correction for
a family), and the interval is refused when a difference is not finite."""

from __future__ import annotations

import numpy as np
import pytest

from compass.utils.stats import UNIT_RULE, holm, mean_std, unit_test


def test_a_planted_difference_is_found_in_either_direction() -> None:
    d = np.random.default_rng(1).normal(-0.03, 0.02, 12)
    better, worse = unit_test(d), unit_test(-d)
    assert better.hi < 0 and better.p < 0.05 and worse.lo > 0 and worse.p == pytest.approx(better.p)
    assert better.bound() == pytest.approx(max(abs(better.lo), abs(better.hi)))


def test_a_null_difference_is_claimed_at_about_the_stated_rate() -> None:
    rng = np.random.default_rng(0)
    claims = np.mean([unit_test(rng.normal(0, 0.02, 12)).p < 0.05 for _ in range(4000)])
    assert 0.04 <= claims <= 0.06


def test_holm_holds_the_family_wise_rate_on_a_null_family() -> None:
    rng = np.random.default_rng(0)
    any_claim = np.mean([min(holm([unit_test(rng.normal(0, 0.02, 12)).p for _ in range(6)])) < 0.05
                         for _ in range(1500)])
    assert any_claim <= 0.06  # without the correction, about 1 - 0.95 ** 6 = 26 %


def test_the_interval_and_p_agree() -> None:
    d = np.random.default_rng(3).normal(-0.01, 0.02, 12)
    t = unit_test(d)
    assert (t.hi < 0 or t.lo > 0) == (t.p < 0.05)
    assert t.mean == pytest.approx(d.mean()) and t.sd == pytest.approx(d.std(ddof=1)) and t.n == 12


def test_bad_differences_are_refused_and_one_unit_decides_nothing() -> None:
    with pytest.raises(ValueError, match="finite"):
        unit_test(np.array([0.1, np.nan]))
    with pytest.raises(ValueError):
        unit_test(np.array([]))
    one = unit_test(np.array([0.1]))
    assert one.lo == -np.inf and one.hi == np.inf and one.p == 1.0


def test_the_rule_is_stated() -> None:
    assert "world seed" in UNIT_RULE and "Holm" in UNIT_RULE and "uninformative" in UNIT_RULE
    assert mean_std([1.0, 3.0]) == (2.0, pytest.approx(2**0.5))
