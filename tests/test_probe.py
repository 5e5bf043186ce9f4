"""The online downstream probes: what they measure, and their place in a pretraining run."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from compass.models.encoders import create_encoder
from compass.probe import Probe, ProbeSet, depth_layout_set, ridge_error, steering_set
from compass.synth.racing import RacingSpec, write_racing


def test_ridge_recovers_a_linear_target_and_fails_on_noise() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(size=(400, 8))
    y = f @ rng.normal(size=(8, 2))
    assert ridge_error(f[:300], y[:300], f[300:], y[300:], standardise=True) < 0.05
    noise = rng.normal(size=(400, 2))
    assert ridge_error(f[:300], noise[:300], f[300:], noise[300:], standardise=True) > 0.7


def test_the_probe_tells_an_encoder_that_sees_the_target_from_one_that_does_not() -> None:
    """Features that carry the target give a low probe error; features of a fixed random
    projection that pooling strips of it (the target is where the light is, left or right, and
    the features are averaged over space) give about the constant's."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(300, 3, 2, 8, 8, generator=gen)
    side = torch.rand(300, generator=gen)
    x[:, :, :, :, :4] *= side.view(-1, 1, 1, 1, 1)  # left half darker as `side` falls
    x[:, :, :, :, 4:] *= (1 - side).view(-1, 1, 1, 1, 1)
    y = side.numpy()[:, None].astype(np.float64)
    probe_set = ProbeSet("side", "rgb", x[:200], y[:200], x[200:], y[200:])

    class Halves(torch.nn.Module):  # sees left and right apart
        def forward(self, v: torch.Tensor) -> torch.Tensor:
            return torch.stack([v[..., :4].mean(dim=(1, 2, 3, 4)), v[..., 4:].mean(dim=(1, 2, 3, 4))], 1)[..., None, None, None]

    torch.manual_seed(0)
    blind = torch.nn.Conv3d(3, 16, 1)  # per-pixel: after pooling, left and right are mixed

    class Holder(torch.nn.Module):
        def __init__(self, encoder: torch.nn.Module) -> None:
            super().__init__()
            self.encoders = torch.nn.ModuleDict({"rgb": encoder})

    probe = Probe([probe_set])
    seeing = probe(Holder(Halves()), torch.device("cpu"))["probe_side"]
    random = probe(Holder(blind), torch.device("cpu"))["probe_side"]
    const = probe.constants["probe_side_const"]
    assert seeing < 0.2 * const and random > 0.5 * const, (seeing, random, const)


def test_the_steering_probe_set_reads_both_parts(tmp_path: Path) -> None:
    data = write_racing(tmp_path / "racing", RacingSpec(runs=1, frames=20, size=(32, 32)), progress=False)
    s = steering_set(data, (16, 16), clips=30)
    assert s.fit_x.shape[1:] == (3, 2, 16, 16) and len(s.fit_x) == len(s.fit_y) == 30
    assert len(s.test_x) == len(s.test_y) > 0 and 0 <= s.fit_y.min() and s.fit_y.max() <= 1
    random_encoder = create_encoder("resnet18_2d3d", "rgb", width=0.125)

    class Holder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoders = torch.nn.ModuleDict({"rgb": random_encoder})

    assert np.isfinite(Probe([s])(Holder(), torch.device("cpu"))["probe_steering"])


def test_the_depth_probe_set_holds_each_quadrants_inverse_depth(tartanair: Path) -> None:
    """The test world's depth grows to the right and downwards (1 + x + y + frame): the top-left
    quadrant is the nearest, the bottom-right the farthest; whole trajectories are held out."""
    s = depth_layout_set(tartanair, (16, 16), clips=64)
    assert s.fit_x.shape[1:] == (3, 2, 16, 16) and s.fit_y.shape[1] == 4 and s.standardise
    assert len(s.test_x) == len(s.test_y) > 0 and len(s.fit_x) == len(s.fit_y) > 0
    for y in (s.fit_y, s.test_y):
        top_left, top_right, bottom_left, bottom_right = y.T
        assert np.all(top_left > top_right) and np.all(top_left > bottom_left)
        assert np.all(top_right > bottom_right) and np.all(bottom_left > bottom_right)
        assert np.all(top_left <= 1.0)  # 1 / depth, depth >= 1 m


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
        assert all(np.isfinite(float(r[f"probe_{k}"])) for k in ("steering", "depth", "egomotion"))
        assert float(r["probe_steering_const"]) > 0 and float(r["probe_seconds"]) > 0
        assert np.isfinite(float(r["probe_steering_random"])) and np.isfinite(float(r["probe_egomotion_random"]))
    # The random reference is the untrained network: the same for every row and both calls.
    assert len({r["probe_steering_random"] for r in measured.values()}) == 1
    assert (out / "loss_curves.png").stat().st_size > 0


@pytest.mark.slow
def test_pretraining_teaches_the_rgb_encoder_a_depth_layout_that_a_random_one_lacks(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The CPU-sized default run (the built-in world, 64x64, width 0.25), 300 steps: over its
    last third the depth probe's error is below that of the run's own network at initialisation
    (a fixed random encoder, whose head fitted on some trajectories does worse than the constant
    on the others) and below its own at step 1. Measured over seeds 0-7 (docs/method.md's probe
    section): 0.52-0.63 over the last third against 0.68-0.80 for the random encoder, the least
    margin 0.09; a single probe moves by up to 0.08 from one to the next, hence the mean."""
    from compass.pretrain import main

    monkeypatch.setenv("COMPASS_DATA_DIR", str(tmp_path / "cache"))  # the built-in world, written afresh
    out = tmp_path / "run"
    assert main(["--out", str(out), "--max-steps", "300", "--probe-every", "100", "--seed", "0", "--quiet"]) == 0
    with (out / "metrics.csv").open() as f:
        rows = {int(r["step"]): r for r in csv.DictReader(f) if r["probe_depth"]}
    assert min(rows) == 1 and max(rows) > 250
    late = [float(r["probe_depth"]) for step, r in rows.items() if step >= 200]
    assert len(late) == 2
    trained, first = float(np.mean(late)), float(rows[1]["probe_depth"])
    random = float(rows[1]["probe_depth_random"])
    assert trained < random - 0.05 and trained < first - 0.05, (late, first, random)


def test_the_egomotion_probe_reads_flow_derived_from_depth_and_poses(tmp_path: Path) -> None:
    """Data with depth and poses but no flow files (a real TartanAir download without flow):
    the probe reads flow as pretraining does, derived, instead of reporting that the data lacks
    what it has."""
    import shutil

    from compass.probe import egomotion_set
    from compass.synth.tartanair import TartanAirSpec, write_tartanair

    root = write_tartanair(tmp_path / "world", TartanAirSpec(envs=("rooms", "city"), difficulties=("Easy",),
                                                             trajectories=2, frames=12, size=(32, 40)), progress=False)
    for flow in list(root.rglob("flow")):
        shutil.rmtree(flow)
    probe_set = egomotion_set(root, (32, 32), 0.1, clips=16)
    assert len(probe_set.fit_y) + len(probe_set.test_y) >= 16 and np.isfinite(probe_set.fit_y).all()
    with pytest.raises(ValueError, match="no trajectory has flow \\(files\\)") as e:
        egomotion_set(root, (32, 32), 0.1, clips=16, flow_source="files")
    assert "dis" not in str(e.value)
