"""``compass.eval``: pairing by timestamps, refused mismatches, RPE's pairs, ATE's alignment."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from compass.eval import main
from compass.metrics.kitti import rpe
from compass.metrics.trajectory import associate, to_kitti_lines, to_tum_lines

REAL = Path(os.environ.get("COMPASS_KITTI_REAL", "/nonexistent"))


def curve(n: int, drift_deg_per_m: float = 0.0) -> np.ndarray:
    """A gently turning path, 1 m per frame, with an optional heading error."""
    poses, p = [], np.eye(4)
    for k in range(n):
        poses.append(p.copy())
        a = math.radians(0.2 + drift_deg_per_m)
        step = np.eye(4)
        step[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        step[2, 3] = 1.0
        p = p @ step
    return np.array(poses)


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_tum_estimate_that_starts_late_is_paired_by_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n, start = 400, 31
    times = np.arange(n) * 0.1036 + 0.0004 * np.sin(np.arange(n))  # irregular, as KITTI's
    gt = curve(n)
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "times.txt").write_text("".join(f"{t:e}\n" for t in times))
    est = curve(n)[start:]  # the same path, known from frame 31 on, stamped 2 ms late
    (tmp_path / "est.txt").write_text(to_tum_lines(est, times[start:] + 0.002))
    code, out, _ = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--est-format", "tum",
                        "--gt-times", str(tmp_path / "times.txt"), "--json"], capsys)
    assert code == 0
    result = json.loads(out)
    assert "369 of 369" in result["paired"] and "GT frames 31..399" in result["paired"]
    # (Both files hold 7 digits: arccos near 1 turns that into about 0.005 deg/100 m.)
    assert result["t_rel"] == pytest.approx(0, abs=1e-3) and result["r_rel"] == pytest.approx(0, abs=0.02)
    # Without the times the lengths disagree: refused, saying what to pass.
    code, _, err = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--est-format", "tum"], capsys)
    assert code == 2 and "369 poses" in err and "--first" in err and "--gt-times" in err
    # Pairing frame by frame with --first gives the same score.
    code, out, _ = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--est-format", "tum",
                        "--first", str(start), "--json"], capsys)
    assert code == 0 and json.loads(out)["t_rel"] == pytest.approx(0, abs=1e-3)


def test_association_keeps_pairs_within_the_tolerance_once() -> None:
    gt = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    est = np.array([0.099, 0.101, 0.25, 0.401, 0.9])
    gi, ei = associate(gt, est, max_diff=0.01)
    assert gi.tolist() == [1, 4] and ei.tolist() == [0, 3]


def test_bad_inputs_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt = curve(300)
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "long.txt").write_text(to_kitti_lines(curve(350)))
    (tmp_path / "short.txt").write_text(to_kitti_lines(curve(250)))
    (tmp_path / "far.txt").write_text(to_tum_lines(gt, np.arange(300) + 1000.0))
    (tmp_path / "times.txt").write_text("".join(f"{t}\n" for t in np.arange(300) * 0.1))
    (tmp_path / "times_bad.txt").write_text("0.0\n0.1\n")
    g = str(tmp_path / "gt.txt")
    cases = [
        ([g, str(tmp_path / "long.txt")], "longer than the ground truth"),
        ([g, str(tmp_path / "short.txt")], "pass --first N"),
        ([g, str(tmp_path / "short.txt"), "--first", "5000"], "--first 5000 is beyond"),
        ([g, str(tmp_path / "far.txt"), "--est-format", "tum", "--gt-times", str(tmp_path / "times.txt")], "no estimated pose is within"),
        ([g, str(tmp_path / "far.txt"), "--est-format", "tum", "--gt-times", str(tmp_path / "times_bad.txt")],
         "2 ground-truth timestamps for 300"),
        ([g, str(tmp_path / "far.txt"), "--est-format", "tum", "--gt-times", str(tmp_path / "times.txt"), "--first", "3"],
         "--first is for"),
        ([g, str(tmp_path / "missing.txt")], "missing.txt"),
    ]
    for argv, message in cases:
        code, _, err = run(["kitti", *argv], capsys)
        assert code == 2 and message in err, (argv, err)


def test_rpe_pairs_and_ate_alignment_are_stated(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt, est = curve(300), curve(300, drift_deg_per_m=0.01)
    t, r, what = rpe(gt, est, delta=1)
    assert r == pytest.approx(0.01, rel=1e-3) and what == "every pair 1 frame apart"
    t5, r5, what5 = rpe(gt, est, delta=5)
    assert r5 == pytest.approx(0.05, rel=1e-3) and "5 frames" in what5
    _, _, random_pairs = rpe(gt, est, pairs=100)
    assert random_pairs == "100 random frame pairs (seed 0)"
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "est.txt").write_text(to_kitti_lines(est))
    code, out, _ = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--align", "sim3"], capsys)
    assert code == 0 and "sim(3), 7-DoF Umeyama" in out and "mean over every pair 1 frame apart" in out


@pytest.mark.skipif(not REAL.is_dir(), reason="COMPASS_KITTI_REAL names no folder of real KITTI files")
@pytest.mark.parametrize(("seq", "rpe_r_rad", "rpe_t_m"), [("09", 0.0451, 9.4443), ("10", 0.0657, 12.1267)])
def test_reference_rpe_is_what_the_authors_score_files_hold(seq: str, rpe_r_rad: float, rpe_t_m: float,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["kitti", str(REAL / f"gt_{seq}.txt"), str(REAL / f"compass_17_7_kitti_{seq}_motion.txt"),
                        "--est-format", "motion", "--protocol", "reference", "--align", "per-frame", "--json"], capsys)
    result = json.loads(out)
    # 10,000 random pairs there (unseeded) and here (seeded): within the sampling spread.
    assert math.radians(result["rpe_r"]) == pytest.approx(rpe_r_rad, rel=0.05)
    assert result["rpe_t"] == pytest.approx(rpe_t_m, rel=0.05)


@pytest.mark.skipif(not REAL.is_dir(), reason="COMPASS_KITTI_REAL names no folder of real KITTI files")
def test_orbslam_10_is_paired_by_its_timestamps(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["kitti", str(REAL / "gt_10.txt"), str(REAL / "orbslam_wo_lc_10_tum.txt"), "--est-format", "tum",
                        "--gt-times", str(REAL / "times_10.txt"), "--align", "sim3", "--json"], capsys)
    result = json.loads(out)
    assert code == 0 and "GT frames 31..1200" in result["paired"]
    assert result["r_rel"] == pytest.approx(0.287, abs=5e-4)


def test_out_holds_tum_files_with_the_sequences_times_and_the_ground_truth(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    n, start = 300, 20
    gt, est = curve(n), curve(n, drift_deg_per_m=0.01)
    times = 0.1034 * np.arange(n) + 5.0
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    (tmp_path / "est.txt").write_text(to_tum_lines(est[start:], times[start:]))
    out = tmp_path / "scored"
    code, text, _ = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--est-format", "tum",
                         "--gt-times", str(tmp_path / "times.txt"), "--out", str(out)], capsys)
    assert code == 0
    est_tum = np.loadtxt(out / "estimate_tum.txt")
    gt_tum = np.loadtxt(out / "groundtruth_tum.txt")
    np.testing.assert_allclose(est_tum[:, 0], times[start:], atol=1e-6)
    np.testing.assert_array_equal(gt_tum[:, 0], est_tum[:, 0])
    np.testing.assert_allclose(gt_tum[:, 1:4], (np.linalg.inv(gt[start]) @ gt[start:])[:, :3, 3], atol=1e-3)
    assert len(np.loadtxt(out / "groundtruth_kitti.txt")) == n - start
    # The devkit's table: one row per length the path allows, and ATE's spread beside its RMSE.
    assert "length (m)  t_rel (%)" in text
    assert all(f"\n{length:>10}  " in text for length in (100, 200))
    assert "median" in text and "max" in text


def test_a_short_path_gets_ate_and_rpe_and_an_unscaled_estimate_a_hint(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    gt = curve(60)
    est = gt.copy()
    est[:, :3, 3] *= 0.3  # up to scale, as a monocular estimate
    (tmp_path / "gt.txt").write_text(to_kitti_lines(gt))
    (tmp_path / "est.txt").write_text(to_kitti_lines(est))
    code, out, err = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--json"], capsys)
    result = json.loads(out)
    assert code == 0 and result["t_rel"] is None and "no 100 m segment" in result["note"]
    assert result["ate"] > 0 and result["rpe_t"] > 0 and result["ate_max"] >= result["ate_median"]
    assert "--align" in result["hint"] and result["path_ratio"] == pytest.approx(0.3, rel=1e-3)
    code, out, err = run(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--align", "sim3"], capsys)
    assert code == 0 and "t_rel, r_rel n/a" in out and "hint" not in err
    assert "ATE 0.0000 m" in out
