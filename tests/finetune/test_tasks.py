"""The racing and drone fine-tuning tasks on tiny generated sets."""

from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from compass.finetune.__main__ import drone_denormalize, drone_normalize, main
from compass.finetune.data import read_image
from compass.synth.drone import DroneSpec, write_drone
from compass.synth.racing import RacingSpec, write_racing

FAST = ["--size", "32x32", "--width", "0.125", "--batch-size", "8", "--lr", "3e-3"]


def rows(out: Path) -> list[dict[str, float]]:
    return [{k: float(v) for k, v in r.items()} for r in csv.DictReader((out / "metrics.csv").open())]


def test_scratch_halves_the_constant_predictors_error_on_seen_tracks(tmp_path: Path) -> None:
    """The steering set needs learning: a small network trained from scratch for a few epochs at
    48x48 has at most half the error of always predicting the training median."""
    data = write_racing(tmp_path / "racing", RacingSpec(tracks=6, runs=2, frames=120, size=(48, 48)), progress=False)
    out = tmp_path / "out"
    args = ["racing", "--data", str(data), "--out", str(out), "--epochs", "6", "--split", "seen", "--size", "48x48",
            "--width", "0.25", "--batch-size", "16"]
    assert main(args) == 0
    r = rows(out)
    assert len(r) == 6 and r[-1]["val_l1"] < 0.5 * r[-1]["const_val_l1"], r[-1]
    assert len({row["const_val_l1"] for row in r}) == 1  # the constant row is in every line of metrics.csv
    summary = json.loads((out / "summary.json").read_text())
    assert summary["best_val_l1"]["mean"] == min(row["val_l1"] for row in r)
    assert summary["val_l1"]["mean"] == r[-1]["val_l1"] and summary["const_val_l1"]["mean"] == r[-1]["const_val_l1"]
    assert (out / "curves.png").is_file() and (out / "checkpoints/step_0000006.safetensors").is_file()
    # Resume: nothing left to do, the last epoch's metrics come back.
    assert main(args) == 0
    assert len(rows(out)) == 6


def test_racing_from_a_pretrained_checkpoint_and_frozen(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    from compass import checkpoint as ckpt
    from compass.methods import method_config
    from compass.models.graph import MultimodalGraph

    model = MultimodalGraph(method_config("rgb", width=0.125))
    path = ckpt.save_checkpoint(tmp_path / "pre", 1, model, {"config": {"width": 0.125}}, {"step": 1})
    data = write_racing(tmp_path / "racing", RacingSpec(tracks=3, runs=1, frames=12, size=(32, 32)), progress=False)
    out = tmp_path / "frozen"
    assert main(["racing", "--data", str(data), "--out", str(out), "--epochs", "1", "--checkpoint", str(path), "--freeze", *FAST]) == 0
    text = capsys.readouterr().out
    assert "frozen encoder" in text and str(path) in text
    tuned = ckpt.load_weights(out / "checkpoints/step_0000001.safetensors")
    original = model.state_dict()
    assert torch.equal(tuned["encoder.layer1.0.conv1.weight"], original["encoders.rgb.layer1.0.conv1.weight"])


def test_drone_normalisation_and_per_axis_errors(tmp_path: Path) -> None:
    v = np.array([[3.0, 0.0, -1.5, 0.25]], np.float32)
    np.testing.assert_allclose(drone_denormalize(drone_normalize(v)), v, rtol=1e-6)
    np.testing.assert_allclose(drone_normalize(np.array([[-1, -3, -3, -1], [7, 3, 3, 1]], np.float32)), [[-1] * 4, [1] * 4])
    data = write_drone(tmp_path / "drone", DroneSpec(runs=3, frames=30, size=(32, 32)), progress=False)
    out = tmp_path / "out"
    assert main(["drone", "--data", str(data), "--out", str(out), "--epochs", "5", "--data-fraction", "0.5", *FAST]) == 0
    r = rows(out)
    assert {"val_mae_vx_m_s", "val_mae_vy_m_s", "val_mae_vz_m_s", "val_mae_vyaw_rad_s"} <= set(r[-1])
    assert {"const_val_mae_vx_m_s", "const_val_mae_mean"} <= set(r[-1])
    assert all(np.isfinite(row["val_mae_mean"]) for row in r)


def test_images_inside_a_zip(tmp_path: Path) -> None:
    import cv2

    img = np.zeros((8, 8, 3), np.uint8)
    img[..., 2] = 200  # red in BGR order
    ok, png = cv2.imencode(".png", img)
    with zipfile.ZipFile(tmp_path / "set.zip", "w") as z:
        z.writestr("frames/0.png", png.tobytes())
    rgb = read_image(tmp_path, "set.zip@/frames/0.png")
    assert rgb.shape == (8, 8, 3) and rgb[0, 0, 0] == 200
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_image(tmp_path, "set.zip@frames/missing.png")


def test_a_fine_tuned_checkpoint_is_reused_and_exported(tmp_path: Path) -> None:
    data = write_racing(tmp_path / "racing", RacingSpec(tracks=3, runs=1, frames=12, size=(32, 32)), progress=False)
    first = tmp_path / "first"
    assert main(["racing", "--data", str(data), "--out", str(first), "--epochs", "1", *FAST]) == 0
    tuned = first / "checkpoints/step_0000001.safetensors"
    # As the starting point of another fine-tuning ...
    again = tmp_path / "again"
    assert main(["racing", "--data", str(data), "--out", str(again), "--epochs", "1", "--checkpoint", str(tuned), *FAST]) == 0
    # ... and exported (the README's command), with a clear error for the wrong modality.
    onnx = tmp_path / "rgb.onnx"
    assert main(["export", str(tuned), "--out", str(onnx), "--size", "32x32", "--frames", "2"]) == 0
    assert onnx.is_file() and onnx.stat().st_size > 0
    assert main(["export", str(tuned), "--out", str(tmp_path / "flow.onnx"), "--modality", "flow"]) == 2
