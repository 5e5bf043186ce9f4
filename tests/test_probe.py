"""The online downstream probes: what they measure, and their place in a pretraining run."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from compass.models.encoders import create_encoder
from compass.probe import Probe, ridge_error, steering_set
from compass.synth.racing import RacingSpec, write_racing


def test_ridge_recovers_a_linear_target_and_fails_on_noise() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(size=(400, 8))
    y = f @ rng.normal(size=(8, 2))
    assert ridge_error(f[:300], y[:300], f[300:], y[300:], standardise=True) < 0.05
    noise = rng.normal(size=(400, 2))
    assert ridge_error(f[:300], noise[:300], f[300:], noise[300:], standardise=True) > 0.7


def test_the_steering_probe_falls_when_the_encoder_learns_the_task(tmp_path: Path) -> None:
    """The probe tells a useful representation from a fixed random one: an encoder trained on
    steering (a stand-in for a representation that got better) has a lower probe error than the
    same encoder at random initialisation, which is no better than the constant."""
    data = write_racing(tmp_path / "racing", RacingSpec(runs=1, frames=40, size=(32, 32)), progress=False)
    probe_set = steering_set(data, (32, 32), clips=200)
    torch.manual_seed(0)
    encoder = create_encoder("resnet18_2d3d", "rgb", width=0.125)

    class Holder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoders = torch.nn.ModuleDict({"rgb": encoder})

    model = Holder()
    probe = Probe([probe_set])
    before = probe(model, torch.device("cpu"))["probe_steering"]
    head = torch.nn.Linear(int(getattr(encoder, "feature_dim")), 1)
    opt = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=3e-3)
    x, y = probe_set.fit_x, torch.from_numpy(probe_set.fit_y).float()
    for step in range(60):
        i = torch.randint(0, len(x), (32,))
        loss = (head(encoder(x[i]).mean(dim=(2, 3, 4))) - y[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = probe(model, torch.device("cpu"))["probe_steering"]
    assert after < 0.8 * before, (before, after)
    assert after < probe.constants["probe_steering_const"]


def test_pretraining_logs_the_probes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from compass.pretrain import main
    from tests.conftest import write_tartanair

    monkeypatch.setenv("COMPASS_DATA_DIR", str(tmp_path / "cache"))
    data = write_tartanair(tmp_path / "data", frames=13)
    out = tmp_path / "run"
    args = ["--data", str(data), "--out", str(out), "--size", "32x32", "--width", "0.125", "--batch-size", "2",
            "--blocks", "3", "--threads", "1", "--quiet", "--probe-every", "2"]
    assert main([*args, "--max-steps", "3"]) == 0
    assert main([*args, "--max-steps", "5"]) == 0  # resumed: appended under the same columns
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    measured = {int(r["step"]): r for r in rows if r["probe_steering"]}
    assert sorted(measured) == [1, 2, 3, 4, 5]  # step 1, every 2 steps, the last step of each call
    for r in measured.values():
        assert np.isfinite(float(r["probe_steering"])) and np.isfinite(float(r["probe_egomotion"]))
        assert float(r["probe_steering_const"]) > 0 and float(r["probe_seconds"]) > 0
    assert (out / "loss_curves.png").stat().st_size > 0
