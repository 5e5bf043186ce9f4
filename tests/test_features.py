"""``python -m compass.features``: a trained encoder's features of every frame of one's own data,
one file per trajectory, in time order, with the frames' times and the encoder's contract."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from compass.features import main
from compass.pretrain import main as pretrain


@pytest.fixture(scope="module")
def scratch_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random initialisation saved as a checkpoint (the scratch preset trains nothing)."""
    out = tmp_path_factory.mktemp("scratch") / "run"
    assert pretrain(["--preset", "scratch", "--spatial", "rgb,depth", "--width", "0.125", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("modality", ["rgb", "depth"])
def test_every_frame_of_every_trajectory_in_order(scratch_run: Path, tartanair: Path, tmp_path: Path, modality: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "features"
    assert main([str(scratch_run), str(tartanair), "--out", str(out), "--modality", modality, "--size", "32x24",
                 "--threads", "1", "--quiet"]) == 0
    index = json.loads((out / "features.json").read_text())
    assert index["contract"]["modality"] == modality and index["trajectories"]
    for t in index["trajectories"]:
        features, times = np.load(out / t["features"]), np.load(out / t["times"])
        assert features.shape == (t["frames"], index["contract"]["num_features"]) and features.dtype == np.float32
        assert len(times) == t["frames"] and np.all(np.diff(times) > 0)  # every frame once, in time order
        assert np.isfinite(features).all()
    assert f"in {out}" in capsys.readouterr().out


def test_a_missing_dataset_is_one_line(scratch_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(scratch_run), str(tmp_path / "nothing"), "--out", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing" in err[0]
