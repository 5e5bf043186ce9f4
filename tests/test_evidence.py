"""The evidence protocol: gates that make a failed positive control "uninformative", a probe that
clips and chooses its penalty on training tracks alone, world seeds as the unit, Holm's
correction, the minimum detectable effect, provenance, and the quick experiments' outputs."""

from __future__ import annotations

import csv
import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from compass.experiments import evidence
from compass.experiments.__main__ import _seeds, main
from compass.experiments.evidence import PRIMARY, PROTOCOLS, Rows, draw, gate_verdicts
from compass.experiments.world import EVIDENCE_WORLDS, SPLITS
from compass.linear_probe import WIDE_RIDGES, fit_ridge_grouped, recalibrate_batch_norm
from compass.utils.stats import holm, minimum_detectable_effect, unit_test


def l1(p: np.ndarray, t: np.ndarray) -> float:
    return float(np.abs(p - t).mean())


def test_batch_norm_statistics_are_re_estimated_from_the_inputs() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv3d(3, 4, 1), nn.BatchNorm3d(4))
    assert torch.equal(net[1].running_mean, torch.zeros(4))  # as initialised: the identity
    batches = [torch.randn(8, 3, 2, 4, 4) * 2 + 1 for _ in range(5)]
    assert recalibrate_batch_norm(net, batches, torch.device("cpu")) == 1
    with torch.no_grad():
        conv = torch.cat([net[0](x) for x in batches])
    np.testing.assert_allclose(net[1].running_mean, conv.mean(dim=(0, 2, 3, 4)), rtol=1e-4, atol=1e-5)
    assert not net.training and net[1].momentum == 0.1  # left in evaluation mode, its momentum back


def _planted(seed: int = 0, n: int = 120, d: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, d))
    y = np.clip(0.5 + 0.1 * f[:, :3].sum(axis=1, keepdims=True) + rng.normal(0, 0.1, (n, 1)), 0, 1)
    return f, y, np.repeat(np.arange(6), n // 6)


def test_the_penalty_is_chosen_by_leave_one_track_out_on_training_clips_alone() -> None:
    assert set(inspect.signature(fit_ridge_grouped).parameters) == {"train_f", "train_y", "groups", "error",
                                                                   "label_range", "ridges"}
    f, y, groups = _planted()
    probe = fit_ridge_grouped(f, y, groups, l1, (0.0, 1.0))

    def held_out_error(lam: float) -> float:  # the choice worked out by hand, one track out at a time
        pred = np.zeros_like(y)
        for g in np.unique(groups):
            out = groups == g
            mean, scale = f[~out].mean(0), f[~out].std(0) + 1e-6
            a = (f[~out] - mean) / scale
            w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[~out] - y[~out].mean(0)))
            pred[out] = np.clip((f[out] - mean) / scale @ w + y[~out].mean(0), 0, 1)
        return l1(pred, y)

    errors = {lam: held_out_error(lam) for lam in WIDE_RIDGES}
    assert probe.penalty == min(errors, key=lambda k: errors[k])
    assert math.isclose(probe.val_error, min(errors.values()), rel_tol=1e-6)
    assert not probe.at_edge
    # Shuffled labels: no penalty generalises, the largest (a near-constant) is chosen and flagged.
    shuffled = fit_ridge_grouped(f, np.random.default_rng(1).permutation(y), groups, l1, (0.0, 1.0))
    assert shuffled.penalty in (WIDE_RIDGES[0], WIDE_RIDGES[-1]) and shuffled.at_edge
    with pytest.raises(ValueError, match="two groups"):
        fit_ridge_grouped(f, y, np.zeros(len(y)), l1, (0.0, 1.0))


def test_predictions_are_clipped_to_the_label_range() -> None:
    f, y, groups = _planted()
    probe = fit_ridge_grouped(f, y, groups, l1, (0.0, 1.0))
    far = np.full((4, f.shape[1]), 1e3)  # features far outside training: a linear head extrapolates
    pred = probe.predict(np.concatenate([far, -far]))
    assert pred.min() >= 0.0 and pred.max() <= 1.0 and {0.0, 1.0} <= set(pred.ravel().round(6))


