"""Visual odometry on the built-in KITTI set, DIS flow against exact flow, ONNX parity."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from compass.eval import main as evaluate_cli
from compass.finetune.__main__ import main
from compass.data.flow import dis_flow
from compass.finetune.vo import ensure_flow, ned_motions
from compass.synth.kitti import KittiSpec, ned_to_kitti, write_kitti


@pytest.fixture(scope="module")
def kitti(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = KittiSpec(sequences=11, frames=24, long_m=110.0, size=(32, 96))
    return write_kitti(tmp_path_factory.mktemp("vo"), spec, progress=False)


def test_vo_trains_and_scores_the_test_sequence(kitti: Path, tmp_path: Path) -> None:
    out = tmp_path / "vo"
    args = ["vo", "--data", str(kitti), "--out", str(out), "--train", "00,01,02,03", "--test", "09",
            "--size", "96x32", "--steps", "60", "--width", "0.125", "--batch-size", "8", "--lr", "1e-3",
            "--save-every", "30"]
    assert main(args) == 0
    losses = [float(r["loss"]) for r in csv.DictReader((out / "metrics.csv").open())]
    assert len(losses) == 60 and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert (out / "trajectory_09.png").is_file()
    results = json.loads((out / "results.json").read_text())
    assert results["checkpoint"].startswith("scratch") and Path(results["weights"]).is_file()
    # The checkpoint is chosen on the validation sequence (08 by default): its loss at every save.
    best = json.loads((out / "best.json").read_text())
    scored = [r for r in csv.DictReader((out / "metrics.csv").open()) if r["val_loss"]]
    assert len(scored) == 2 and best["value"] == min(float(r["val_loss"]) for r in scored) and best["metric"] == "val_loss"
    # The run folder means that checkpoint to every command that takes one (it used to mean the newest).
    from compass.checkpoint import resolve_checkpoint

    assert resolve_checkpoint(out) == out / "checkpoints" / f"step_{best['step']:07d}.safetensors"
    assert results["weights"].endswith(f"step_{best['step']:07d}.safetensors") and "validation" in results["chosen"]
    assert "per-frame" in results["scale"]
    for protocol in ("devkit", "reference"):
        r = results["09"][protocol]
        assert r["protocol"] == protocol and r["scale"] == "per-frame" and r["segments"] > 0
        assert np.isfinite(r["t_rel"]) and np.isfinite(r["r_rel"])
        # The written motions, scored by compass.eval, give the numbers of results.json.
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = evaluate_cli(["kitti", str(kitti / "poses/09.txt"), str(out / results["09"]["motions"]), "--est-format",
                                 "motion", "--protocol", protocol, "--align", "per-frame", "--json"])
        assert code == 0
        again = json.loads(buf.getvalue())
        for key in ("t_rel", "r_rel", "ate", "segments"):
            assert again[key] == pytest.approx(r[key], rel=1e-4, abs=1e-6), key
    # The scored trajectory in KITTI and TUM formats: what compass.eval reads back.
    from compass.metrics.trajectory import read_trajectory

    kitti_poses, _ = read_trajectory(out / "estimate_09_kitti.txt", "kitti")
    tum_poses, stamps = read_trajectory(out / "estimate_09_tum.txt", "tum")
    assert stamps is not None and len(stamps) == len(kitti_poses) == results["09"]["frames"]
    np.testing.assert_allclose(kitti_poses, tum_poses, atol=1e-4)


def test_vo_resume_continues_the_run(kitti: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["vo", "--data", str(kitti), "--train", "00,01", "--test", "09", "--size", "96x32", "--width", "0.125",
            "--batch-size", "4", "--save-every", "3", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "full"), "--steps", "6"]) == 0
    assert main([*base, "--out", str(tmp_path / "cut"), "--steps", "3"]) == 0
    assert main([*base, "--out", str(tmp_path / "cut"), "--steps", "6"]) == 0
    full = [float(r["loss"]) for r in csv.DictReader((tmp_path / "full/metrics.csv").open())]
    cut = [float(r["loss"]) for r in csv.DictReader((tmp_path / "cut/metrics.csv").open())]
    assert cut == full
    # Another learning rate is another run: refused, naming it, the folder left as it was.
    config = (tmp_path / "cut/config.json").read_text()
    assert main([*base, "--out", str(tmp_path / "cut"), "--steps", "6", "--lr", "0.001"]) == 2
    assert "lr: 0.0002 there, 0.001 here" in capsys.readouterr().err
    assert (tmp_path / "cut/config.json").read_text() == config


def test_vo_records_no_amp_and_the_commit(kitti: Path, tmp_path: Path) -> None:
    import json

    from compass.utils.provenance import git_commit

    out = tmp_path / "fp32"
    assert main(["vo", "--data", str(kitti), "--train", "00", "--test", "09", "--val", "", "--size", "96x32",
                 "--width", "0.125", "--batch-size", "4", "--steps", "1", "--quiet", "--no-amp", "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["amp"] is False
    sidecars = sorted((out / "checkpoints").glob("*.json"))
    assert sidecars and json.loads(sidecars[-1].read_text())["git"] == git_commit()


def test_motion_targets_are_in_the_ned_body_frame() -> None:
    # A camera driving forward (NED +x) and turning right: translation +x, yaw rate about +z.
    yaw = np.deg2rad(2.0)
    poses_ned = np.array([[0, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]], float)
    rows = ned_to_kitti(poses_ned)
    cam = np.tile(np.eye(4), (2, 1, 1))
    cam[:, :3, :] = rows.reshape(-1, 3, 4)
    m = ned_motions(cam)[0]
    np.testing.assert_allclose(m[:3], [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(m[3:], [0, 0, yaw], atol=1e-9)


def test_dis_flow_agrees_with_the_exact_flow(kitti: Path, tmp_path: Path) -> None:
    seq = kitti / "sequences" / "00"
    errors = []
    for t in range(2, 20, 4):
        a, b = (cv2.cvtColor(cv2.imread(str(seq / f"image_2/{i:06d}.png")), cv2.COLOR_BGR2RGB) for i in (t, t + 1))
        exact = np.load(seq / f"flow/{t:06d}_{t + 1:06d}_flow.npy")
        mask = np.load(seq / f"flow/{t:06d}_{t + 1:06d}_mask.npy")
        errors.append(np.hypot(*(dis_flow(a, b) - exact).transpose(2, 0, 1))[mask == 0])
    # Documented tolerance: the median end-point error of DIS (medium preset) on the built-in
    # world is under 1 px at this size (about 0.45 px measured); its tails are larger.
    assert np.median(np.concatenate(errors)) < 1.0
    # An image-only sequence gets DIS flow files.
    only = tmp_path / "sequences" / "00"
    (only / "image_2").mkdir(parents=True)
    for i in range(3):
        (only / "image_2" / f"{i:06d}.png").write_bytes((seq / f"image_2/{i:06d}.png").read_bytes())
    assert ensure_flow(tmp_path, "00") == 2 and ensure_flow(tmp_path, "00") == 0
    assert np.load(only / "flow/000000_000001_flow.npy").shape == (32, 96, 2)


def test_onnx_export_matches_torch(tmp_path: Path) -> None:
    pytest.importorskip("onnx")
    from compass import checkpoint as ckpt
    from compass.export import export_onnx
    from compass.methods import method_config
    from compass.models.encoders import create_encoder
    from compass.models.graph import MultimodalGraph

    enc = create_encoder("resnet18_2d3d", "flow", width=0.125)
    diff = export_onnx(enc, torch.randn(2, 2, 1, 32, 64), tmp_path / "flow.onnx")
    assert (tmp_path / "flow.onnx").is_file()
    if diff is not None:  # onnxruntime installed
        assert diff < 1e-4
    model = MultimodalGraph(method_config("compass", width=0.125))
    path = ckpt.save_checkpoint(tmp_path / "c", 1, model, {"config": {"width": 0.125}}, {"step": 1})
    assert main(["export", "--checkpoint", str(path), "--modality", "rgb", "--size", "32x32", "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "encoder_rgb.onnx").stat().st_size > 10_000


def test_vo_on_sequences_without_poses_says_what_is_missing(kitti: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A KITTI folder without ground truth (the odometry test sequences ship none): one line that
    names what VO needs and which sequences have it, no traceback, nothing written."""
    import shutil

    root = tmp_path / "kitti"
    shutil.copytree(kitti, root)
    for seq in ("01", "09"):
        (root / "poses" / f"{seq}.txt").unlink()
    args = ["vo", "--data", str(root), "--out", str(tmp_path / "vo"), "--size", "96x32", "--steps", "2"]
    assert main([*args, "--train", "00,01", "--test", "09"]) == 2
    err = capsys.readouterr().err
    assert "no ground-truth poses" in err and "01, 09" in err and "Traceback" not in err
    assert not (tmp_path / "vo").exists() or not any((tmp_path / "vo").rglob("*.safetensors"))
    assert main([*args, "--train", "00", "--val", "", "--test", "42"]) == 2
    err = capsys.readouterr().err
    assert "not in the data: --test 42" in err and "Sequences with poses here: 00, 02" in err


