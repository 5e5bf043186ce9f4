"""The evidence protocol: probes whose batch-norm statistics come from data, choices made on
validation only, the world's own rules and hash, and the quick experiments' outputs (every seed
in the CSV, intervals in the Markdown)."""

from __future__ import annotations

import csv
import inspect
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from compass.experiments.__main__ import main
from compass.experiments.evidence import METHODS, PROTOCOLS
from compass.experiments.world import EVIDENCE_WORLDS
from compass.linear_probe import RIDGES, fit_ridge, recalibrate_batch_norm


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


def test_the_ridge_penalty_is_chosen_on_validation_and_nothing_else() -> None:
    assert "test" not in " ".join(inspect.signature(fit_ridge).parameters)
    rng = np.random.default_rng(0)
    w = rng.normal(size=(20, 1))
    train_f, val_f = rng.normal(size=(30, 20)), rng.normal(size=(200, 20))
    train_y, val_y = train_f @ w + rng.normal(0, 3, (30, 1)), val_f @ w + rng.normal(0, 3, (200, 1))

    def l1(p: np.ndarray, t: np.ndarray) -> float:
        return float(np.abs(p - t).mean())

    probe = fit_ridge(train_f, train_y, val_f, val_y, l1)
    errors = {lam: fit_ridge(train_f, train_y, val_f, val_y, l1, ridges=(lam,)).val_error for lam in RIDGES}
    assert probe.penalty == min(errors, key=lambda k: errors[k]) and probe.val_error == min(errors.values())


def test_the_world_keeps_its_rules_and_its_hash() -> None:
    full = EVIDENCE_WORLDS["full"]
    full.check()
    assert full.pretraining_frames() >= 10 * full.labelled_frames()
    assert full.digest() == "a8f7022d2bd4", "the evidence world changed: bump its version and rerun the experiments"
    a, b = full.for_seed(0), full.for_seed(1)
    assert a[0].seed == 0 and b[1].seed == 1 and a[0].envs == b[0].envs


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("evidence")
    for name, seeds in (("evidence-probe", "0,1"), ("evidence-finetune", "0")):
        assert main([name, "--scale", "quick", "--out", str(root / "results"), "--work", str(root / "work"), "--world-seed", seeds,
                     "--quiet"]) == 0
    return root / "results"


@pytest.mark.parametrize("name, evaluation, methods, worlds", [
    ("evidence-probe", "probe", (*METHODS, "supervised", "constant"), (0, 1)),
    ("evidence-finetune", "finetune", (*METHODS, "constant"), (0,)),
])
def test_quick_writes_every_seed_and_the_intervals(quick: Path, name: str, evaluation: str, methods: tuple[str, ...],
                                                   worlds: tuple[int, ...]) -> None:
    protocol = PROTOCOLS["quick"]
    rows = list(csv.DictReader((quick / f"{name}.csv").open()))
    regimes, seeds = ((protocol.world.regimes, protocol.downstream_seeds) if evaluation == "probe"
                      else (protocol.finetune_regimes, protocol.finetune_seeds))
    cells = {(r["world_seed"], r["method"], r["pretrain_seed"], r["regime"], r["seed"]) for r in rows}
    expected = {(str(w), m, str(p), str(f), str(s)) for w in worlds for m in methods for p in protocol.pretrain_seeds
                for f in regimes for s in seeds}
    assert cells == expected and len(rows) == len(expected)
    assert {r["world"] for r in rows} == {protocol.world.digest()} and {r["evaluation"] for r in rows} == {evaluation}
    assert all(np.isfinite(float(r["test_l1"])) and np.isfinite(float(r["val_l1"])) for r in rows)
    text = (quick / f"{name}.md").read_text()
    assert protocol.world.digest() in text and "95 % interval" in text and "Decision rule" in text
    assert "COMPASS - Scratch" in text and "## Findings" in text and "ISA flags" in text
    if len(worlds) == 1:
        assert "One world seed only: no finding is stated" in text


def test_quick_world_and_fingerprint_report(tmp_path: Path) -> None:
    """evidence-world applies its rule and says so; fingerprint compares every variant with
    hashes and first losses, and writes its conclusion."""
    out, work = tmp_path / "results", tmp_path / "work"
    assert main(["evidence-world", "--scale", "quick", "--out", str(out), "--work", str(work), "--world-seed", "0",
                 "--quiet"]) == 0
    text = (out / "evidence-world.md").read_text()
    assert "Verdict:" in text and "Scratch / constant" in text and PROTOCOLS["quick"].world.digest() in text
    assert main(["fingerprint", "--scale", "quick", "--out", str(out), "--work", str(work), "--quiet"]) == 0
    text = (out / "fingerprint.md").read_text()
    assert "## What it shows" in text and "one ulp" in text and "initial weights" in text
    rows = list(csv.DictReader((out / "fingerprint.csv").open()))
    assert len(rows) == 5 and len({r["input"] for r in rows}) == 1  # the loader's bytes never depend on torch
    ulp = next(r for r in rows if "ulp" in r["variant"])
    same = next(r for r in rows if r["variant"] == "1 thread")
    again = next(r for r in rows if r["variant"] == "1 thread, again")
    assert ulp["initial"] != same["initial"] and again["final"] == same["final"]  # a run repeats itself exactly