def _rows(control_minus_constant: dict[str, float], units: int = 12) -> Rows:
    """Planted rows: the constant at 0.2 on every split, the control at 0.2 + the offset of its
    split, with unit-to-unit noise."""
    rng = np.random.default_rng(0)
    rows = Rows()
    for u in range(units):
        for method in ("constant", "supervised"):
            for seed in range(3):
                scores = {SPLITS[s][0]: 0.2 + (control_minus_constant[s] if method == "supervised" else 0.0)
                          + rng.normal(0, 0.005) for s in SPLITS}
                rows.add(world_seed=u, method=method, regime=0.2, seed=seed, **scores)
    return rows


def test_a_split_whose_positive_control_fails_is_uninformative() -> None:
    rows = _rows({"a": -0.05, "b": +0.02, "c": 0.0})
    gates = gate_verdicts(rows, "supervised", 0.2, range(12), [0.5] * 12)
    assert gates["a"][0] and not gates["b"][0] and not gates["c"][0] and gates["difficulty"][0]
    assert evidence._informative(gates, "a") and not evidence._informative(gates, "b")
    t = unit_test(np.full(12, -0.1) + np.random.default_rng(0).normal(0, 0.01, 12))
    assert evidence._verdict(t, t.p, evidence._informative(gates, "b")) == "uninformative (a gate failed)"
    assert evidence._verdict(t, t.p, evidence._informative(gates, "a")) == "better"
    # The difficulty gate is the mean over every run, and a world outside it decides nothing.
    hard = gate_verdicts(rows, "supervised", 0.2, range(12), [0.65] + [0.96] * 14)
    assert not hard["difficulty"][0] and not evidence._informative(hard, "a")
    null = unit_test(np.random.default_rng(2).normal(0, 0.01, 12))
    assert evidence._verdict(null, null.p, True) == f"no difference detected: |diff| < {null.bound():.4f}"


def test_holm_on_a_planted_family() -> None:
    # Worked by hand: sorted 0.01, 0.02, 0.03, 0.5 -> 4 x 0.01, 3 x 0.02, 2 x 0.03, 1 x 0.5, made monotone.
    assert holm([0.03, 0.5, 0.01, 0.02]) == pytest.approx([0.06, 0.5, 0.04, 0.06])
    assert holm([0.9, 0.8]) == pytest.approx([1.0, 1.0]) and holm([0.3, 0.04]) == pytest.approx([0.3, 0.08])
    assert holm([]) == []


def test_the_minimum_detectable_effect_on_synthetic_variance() -> None:
    # 12 units of sd 0.02: (t_0.975,11 + t_0.8,11) x 0.02 / sqrt(12) = (2.201 + 0.876) x 0.00577 = 0.0178.
    assert minimum_detectable_effect(0.02, 12) == pytest.approx(0.01776, abs=2e-4)
    # And it is what it says: a true effect of that size is detected about 80 % of the time.
    rng = np.random.default_rng(0)
    mde = minimum_detectable_effect(0.02, 12)
    hits = np.mean([unit_test(rng.normal(-mde, 0.02, 12)).hi < 0 for _ in range(2000)])
    assert 0.75 <= hits <= 0.85
    d = rng.normal(0.01, 0.02, 12)
    assert unit_test(d).mde == pytest.approx(minimum_detectable_effect(float(np.std(d, ddof=1)), 12))


def test_a_downstream_seed_varies_the_data_at_every_regime() -> None:
    for regime in (0.05, 0.2, 1.0):
        a, b = draw(700, regime, 0, 0), draw(700, regime, 0, 1)
        assert not np.array_equal(a, b) and not np.array_equal(a, draw(700, regime, 1, 0))
        assert np.array_equal(a, draw(700, regime, 0, 0))
    assert len(draw(700, 1.0, 0, 0)) == 700 and len(np.unique(draw(700, 1.0, 0, 0))) < 700  # a bootstrap


def test_the_world_keeps_its_rules_and_its_hash() -> None:
    full = EVIDENCE_WORLDS["full"]
    full.check()
    EVIDENCE_WORLDS["quick"].check()
    assert full.pretraining_frames() >= 10 * full.labelled_frames()
    assert full.digest() == "9a0dace9da73", "the evidence world changed: bump its version and rerun the experiments"
    assert full.families_of("train") == {"day"} and full.families_of("test_b") <= set(full.pretrain.families)
    assert not full.families_of("test_c") & set(full.pretrain.families)
    a, b = full.for_seed(0), full.for_seed(1)
    assert a[0].seed == 0 and b[1].seed == 1 and a[0].envs == b[0].envs


