"""``python -m compass.eval kitti GT EST``: evaluate a trajectory with the KITTI odometry metric.

RPE is the mean over frame pairs (i, j) of the translation (m) and rotation (deg) of
``inv(inv(G_i) G_j) inv(E_i) E_j``: consecutive frames by default (``--rpe-delta``), or 10,000
random pairs with ``--protocol reference`` (what the authors' score files hold; their rotation is
in radians). ATE is the RMSE (m) of positions after a rigid alignment, or a sim(3) one with
``--align sim3`` (the output says which), with its mean, median and maximum. The KITTI errors are
printed per segment length as the devkit does; a path under 100 m has none, and still gets ATE
and RPE. An estimate whose path is far from the ground truth's length, scored without
``--align``, gets a hint: an up-to-scale estimate needs ``--align per-frame`` or ``sim3``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from compass.errors import LoaderError
from compass.metrics.kitti import evaluate
from compass.metrics.trajectory import FORMATS, MAX_RPE_PAIRS, associate, read_times, read_trajectory, to_kitti_lines, to_tum_lines
from compass.plots import plot_trajectory
from compass.utils.cli import Parser, Renamed, fail, nonneg_int, positive_float, positive_int
from compass.utils.files import write_text_atomic


def _rpe_pairs(text: str) -> int:
    value = positive_int(text)
    if value > MAX_RPE_PAIRS:
        raise argparse.ArgumentTypeError(f"at most {MAX_RPE_PAIRS:,} pairs (about 100 bytes each), got {value:,}")
    return value


def pair_up(gt: np.ndarray, gt_stamps: np.ndarray | None, est: np.ndarray, est_stamps: np.ndarray | None,
            first: int, max_diff: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    """The ground-truth and estimated poses that belong together: by timestamp when both sides
    have them, else frame by frame from GT frame `first`. Returns both, the times of the pairs
    (the ground truth's where it has them, else the estimate's, else None) and a sentence
    saying how they were paired.

    Raises:
        ValueError: Nothing can be paired, or the lengths disagree; the message says what to pass.
    """
    if gt_stamps is not None and len(gt_stamps) != len(gt):
        raise ValueError(f"{len(gt_stamps)} ground-truth timestamps for {len(gt)} poses")
    if gt_stamps is not None and est_stamps is not None:
        if first:
            raise ValueError("--first is for estimates without timestamps; these are paired by time")
        gi, ei = associate(gt_stamps, est_stamps, max_diff)
        if len(gi) < 2:
            raise ValueError(f"no estimated pose is within {max_diff} s of a ground-truth one (the estimate's "
                             f"stamps run {est_stamps.min():.3f}..{est_stamps.max():.3f} s, the ground truth's "
                             f"{gt_stamps.min():.3f}..{gt_stamps.max():.3f} s): check --gt-times or raise --max-diff")
        how = (f"paired by timestamp: {len(gi)} of {len(est)} estimated poses within {max_diff} s of a ground-truth pose "
               f"(GT frames {gi.min()}..{gi.max()})")
        return gt[gi], est[ei], gt_stamps[gi], how
    if not 0 <= first < len(gt):
        raise ValueError(f"--first {first} is beyond the ground truth's {len(gt)} poses")
    rest = len(gt) - first
    if len(est) != rest:
        hint = ("pass --first N, the GT frame of the estimate's first pose" if len(est) < rest
                else "the estimate is longer than the ground truth: check that both are the same sequence")
        stamps = (" or, for a TUM estimate, the ground truth's times (--gt-times times.txt) to pair by timestamp"
                  if est_stamps is not None and gt_stamps is None else "")
        raise ValueError(f"the estimate has {len(est)} poses, the ground truth {rest} from frame {first}: {hint}{stamps}")
    times = gt_stamps[first:] if gt_stamps is not None else est_stamps
    return gt[first:], est, times, f"paired frame by frame from GT frame {first} ({len(est)} poses)"


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m compass.eval", description="Evaluate trajectories.")
    sub = parser.add_subparsers(dest="metric", required=True, metavar="METRIC")
    k = sub.add_parser("kitti", help="KITTI odometry metric (t_rel %%, r_rel deg/100 m over 100-800 m), ATE, RPE",
                       description="KITTI odometry metric over 100-800 m segments, ATE and RPE. Poses are paired by "
                       "timestamp when both sides have them (a TUM estimate, and a TUM ground truth or --gt-times), "
                       "else frame by frame from --first.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    k.add_argument("gt", type=Path, help="ground-truth poses")
    k.add_argument("est", type=Path, help="estimated poses or motions")
    k.add_argument("--gt-format", default="kitti", choices=FORMATS, help="format of GT (kitti: 3x4 per line)")
    k.add_argument("--est-format", default="kitti", choices=FORMATS,
                   help="format of EST: kitti, tum (stamp t q), tartanair (NED t q), motion (NED t rotvec per frame pair)")
    k.add_argument("--gt-times", type=Path, default=None,
                   help="timestamps of the ground truth (KITTI times.txt), to pair a TUM estimate by time")
    k.add_argument("--max-diff", type=positive_float, default=0.01,
                   help="largest time difference (s) of a pair when pairing by timestamp")
    k.add_argument("--protocol", default="devkit", choices=["devkit", "reference"],
                   help="devkit: a start every 10 frames, mean over segments (official); reference: a start at every "
                   "frame, mean over lengths of per-length means (the COMPASS/TartanVO evaluator)")
    k.add_argument("--scale", dest="align", action=Renamed, new="--align", choices=["none", "per-frame", "sim3"])
    k.add_argument("--align", default="none", choices=["none", "per-frame", "sim3"],
                   help="none; per-frame (each step set to the GT step length, as the reference test path); "
                   "sim3 (one 7-DoF Umeyama alignment; for monocular estimates)")
    k.add_argument("--first", type=nonneg_int, default=0,
                   help="GT frame of the estimate's first pose (an estimate without timestamps that starts late)")
    k.add_argument("--rpe-delta", type=positive_int, default=None,
                   help="RPE over pairs of frames this far apart (default: 1 with --protocol devkit)")
    k.add_argument("--rpe-pairs", type=_rpe_pairs, default=None,
                   help="RPE over this many random frame pairs instead (default: 10000 with --protocol reference, as "
                   "the authors' score files)")
    k.add_argument("--seed", type=nonneg_int, default=0, help="seed of the random RPE pairs (default 0)")
    k.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    k.add_argument("--quiet", action="store_true", help="one line: t_rel, r_rel and ATE")
    k.add_argument("--out", "--write", dest="out", type=Path, default=None,
                   help="folder for the scored estimate and its ground truth (estimate_/groundtruth_ kitti.txt and "
                   "tum.txt, the TUM files with the sequence's times) and a PNG of one against the other")
    args = parser.parse_args(argv)
    try:
        gt, stamps = read_trajectory(args.gt, args.gt_format)
        if args.gt_times is not None:
            stamps = read_times(args.gt_times)
        est, est_stamps = read_trajectory(args.est, args.est_format)
        gt, est, pair_stamps, paired = pair_up(gt, stamps, est, est_stamps, args.first, args.max_diff)
        result = evaluate(gt, est, args.protocol, args.align, args.rpe_delta, args.rpe_pairs, args.seed)
    except (LoaderError, ValueError, OSError) as e:
        return fail("compass.eval", e)
    result["paired"] = paired
    estimate, scored_gt = result.pop("estimate"), result.pop("gt")
    try:
        _write(args, scored_gt, estimate, pair_stamps)
    except OSError as e:
        return fail("compass.eval", e)
    if args.out is not None and pair_stamps is None:
        result["hint_times"] = ("the TUM files' times are frame numbers: pass --gt-times (the sequence's times.txt) "
                                "for its real times")
    for key in ("hint", "hint_times"):
        if key in result and not args.json:
            print(f"compass.eval: hint: {result[key]}", file=sys.stderr)
    if args.quiet and not args.json:
        print(f"t_rel {_pct(result['t_rel'])} r_rel {_pct(result['r_rel'], ' deg/100m')} ATE {result['ate']:.4f} m "
              f"[protocol={result['protocol']} scale={result['scale']}]")
        return 0
    _print(args, result, paired)
    return 0


def _pct(value: float | None, unit: str = " %") -> str:
    return "n/a" if value is None else f"{value:.3f}{unit}"


def _write(args: argparse.Namespace, gt: np.ndarray, estimate: np.ndarray, stamps: np.ndarray | None) -> None:
    """In ``--out``: the scored estimate and the ground truth it was scored against, both from
    the identity, in KITTI and TUM formats (the TUM files with the pairs' real times, so that a
    devkit or evo reads them as they are), and a plot of the two."""
    if args.out is None:
        return
    args.out.mkdir(parents=True, exist_ok=True)
    # Without times on either side, the frame numbers are the times.
    times = stamps if stamps is not None else np.arange(len(estimate), dtype=float)
    for name, poses in (("estimate", estimate), ("groundtruth", gt)):
        write_text_atomic(args.out / f"{name}_kitti.txt", to_kitti_lines(poses))
        write_text_atomic(args.out / f"{name}_tum.txt", to_tum_lines(poses, times))
    plot_trajectory(gt, estimate, args.out / "trajectory.png",
                    f"{args.est.name} [{args.protocol}, {args.align}]", f"estimate ({args.align})")


def _print(args: argparse.Namespace, result: dict[str, Any], paired: str) -> None:
    if args.json:
        print(json.dumps(result))
    else:
        tag = f"[protocol={result['protocol']} scale={result['scale']}]"
        print(paired)
        if result["t_rel"] is None:
            print(f"t_rel, r_rel n/a: {result['note']}")
        else:
            print(f"t_rel {result['t_rel']:.3f} % {tag}")
            print(f"r_rel {result['r_rel']:.3f} deg/100m {tag}")
            print(f"segments {result['segments']}")
            print("length (m)  t_rel (%)  r_rel (deg/100m)  segments")
            for row in result["per_length"]:
                print(f"{row['length']:>10}  {row['t_rel']:>9.3f}  {row['r_rel']:>16.3f}  {row['segments']:>8}")
        print(f"ATE {result['ate']:.4f} m RMSE, mean {result['ate_mean']:.4f}, median {result['ate_median']:.4f}, "
              f"max {result['ate_max']:.4f} (positions after a {result['ate_alignment']} alignment)")
        print(f"RPE-t {result['rpe_t']:.4f} m, RPE-R {result['rpe_r']:.4f} deg (mean over {result['rpe_pairs']})")


if __name__ == "__main__":
    sys.exit(main())
