"""``python -m compass.data.verify``, and leaving damaged trajectories out of training."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader
from compass.data.verify import main, verify
from compass.errors import ParseError


def test_a_clean_dataset_passes(tartanair: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tartanair), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.count("ok     ") == 4 and "0 damaged" in out


def test_each_kind_of_damage_is_reported_with_its_file(tartanair_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    easy0, hard1 = tartanair_copy / "office/Easy/P000", tartanair_copy / "office/Hard/P001"
    (tartanair_copy / "ocean/Easy/P000/pose_left.txt").write_text("1 2 3\n")  # a broken pose file
    depth = np.load(easy0 / "depth_left/000002_left_depth.npy")
    depth[0, 0] = np.nan
    np.save(easy0 / "depth_left/000002_left_depth.npy", depth)
    np.save(easy0 / "flow/000001_000002_mask.npy", np.full((24, 32), 7, np.uint8))
    cv2.imwrite(str(hard1 / "image_left/000004_left.png"), np.zeros((12, 16, 3), np.uint8))
    np.save(hard1 / "seg_left/000003_left_seg.npy", np.zeros((24, 32), np.float64))
    pipe = hard1 / "depth_left/000005_left_depth.npy"
    pipe.unlink()
    os.mkfifo(pipe)
    assert main([str(tartanair_copy), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert sorted(report["damaged"]) == ["ocean/Easy/P000", "office/Easy/P000", "office/Hard/P001"]
    problems = {t["id"]: " | ".join(t["problems"]) for t in report["trajectories"]}
    assert "pose_left.txt" in problems["ocean/Easy/P000"] and "cannot be indexed" in problems["ocean/Easy/P000"]
    assert "000002_left_depth.npy: 1 NaN" in problems["office/Easy/P000"]
    assert "000001_000002_mask.npy: flow mask values [7]" in problems["office/Easy/P000"]
    assert "000004_left.png: 12x16, the stream's first file is 24x32" in problems["office/Hard/P001"]
    assert "000003_left_seg.npy" in problems["office/Hard/P001"] and "<f8" in problems["office/Hard/P001"]
    assert "000005_left_depth.npy" in problems["office/Hard/P001"] and "not a regular file" in problems["office/Hard/P001"]
    assert report["summary"]["trajectories"] == 4
    # Headers only: the value problems are not looked for, the others still are.
    quick = verify(tartanair_copy, values=False)
    found = " | ".join(p for t in quick["trajectories"] for p in t["problems"])
    assert "NaN" not in found and "12x16" in found


def test_damaged_trajectories_can_be_left_out(tartanair_copy: Path, tmp_path: Path) -> None:
    (tartanair_copy / "ocean/Easy/P000/pose_left.txt").write_text("not a pose\n")
    with pytest.raises(ParseError, match="pose_left.txt"):
        _loader.Dataset(tartanair_copy)
    skipping = _loader.Dataset(tartanair_copy, on_error="skip")
    assert len(skipping) == 3 and [s[0] for s in skipping.skipped] == ["ocean/Easy/P000"]
    assert "pose_left.txt" in skipping.skipped[0][1]
    excluded = _loader.Dataset(tartanair_copy, exclude=verify(tartanair_copy)["damaged"])
    assert len(excluded) == 3 and not excluded.skipped
    with pytest.raises(ValueError, match="on_error"):
        _loader.Dataset(tartanair_copy, on_error="ignore")
    # Pretraining goes on without the damaged trajectory.
    from compass.pretrain import main as pretrain

    tiny = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet", "--probe-every", "0"]
    out = tmp_path / "run"
    assert pretrain(["--data", str(tartanair_copy), "--out", str(out), "--max-steps", "1", "--on-error", "skip", *tiny]) == 0
    assert json.loads((out / "config.json").read_text())["data"]["loader"]["on_error"] == "skip"


def test_a_missing_root_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_five_kinds_of_damage_in_one_trajectory_are_all_named(tartanair_copy: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """A missing flow file makes the streams disagree, so the index refuses the trajectory; the
    folder is still walked and every other problem in it is named too."""
    t = tartanair_copy / "office/Easy/P000"
    png = t / "image_left/000003_left.png"
    png.write_bytes(png.read_bytes()[:1000])  # truncated: the header is intact
    (t / "depth_left/000001_left_depth.npy").write_bytes(b"")  # empty
    np.save(t / "depth_left/000002_left_depth.npy", np.ones((24, 32), np.float64))  # float64
    lying = t / "depth_left/000004_left_depth.npy"
    lying.write_bytes(lying.read_bytes()[:300])  # the header promises 24x32 float32
    (t / "flow/000005_000006_flow.npy").unlink()  # missing
    assert main([str(tartanair_copy), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["damaged"] == ["office/Easy/P000"]
    problems = next(x for x in report["trajectories"] if x["id"] == "office/Easy/P000")["problems"]
    found = " | ".join(problems)
    for name in ("000003_left.png", "000001_left_depth.npy", "000002_left_depth.npy", "000004_left_depth.npy",
                 "000005_000006_flow.npy"):
        assert name in found, (name, problems)
    assert "000005_000006_flow.npy: missing" in found and "cannot be indexed" in found
    assert "dtype float64" in found or "<f8" in found
    # The others say what they hold, what can be derived and what can train on them.
    clean = next(x for x in report["trajectories"] if x["id"] == "office/Hard/P001")
    assert clean["ok"] and clean["frames"]["flow"] == 8 and "compass" in clean["presets"]


def test_streams_that_can_be_derived_and_the_presets_they_allow(tartanair_copy: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    for flow in tartanair_copy.glob("*/*/*/flow"):
        shutil.rmtree(flow)
    for depth in tartanair_copy.glob("ocean/*/*/depth_left"):
        shutil.rmtree(depth)
    report = verify(tartanair_copy)
    assert report["ok"]
    by_id = {t["id"]: t for t in report["trajectories"]}
    assert by_id["office/Easy/P000"]["derivable"] == ["flow", "flow_mask"]
    assert "compass" in by_id["office/Easy/P000"]["presets"]
    assert by_id["ocean/Easy/P000"]["derivable"] == [] and "compass" not in by_id["ocean/Easy/P000"]["presets"]
    assert "rgb" in by_id["ocean/Easy/P000"]["presets"]
    assert main([str(tartanair_copy), "--quiet"]) == 0
    assert "derivable: flow, flow_mask; trains: " in capsys.readouterr().out