def test_an_experiments_own_results_do_not_make_the_checkout_dirty() -> None:
    from compass.utils.provenance import git_commit

    results = Path(__file__).resolve().parents[1] / "results"
    if git_commit().endswith("(built)") or git_commit() == "unknown":
        pytest.skip("not a git checkout")
    probe = results / "fingerprint.md"
    before = probe.read_bytes()
    clean = git_commit(ignore=[results])
    try:
        probe.write_bytes(before + b"\n")
        assert git_commit(ignore=[results]) == clean and git_commit().endswith("-dirty")
    finally:
        probe.write_bytes(before)


def test_world_seeds_parse_as_ranges_and_lists() -> None:
    assert _seeds("0-11") == tuple(range(12)) and _seeds("0,3,5") == (0, 3, 5) and _seeds("0-2,1,7") == (0, 1, 2, 7)


def test_an_experiment_refuses_a_dirty_checkout_unless_told(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("compass.experiments.__main__.git_commit", lambda ignore=(): "abc1234-dirty")
    assert main(["evidence-pilot", "--scale", "quick", "--out", str(tmp_path), "--work", str(tmp_path)]) == 2
    assert "uncommitted changes" in capsys.readouterr().err and not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("evidence")
    for name in ("evidence-pilot", "evidence-probe", "evidence-finetune"):
        assert main([name, "--scale", "quick", "--out", str(root / "results"), "--work", str(root / "work"),
                     "--world-seeds", "0-2", "--quiet", "--allow-dirty"]) == 0
    return root / "results"


@pytest.mark.parametrize("name, evaluation, methods, seeds", [
    ("evidence-probe", "probe", evidence.PROBE_METHODS, PROTOCOLS["quick"].downstream_seeds),
    ("evidence-finetune", "finetune", evidence.FINETUNE_METHODS, PROTOCOLS["quick"].finetune_seeds),
])
def test_quick_writes_one_row_per_unit_method_regime_and_seed(quick: Path, name: str, evaluation: str,
                                                              methods: tuple[str, ...], seeds: tuple[int, ...]) -> None:
    protocol = PROTOCOLS["quick"]
    rows = list(csv.DictReader((quick / f"{name}.csv").open()))
    cells = [(r["world_seed"], r["method"], r["regime"], r["seed"]) for r in rows]
    expected = {(str(u), m, str(f), str(s)) for u in (0, 1, 2) for m in methods for f in protocol.world.regimes
                for s in seeds}
    assert set(cells) == expected and len(cells) == len(expected)
    assert {r["world"] for r in rows} == {protocol.world.digest()} and {r["evaluation"] for r in rows} == {evaluation}
    assert all(np.isfinite(float(r[p])) and 0 <= float(r[p]) <= 1 for r in rows for p in evidence.PARTS)
    assert all(r["trained_by"] for r in rows if r["method"] != "constant") and {r["allow_dirty"] for r in rows} <= {
        "True", "False"}
    assert len({r["data"] for r in rows}) == 3  # each unit's own data, named by its digest
    text = (quick / f"{name}.md").read_text()
    head = text.split("## Protocol")[0]  # the gates come first, before the protocol and every result
    assert "## Gates (checked first)" in head and "Difficulty:" in head and protocol.world.digest() in text
    assert "95 % t interval" in text and "MDE (80 % power)" in text and "p (Holm)" in text and "ISA flags" in text
    if evaluation == "probe":
        assert "## Primary endpoint" in text and PRIMARY.label() in text and "penalty at the grid's edge" in text


def test_quick_pilot_states_its_rule_and_its_choice(quick: Path) -> None:
    text = (quick / "evidence-pilot.md").read_text()
    assert "The rule, stated before the pilot ran" in text and "Chosen: **" in text and "no test score" in text
    rows = list(csv.DictReader((quick / "evidence-pilot.csv").open()))
    assert {r["method"] for r in rows} == {"random", *(f"compass@{s}" for s in PROTOCOLS["quick"].pilot_steps)}
    assert {r["world_seed"] for r in rows} == {str(PROTOCOLS["quick"].pilot_seed)}
