"""The decision rule and the hierarchical bootstrap on synthetic per-seed scores: a planted
difference is found, a null difference is not (at about the stated rate), and pairing narrows
the interval when pairs share variance."""

from __future__ import annotations

import numpy as np
import pytest

from compass.utils.stats import (DECISION_RULE, Interval, decide, hierarchical_bootstrap, paired_difference,
                                 unpaired_difference)


def _scores(rng: np.random.Generator, effect: float, shared_sd: float = 0.02, own_sd: float = 0.005,
            pretrain_sd: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Scores of A and B on a 3 x 10 (pretraining seed, downstream seed) grid: a shared
    per-cell term (the data subset, the batch order) both methods see, a per-pretraining-seed
    term of A's own, and independent noise; A = B + effect on average."""
    shared = rng.normal(0.1, shared_sd, size=(3, 10))
    a = shared + effect + rng.normal(0, pretrain_sd, size=(3, 1)) + rng.normal(0, own_sd, size=(3, 10))
    b = shared + rng.normal(0, own_sd, size=(3, 10))
    return a, b


def test_a_planted_difference_is_found_in_either_direction() -> None:
    rng = np.random.default_rng(1)
    a, b = _scores(rng, effect=-0.03)
    assert decide(paired_difference(a, b)) == "better"
    assert decide(paired_difference(b, a)) == "worse"


@pytest.mark.parametrize("pretrain_sd", [0.0, 0.005, 0.02])
def test_a_null_difference_is_claimed_at_about_the_stated_rate(pretrain_sd: float) -> None:
    """From none to a dominant pretraining-seed variance, the rule claims a difference that is not
    there at most about 5 % of the time (the bootstrap alone: 17 % and 29 % at the two larger)."""
    rng = np.random.default_rng(2)
    claims = sum(decide(paired_difference(*_scores(rng, 0.0, pretrain_sd=pretrain_sd), resamples=1000, seed=k))
                 != "no difference" for k in range(300))
    assert claims / 300 <= 0.08, claims


def test_the_bootstrap_alone_is_liberal_with_three_pretraining_seeds() -> None:
    """Why the rule widens the bootstrap's interval: alone, it claims far too often."""
    rng = np.random.default_rng(2)
    claims = 0
    for k in range(300):
        a, b = _scores(rng, 0.0, pretrain_sd=0.02)
        boot = hierarchical_bootstrap(a - b, resamples=1000, seed=k)
        claims += decide(boot) != "no difference"
    assert claims / 300 > 0.15, claims


def test_pairing_beats_ignoring_it_when_pairs_share_variance() -> None:
    a, b = _scores(np.random.default_rng(3), effect=-0.01, shared_sd=0.05)
    paired, unpaired = paired_difference(a, b), unpaired_difference(a, b)
    assert paired.mean == pytest.approx(unpaired.mean)
    assert paired.hi - paired.lo < 0.5 * (unpaired.hi - unpaired.lo)
    assert decide(paired) == "better" and decide(unpaired) == "no difference"


def test_both_levels_of_variance_widen_the_interval() -> None:
    rng = np.random.default_rng(4)
    downstream_only = rng.normal(0, 0.01, size=(3, 10))
    with_pretraining = downstream_only + np.array([[-0.03], [0.0], [0.03]])
    narrow, wide = hierarchical_bootstrap(downstream_only), hierarchical_bootstrap(with_pretraining)
    assert wide.hi - wide.lo > 3 * (narrow.hi - narrow.lo)


def test_bad_grids_are_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        hierarchical_bootstrap(np.array([[0.1, np.nan]]))
    with pytest.raises(ValueError, match="shape"):
        paired_difference(np.zeros((3, 10)), np.zeros((3, 9)))


def test_the_rule_is_stated_and_applied_as_stated() -> None:
    assert "95 %" in DECISION_RULE and "both world seeds" in DECISION_RULE
    assert decide(Interval(-0.02, -0.03, -0.001)) == "better"
    assert decide(Interval(-0.02, -0.03, 0.001)) == "no difference"
    assert decide(Interval(0.02, 0.001, 0.03)) == "worse"
