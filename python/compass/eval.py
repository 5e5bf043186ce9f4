"""``python -m compass.eval kitti GT EST``: evaluate a trajectory with the KITTI odometry metric."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from compass.errors import LoaderError
from compass.metrics.kitti import evaluate
from compass.metrics.trajectory import FORMATS, read_trajectory, to_kitti_lines, to_tum_lines
from compass.plots import plot_trajectory
from compass.utils.cli import nonneg_int


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compass.eval", description="Evaluate trajectories.")
    sub = parser.add_subparsers(dest="metric", required=True, metavar="METRIC")
    k = sub.add_parser("kitti", help="KITTI odometry metric (t_rel %%, r_rel deg/100 m over 100-800 m), ATE, RPE",
                       description="KITTI odometry metric over 100-800 m segments, ATE and RPE.")
    k.add_argument("gt", type=Path, help="ground-truth poses")
    k.add_argument("est", type=Path, help="estimated poses or motions")
    k.add_argument("--gt-format", default="kitti", choices=FORMATS, help="format of GT (default kitti: 3x4 per line)")
    k.add_argument("--est-format", default="kitti", choices=FORMATS,
                   help="format of EST: kitti, tum (stamp t q), tartanair (NED t q), motion (NED t rotvec per frame pair)")
    k.add_argument("--protocol", default="devkit", choices=["devkit", "reference"],
                   help="devkit: a start every 10 frames, mean over segments (official); reference: a start at every "
                   "frame, mean over lengths of per-length means (the COMPASS/TartanVO evaluator)")
    k.add_argument("--scale", default="none", choices=["none", "per-frame", "sim3"],
                   help="none; per-frame (each step set to the GT step length, as the reference test path); "
                   "sim3 (one 7-DoF Umeyama alignment; for monocular estimates)")
    k.add_argument("--first", type=nonneg_int, default=0, help="GT frame of the estimate's first pose (estimates that start late)")
    k.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    k.add_argument("--write", type=Path, default=None,
                   help="folder for the evaluated estimate (KITTI and TUM formats) and a PNG of GT against it")
    args = parser.parse_args(argv)
    try:
        gt, stamps = read_trajectory(args.gt, args.gt_format)
        est, est_stamps = read_trajectory(args.est, args.est_format)
        gt = gt[args.first : args.first + len(est)]
        result = evaluate(gt, est, args.protocol, args.scale)
    except (LoaderError, ValueError) as e:
        print(f"compass.eval: error: {e}", file=sys.stderr)
        return 2
    estimate = result.pop("estimate")
    if args.write is not None:
        args.write.mkdir(parents=True, exist_ok=True)
        (args.write / "estimate_kitti.txt").write_text(to_kitti_lines(estimate))
        times = est_stamps if est_stamps is not None else np.arange(len(estimate), dtype=float)
        (args.write / "estimate_tum.txt").write_text(to_tum_lines(estimate, times))
        plot_trajectory(np.linalg.inv(gt[0]) @ gt, estimate, args.write / "trajectory.png",
                        f"{args.est.name} [{args.protocol}, {args.scale}]", f"estimate ({args.scale})")
    if args.json:
        print(json.dumps(result))
    else:
        tag = f"[protocol={result['protocol']} scale={result['scale']}]"
        print(f"t_rel {result['t_rel']:.3f} % {tag}")
        print(f"r_rel {result['r_rel']:.3f} deg/100m {tag}")
        print(f"segments {result['segments']}")
        print(f"ATE {result['ate']:.4f} m, RPE-t {result['rpe_t']:.4f} m, RPE-R {result['rpe_r']:.4f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
