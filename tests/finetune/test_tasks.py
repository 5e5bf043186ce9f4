"""The racing and drone fine-tuning tasks on tiny generated sets: learnability against the
constant predictor, the native loader's batches, fine-tuned models as artefacts (evaluate,
predict, export, reuse), retention and resume."""

from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from compass.data.annotations import Frame
from compass.finetune.__main__ import build_parser, main, regression_config
from compass.data.clips import ClipBatches, read_image
from compass.tasks.drone import drone_denormalize, drone_normalize
from compass.synth.drone import DroneSpec, write_drone
from compass.synth.racing import RacingSpec, write_racing

FAST = ["--size", "32x32", "--width", "0.125", "--batch-size", "8", "--lr", "3e-3", "--quiet"]


def rows(out: Path) -> list[dict[str, float]]:
    return [{k: float(v) for k, v in r.items()} for r in csv.DictReader((out / "metrics.csv").open())]


@pytest.fixture(scope="module")
def tiny_racing(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_racing(tmp_path_factory.mktemp("racing"), RacingSpec(tracks=3, runs=1, frames=20, size=(32, 32)), progress=False)


def test_scratch_halves_the_constant_predictors_error_on_seen_tracks(tmp_path: Path) -> None:
    """The steering set needs learning: a small network trained from scratch for a few epochs at
    48x48 has at most half the error of always predicting the training median."""
    data = write_racing(tmp_path / "racing", RacingSpec(tracks=6, runs=2, frames=120, size=(48, 48)), progress=False)
    out = tmp_path / "out"
    args = ["racing", "--data", str(data), "--out", str(out), "--epochs", "6", "--split", "seen", "--size", "48x48",
            "--width", "0.25", "--batch-size", "16", "--quiet"]
    assert main(args) == 0
    r = rows(out)
    assert len(r) == 6 and r[-1]["val_l1"] < 0.5 * r[-1]["const_val_l1"], r[-1]
    assert len({row["const_val_l1"] for row in r}) == 1  # the constant row is in every line of metrics.csv
    assert not any(k.startswith(("test_", "const_test_")) for k in r[0])  # selection sees no test number
    summary = json.loads((out / "summary.json").read_text())
    assert summary["best_val_l1"]["mean"] == min(row["val_l1"] for row in r)
    best = json.loads((out / "best.json").read_text())
    assert best["value"] == min(row["val_l1"] for row in r) and (out / best["weights"]).is_file()
    # The test part, scored once at the epoch validation chose.
    assert summary["test_l1"]["mean"] == best["test_l1"] < 0.5 * summary["const_test_l1"]["mean"], summary
    # Retention: the last 3 and the best epoch's.
    kept = sorted(p.name for p in (out / "checkpoints").glob("*.safetensors"))
    assert len(kept) <= 4 and "epoch_0000006.safetensors" in kept and Path(best["weights"]).name in kept
    from compass.utils.provenance import git_commit

    assert json.loads((out / best["weights"]).with_suffix(".json").read_text())["git"] == git_commit()
    assert (out / "curves.png").is_file()
    # Resume: nothing left to do, the last epoch's metrics come back.
    assert main(args) == 0
    assert len(rows(out)) == 6
    # Unseen tracks (three to train on, one to choose the epoch, two to test): a margin too, smaller
    # (the same network and schedule; the epoch chosen on the validation track, not on the test's).
    unseen = tmp_path / "unseen"
    assert main([*args[:4], str(unseen), *args[5:8], "unseen", *args[9:]]) == 0
    u = json.loads((unseen / "summary.json").read_text())
    assert u["test_l1"]["mean"] < 0.85 * u["const_test_l1"]["mean"], u


def test_racing_from_a_pretrained_checkpoint_and_frozen(tmp_path: Path, tiny_racing: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from compass import checkpoint as ckpt
    from compass.methods import method_config
    from compass.models.graph import MultimodalGraph

    model = MultimodalGraph(method_config("rgb", width=0.125))
    path = ckpt.save_checkpoint(tmp_path / "pre", 1, model, {"config": {"width": 0.125}}, {"step": 1})
    out = tmp_path / "frozen"
    assert main(["racing", "--data", str(tiny_racing), "--out", str(out), "--epochs", "1", "--checkpoint", str(path),
                 "--freeze", *FAST]) == 0
    text = capsys.readouterr().out
    assert "frozen encoder" in text and str(path) in text
    tuned = ckpt.load_weights(out / "checkpoints/epoch_0000001.safetensors")
    original = model.state_dict()
    assert torch.equal(tuned["encoder.layer1.0.conv1.weight"], original["encoders.rgb.layer1.0.conv1.weight"])


def test_drone_normalisation_and_scratch_against_the_constant_predictor(tmp_path: Path) -> None:
    v = np.array([[3.0, 0.0, -1.5, 0.25]], np.float32)
    np.testing.assert_allclose(drone_denormalize(drone_normalize(v)), v, rtol=1e-6)
    np.testing.assert_allclose(drone_normalize(np.array([[-1, -3, -3, -1], [7, 3, 3, 1]], np.float32)), [[-1] * 4, [1] * 4])
    data = write_drone(tmp_path / "drone", DroneSpec(runs=6, frames=100, size=(48, 64)), progress=False)
    out = tmp_path / "out"
    assert main(["drone", "--data", str(data), "--out", str(out), "--epochs", "6", "--size", "64x48", "--quiet"]) == 0
    r = rows(out)
    assert {"val_mae_vx_m_s", "val_mae_vy_m_s", "val_mae_vz_m_s", "val_mae_vyaw_rad_s"} <= set(r[-1])
    assert {"drone_train_ann.json", "drone_val_ann.json", "drone_test_ann.json"} <= {p.name for p in data.iterdir()}
    assert {"const_val_mae_vx_m_s", "const_val_mae_mean"} <= set(r[-1])
    best = min(row["val_mae_mean"] for row in r)
    assert best < 0.75 * r[-1]["const_val_mae_mean"], r


def test_the_loader_and_the_zip_reader_give_the_same_batches(tmp_path: Path, tiny_racing: Path) -> None:
    """Frames on disk go through the native loader; frames in a zip through OpenCV: both give
    the same ImageNet-normalised clips (the area filters agree within rounding)."""
    ann = json.loads((tiny_racing / "racing_seen_train_ann.json").read_text())
    video, frames = next(iter(ann["ann"].items()))
    with zipfile.ZipFile(tmp_path / "set.zip", "w") as z:
        for f in frames[:4]:
            z.write(tiny_racing / f["img_rel_path"], f["img_rel_path"])
    disk = [[Frame(video, f["img_rel_path"], 0.0, (f["steering"],)) for f in frames[i:i + 2]] for i in range(3)]
    zipped = [[Frame(video, f"set.zip@{fr.image}", 0.0, fr.target) for fr in clip] for clip in disk]
    native = ClipBatches(tiny_racing, disk, (24, 20), 8)
    inproc = ClipBatches(tmp_path, zipped, (24, 20), 8)
    assert native.native and not inproc.native
    (xa, ya, ia), (xb, yb, ib) = next(iter(native)), next(iter(inproc))
    native.close()
    order = np.argsort(ia)
    assert xa.shape == xb.shape == (3, 3, 2, 24, 20)
    assert list(ia[order]) == list(ib) == [0, 1, 2]
    torch.testing.assert_close(ya[order], yb)
    # One grey level (1/255 over ImageNet's std) apart at most.
    assert (xa[order] - xb).abs().max() <= 1.01 / 255 / 0.224


def test_random_crops_change_training_batches_only(tiny_racing: Path) -> None:
    ann = json.loads((tiny_racing / "racing_seen_train_ann.json").read_text())
    video, frames = next(iter(ann["ann"].items()))
    clips = [[Frame(video, f["img_rel_path"], 0.0, (0.5,)) for f in frames[i:i + 2]] for i in range(4)]

    def epoch(batches: ClipBatches, e: int) -> torch.Tensor:
        batches.set_epoch(e)
        x, _, index = next(iter(batches))
        return x[np.argsort(index)]

    crops = ClipBatches(tiny_racing, clips, (16, 16), 8, shuffle=True, crop_scale=(0.3, 1.0))
    plain = ClipBatches(tiny_racing, clips, (16, 16), 8)
    assert not torch.equal(epoch(crops, 0), epoch(crops, 1))
    assert torch.equal(epoch(plain, 0), epoch(plain, 1))
    crops.close()
    plain.close()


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


def test_a_fine_tuned_model_is_an_artefact(tmp_path: Path, tiny_racing: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """evaluate gives the numbers of metrics.csv, predict the same errors row by row; the model
    is reused as --checkpoint and exported (encoder, or encoder and head)."""
    first = tmp_path / "first"
    assert main(["racing", "--data", str(tiny_racing), "--out", str(first), "--epochs", "2", "--split", "seen", *FAST]) == 0
    best = json.loads((first / "best.json").read_text())
    scored = tmp_path / "score"
    assert main(["evaluate", "--checkpoint", str(first), "--data", str(tiny_racing), "--out", str(scored)]) == 0
    result = json.loads((scored / "evaluation.json").read_text())
    assert result["metrics"]["l1"] == pytest.approx(best["test_l1"], abs=1e-6)  # the test file by default
    assert Path(result["checkpoint"]).name == Path(best["weights"]).name
    preds = tmp_path / "preds"
    assert main(["predict", "--checkpoint", str(first), "--data", str(tiny_racing), "--out", str(preds)]) == 0
    table = list(csv.DictReader((preds / "predictions.csv").open()))
    assert len(table) == result["clips"]
    errors = [abs(float(r["pred_steering"]) - float(r["true_steering"])) for r in table]
    assert np.mean(errors) == pytest.approx(result["metrics"]["l1"], abs=1e-5)
    # New frames without labels: predictions only.
    ann = json.loads((tiny_racing / "racing_seen_test_ann.json").read_text())
    for frames in ann["ann"].values():
        for f in frames:
            f.pop("steering")
    (tiny_racing / "unlabelled.json").write_text(json.dumps(ann))
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(first), "--data", str(tiny_racing), "--ann", "unlabelled.json"]) == 0
    printed = list(csv.DictReader(capsys.readouterr().out.splitlines()))
    assert len(printed) == len(table) and "true_steering" not in printed[0]
    assert [r["pred_steering"] for r in printed] == [r["pred_steering"] for r in table]
    # Reused as the starting point of another fine-tuning ...
    again = tmp_path / "again"
    assert main(["racing", "--data", str(tiny_racing), "--out", str(again), "--epochs", "1", "--checkpoint", str(first), *FAST]) == 0
    # ... and exported: the encoder, and the whole model at its own input size.
    assert main(["export", "--checkpoint", str(first), "--out", str(tmp_path / "onnx"), "--size", "32x32", "--frames", "2"]) == 0
    assert main(["export", "--checkpoint", str(first), "--whole", "--out", str(tmp_path / "onnx")]) == 0
    assert (tmp_path / "onnx" / "model.onnx").stat().st_size > 10_000
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "onnx" / "encoder_rgb.onnx")).metadata_props}
    assert "mean [0.485" in meta["compass.input_normalisation"]
    assert meta["compass.input_layout"].startswith("float32 [batch, channels, time")
    assert main(["export", "--checkpoint", str(first), "--out", str(tmp_path / "flow"), "--modality", "flow"]) == 2
    assert main(["evaluate", "--checkpoint", str(tmp_path / "nothing"), "--data", str(tiny_racing)]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    # --out naming a file is that file, not a folder of that name (and the line says where it went).
    assert main(["export", "--checkpoint", str(first), "--whole", "--out", str(tmp_path / "steering.onnx"), "--quiet"]) == 0
    assert (tmp_path / "steering.onnx").is_file() and str(tmp_path / "steering.onnx") in capsys.readouterr().out
    assert main(["predict", "--checkpoint", str(first), "--data", str(tiny_racing), "--out", str(tmp_path / "p.csv")]) == 0
    assert (tmp_path / "p.csv").is_file() and str(tmp_path / "p.csv") in capsys.readouterr().out
    assert main(["predict", "--checkpoint", str(first), "--data", str(tiny_racing), "--out", str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["predictions"]
    assert main(["evaluate", "--checkpoint", str(first), "--data", str(tiny_racing), "--out", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["metrics"]["l1"] == pytest.approx(result["metrics"]["l1"])
    # The first release's positional spelling is a one-line error that names the flag.
    with pytest.raises(SystemExit) as stop:
        main(["evaluate", str(first), "--data", str(tiny_racing)])
    assert stop.value.code == 2 and f"--checkpoint {first}" in capsys.readouterr().err


def test_a_folder_of_another_run_is_not_resumed(tmp_path: Path, tiny_racing: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["racing", "--data", str(tiny_racing), "--out", str(out), "--epochs", "1", *FAST]) == 0
    config = (out / "config.json").read_text()
    capsys.readouterr()
    assert main(["racing", "--data", str(tiny_racing), "--out", str(out), "--epochs", "2", *FAST, "--width", "0.25"]) == 2
    assert "width: 0.125 there, 0.25 here" in capsys.readouterr().err
    assert (out / "config.json").read_text() == config  # a refused run leaves the folder as it was
    # --resume none starts afresh there, dropping the other run's checkpoints.
    assert main(["racing", "--data", str(tiny_racing), "--out", str(out), "--epochs", "1", *FAST, "--width", "0.25",
                 "--resume", "none"]) == 0
    assert json.loads((out / "config.json").read_text())["width"] == 0.25
    assert "removed the 1 checkpoint(s)" in capsys.readouterr().out
    # The old spelling: an error that names the new one.
    with pytest.raises(SystemExit) as stop:
        main(["racing", "--data", str(tiny_racing), "--out", str(out), "--epochs", "1", *FAST, "--width", "0.25", "--no-resume"])
    assert stop.value.code == 2 and "--no-resume was renamed: use --resume none" in capsys.readouterr().err


def test_paper_settings_and_their_overrides(tmp_path: Path) -> None:
    data = write_drone(tmp_path / "drone", DroneSpec(runs=3, frames=4, size=(30, 40)), progress=False)
    parser = build_parser()
    cfg = regression_config(parser.parse_args(["racing", "--data", "d", "--out", "o", "--scale", "paper"]))
    assert (cfg.size, cfg.width, cfg.batch_size, cfg.epochs, cfg.lr, cfg.lr_milestones) == ((224, 224), 1.0, 32, 16, 1e-4, (8,))
    cfg = regression_config(parser.parse_args(["racing", "--data", "d", "--out", "o", "--scale", "paper", "--size", "96x64"]))
    assert cfg.size == (64, 96) and cfg.width == 1.0
    cfg = regression_config(parser.parse_args(["drone", "--data", str(data), "--out", "o", "--scale", "paper"]))
    assert cfg.size == (224, 299) and cfg.crop_scale == (0.08, 1.0) and cfg.loss == "mse"  # short side 224, 4:3 kept
    cfg = regression_config(parser.parse_args(["drone", "--data", str(data), "--out", "o"]))
    assert cfg.size == (64, 64) and cfg.crop_scale == (1.0, 1.0) and cfg.lr_milestones == ()


def test_a_set_without_validation_or_test_files_gets_its_parts_carved(tmp_path: Path, tiny_racing: Path) -> None:
    """The reference racing set ships training and test files only: validation is carved from
    the end of each training video; the reference drone set ships training and validation only:
    its validation file is the test part and validation is carved."""
    from compass.data.clips import CARVED_VALIDATION, split_clips
    from compass.tasks import get_task

    task = get_task("racing")
    files = task.annotations["seen"]
    whole = split_clips(tiny_racing, files, task.target, task.clip_len)
    assert whole.note == "" and whole.train and whole.val and whole.test
    ref = tmp_path / "reference"
    ref.mkdir()
    for name in (files[0], files[2]):
        (ref / name).write_bytes((tiny_racing / name).read_bytes())
    carved = split_clips(ref, files, task.target, task.clip_len)
    assert "carved" in carved.note and carved.test == whole.test
    train_frames = {f.image for c in carved.train for f in c}
    val_frames = {f.image for c in carved.val for f in c}
    assert val_frames and not train_frames & val_frames
    ann = json.loads((tiny_racing / files[0]).read_text())["ann"]
    per_video = {v: round(CARVED_VALIDATION * len(frames)) for v, frames in ann.items()}
    assert all(any(f.video == v for c in carved.val for f in c) for v, n in per_video.items() if n >= task.clip_len)
    (ref / files[2]).unlink()
    (ref / files[1]).write_bytes((tiny_racing / files[2]).read_bytes())
    drone_like = split_clips(ref, files, task.target, task.clip_len)
    assert "scored as the test part" in drone_like.note and drone_like.test == whole.test
