"""The KITTI odometry metric on hand-built trajectories with known answers, the readers, and
the authors' published scores on real KITTI 09/10 (from the folder COMPASS_KITTI_REAL names)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compass.errors import ParseError
from compass.metrics.kitti import evaluate, kitti_errors
from compass.geometry import matrix_to_quat
from compass.metrics.trajectory import cam_to_ned, read_trajectory, to_kitti_lines, to_tum_lines

# The authors' KITTI 09/10 trajectories and score files; .ci/run sets it when they are at hand.
REAL = Path(os.environ.get("COMPASS_KITTI_REAL", "/nonexistent"))


def straight(n: int = 1201, step: float = 1.0) -> np.ndarray:
    """Poses driving straight along camera z, `step` m per frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step * np.arange(n)
    return poses


def yaw_drift(n: int, deg_per_m: float) -> np.ndarray:
    """Straight in the camera's own frame, with a heading error growing by `deg_per_m` per m."""
    poses = [np.eye(4)]
    a = math.radians(deg_per_m)
    step = np.eye(4)
    step[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    step[2, 3] = 1.0
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return np.array(poses)


@pytest.mark.parametrize("protocol", ["devkit", "reference"])
def test_identical_trajectories_score_zero(protocol: str) -> None:
    gt = straight()
    r = evaluate(gt, gt.copy(), protocol)
    assert r["t_rel"] == pytest.approx(0, abs=1e-9) and r["r_rel"] == pytest.approx(0, abs=1e-9) and r["ate"] < 1e-9


@pytest.mark.parametrize("protocol", ["devkit", "reference"])
def test_a_one_percent_scale_drift(protocol: str) -> None:
    # 0.1 m steps: a segment ends within 0.1 m past its nominal length (the metric divides by
    # the nominal length, as the devkit does), so t_rel is 1 % to within 0.1 %.
    gt = straight(12001, step=0.1)
    est = straight(12001, step=0.101)
    assert evaluate(gt, est, protocol, "none")["t_rel"] == pytest.approx(1.0, rel=1.5e-3)
    assert evaluate(gt, est, protocol, "sim3")["t_rel"] == pytest.approx(0.0, abs=1e-6)
    assert evaluate(gt, est, protocol, "per-frame")["t_rel"] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("protocol", ["devkit", "reference"])
def test_a_constant_yaw_error_per_metre(protocol: str) -> None:
    gt = straight()
    est = yaw_drift(len(gt), deg_per_m=0.01)  # 1 degree per 100 m
    r = kitti_errors(gt, est, protocol)
    # As above, a segment spans its length plus at most one 1 m step.
    assert r["r_rel"] == pytest.approx(1.0, rel=1.2e-2) and r["r_rel"] >= 1.0


def test_protocols_differ_in_segments_and_averaging() -> None:
    gt = straight(1001)
    devkit = kitti_errors(gt, gt, "devkit")
    reference = kitti_errors(gt, gt, "reference")
    # Every 10th frame against every frame; lengths 100..800 m on a 1000 m path.
    # A segment of L m ends at the first frame strictly beyond L: frame start + L + 1.
    assert devkit["segments"] == sum(len(range(0, 1001 - L - 1, 10)) for L in range(100, 900, 100))
    assert reference["segments"] == sum(1001 - L - 1 for L in range(100, 900, 100))
    with pytest.raises(ValueError, match="no 100 m segment"):
        kitti_errors(straight(50), straight(50))
    with pytest.raises(ValueError, match="protocol"):
        kitti_errors(gt, gt, "other")


def test_readers_of_each_format(tmp_path: Path) -> None:
    gt = yaw_drift(20, 2.0)
    (tmp_path / "a.kitti").write_text(to_kitti_lines(gt))
    (tmp_path / "a.tum").write_text(to_tum_lines(gt, np.arange(20) * 0.1))
    ned = cam_to_ned(gt)
    q = matrix_to_quat(ned[:, :3, :3])
    (tmp_path / "a.ned").write_text("".join(" ".join(map(str, (*p[:3, 3], *qq))) + "\n" for p, qq in zip(ned, q)))
    m = np.linalg.inv(ned[:-1]) @ ned[1:]
    rot = []
    for r in m[:, :3, :3]:
        angle = math.acos(max(-1, min(1, (np.trace(r) - 1) / 2)))
        axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle)) if angle > 1e-9 else np.zeros(3)
        rot.append(axis * angle)
    (tmp_path / "a.motion").write_text("".join(" ".join(map(str, (*t[:3, 3], *rv))) + "\n" for t, rv in zip(m, rot)))
    for fmt, name in (("kitti", "a.kitti"), ("tum", "a.tum"), ("tartanair", "a.ned"), ("motion", "a.motion")):
        poses, stamps = read_trajectory(tmp_path / name, fmt)
        np.testing.assert_allclose(poses, gt, atol=1e-5, err_msg=fmt)
        assert (stamps is not None) == (fmt == "tum")
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ParseError, match="bad.txt:1"):
        read_trajectory(tmp_path / "bad.txt", "kitti")


@pytest.mark.skipif(not REAL.is_dir(), reason="COMPASS_KITTI_REAL names no folder of real KITTI files")
@pytest.mark.parametrize(("seq", "ate", "r_deg_per_m", "t_frac"), [("09", 4.4442, 0.0065, 0.0166), ("10", 4.4196, 0.0125, 0.0421)])
def test_reference_protocol_reproduces_the_authors_scores(seq: str, ate: float, r_deg_per_m: float, t_frac: float) -> None:
    gt, _ = read_trajectory(REAL / f"gt_{seq}.txt", "kitti")
    est, _ = read_trajectory(REAL / f"compass_17_7_kitti_{seq}_motion.txt", "motion")
    r = evaluate(gt, est, "reference", "per-frame")
    # The authors' files print deg/m and m/m with 4 decimals; we report deg/100 m and %.
    assert r["r_rel"] / 100 == pytest.approx(r_deg_per_m, abs=5e-5)
    assert r["t_rel"] / 100 == pytest.approx(t_frac, abs=5e-5)
    assert r["ate"] == pytest.approx(ate, abs=5e-5)
    devkit = evaluate(gt, est, "devkit", "per-frame")
    assert devkit["segments"] < r["segments"] / 5


def test_cli_json(tmp_path: Path) -> None:
    gt = straight(300, 1.0)
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "est.txt").write_text(to_kitti_lines(straight(300, 1.01)))
    out = subprocess.run([sys.executable, "-m", "compass.eval", "kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"),
                          "--json", "--write", str(tmp_path / "w")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert {"t_rel", "r_rel", "protocol", "scale", "segments", "ate"} <= set(result)
    assert result["t_rel"] == pytest.approx(1.0, rel=1e-2) and result["protocol"] == "devkit"
    assert (tmp_path / "w/estimate_tum.txt").is_file() and (tmp_path / "w/trajectory.png").is_file()
    lines = subprocess.run([sys.executable, "-m", "compass.eval", "kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"),
                            "--align", "sim3"], capture_output=True, text=True).stdout
    assert "[protocol=devkit scale=sim3]" in lines and "t_rel 0.000 %" in lines
    bad = subprocess.run([sys.executable, "-m", "compass.eval", "kitti", str(tmp_path / "none.txt"), str(tmp_path / "est.txt")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "none.txt" in bad.stderr