def test_verify_says_which_sequences_can_serve_visual_odometry(kitti: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    from compass.data.verify import main as verify_main

    root = tmp_path / "kitti"
    shutil.copytree(kitti, root, ignore=shutil.ignore_patterns("0[2-9]*", "1*"))
    (root / "poses" / "01.txt").unlink()
    assert verify_main([str(root), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    after = {lines[i].split()[1]: lines[i + 1] for i in range(len(lines) - 1) if lines[i].startswith("ok")}
    assert "serves: vo" in after["00"] and "vo" not in after["01"].split("serves:")[1].split("(")[0]
    assert "no poses: visual odometry" in after["01"]


def test_vo_on_tartanair_layout_by_full_ids_with_flow_derived_from_depth(tmp_path: Path) -> None:
    """VO on TartanAir-layout trajectories: named by their full ids (the last part, P000, is not
    unique there), NED poses turned into the camera convention, and, without flow files, flow
    derived from depth and poses rather than DIS written next to the data."""
    import shutil

    from compass.finetune.vo import _poses
    from compass.data.loader import open_dataset
    from tests.conftest import write_tartanair

    root = write_tartanair(tmp_path / "tartanair", frames=13)
    for flow in root.glob("*/*/*/flow"):
        shutil.rmtree(flow)
    out = tmp_path / "vo"
    assert main(["vo", "--data", str(root), "--out", str(out), "--train", "office/Easy/P000,ocean/Easy/P000",
                 "--val", "office/Hard/P001", "--test", "ocean/Hard/P001", "--size", "32x24", "--steps", "4",
                 "--width", "0.125", "--batch-size", "4", "--save-every", "2", "--threads", "1", "--quiet"]) == 0
    assert not list(root.glob("*/*/*/flow"))  # derived in the loader, no DIS files written
    results = json.loads((out / "results.json").read_text())
    assert results["ocean/Hard/P001"]["estimate"] == "estimate_ocean_Hard_P001_kitti.txt"
    assert (out / "estimate_ocean_Hard_P001_kitti.txt").is_file()
    # The fixture moves along NED x (forward): in the camera convention that is z.
    ds = open_dataset(root, trajectories=["office/Easy/P000"])
    poses = _poses(ds, 0)
    step = poses[1, :3, 3] - poses[0, :3, 3]
    assert abs(step[2]) > abs(step[0]) and abs(step[2]) > abs(step[1])
