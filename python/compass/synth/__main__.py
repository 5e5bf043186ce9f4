"""``python -m compass.synth SET --out DIR``: generate a built-in data set."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

from compass.synth import scenes
from compass.synth.drone import DroneSpec, write_drone
from compass.synth.kitti import KittiSpec, write_kitti
from compass.synth.racing import TRACKS, RacingSpec, write_racing
from compass.synth.tartanair import TartanAirSpec, parse_envs, write_tartanair
from compass.utils.cli import Parser, image_size, nonneg_int, positive_float, positive_int


def _common(p: argparse.ArgumentParser, size: str) -> None:
    p.add_argument("--out", type=Path, required=True, help="root folder to write (created; an interrupted run resumes where it can)")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="seed of scenes and paths (default 0); the same seed writes byte-identical files")
    p.add_argument("--size", type=image_size, default=image_size(size), help=f"image size WIDTHxHEIGHT (default {size})")
    p.add_argument("--threads", type=nonneg_int, default=0, help="render threads (default 0: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> Parser:
    """The command line: one subcommand per built-in set."""
    parser = Parser(
        prog="python -m compass.synth",
        description="Generate a built-in data set in a real dataset's format, with exact ground "
        "truth, on this machine (no download).",
    )
    sets = parser.add_subparsers(dest="set", required=True, metavar="SET")
    t = sets.add_parser(
        "tartanair",
        help="TartanAir's layout: ENV/{Easy,Hard}/PXXX with RGB, depth, flow + mask, seg, poses",
        description="TartanAir's layout exactly: ENV/{Easy,Hard}/PXXX/ with image_left PNGs, depth_left "
        "and seg_left .npy, flow/*_flow.npy and *_mask.npy (frame t -> t+1), pose_left.txt (NED).",
    )
    _common(t, "320x240")
    t.add_argument("--frames", type=positive_int, default=100, help="frames per trajectory (default 100)")
    t.add_argument("--trajectories", type=positive_int, default=1, help="trajectories per environment and difficulty (default 1)")
    t.add_argument("--envs", default="all", help=f"comma-separated environments (default all: {', '.join(scenes.ENVIRONMENTS)})")
    t.add_argument("--difficulties", default="Easy,Hard", help="Easy and/or Hard (default both)")

    r = sets.add_parser(
        "racing",
        help="car racing: cone-bordered tracks, pure-pursuit steering in [0, 1], seen/unseen splits",
        description="Closed two-lane tracks bordered by coloured cones, with distractors; a car camera with "
        "perturbations; the reference car-racing annotation JSON (img_rel_path, steering) with seen and unseen splits.",
    )
    _common(r, "160x120")
    r.add_argument("--tracks", type=positive_int, default=TRACKS,
                   help=f"track environments (default {TRACKS}, at least 3); unseen split: the last two are test "
                   "tracks, the one before them the validation track")
    r.add_argument("--runs", type=positive_int, default=2, help="runs per track (default 2)")
    r.add_argument("--frames", type=positive_int, default=200, help="frames per run (default 200, 10 Hz)")

    d = sets.add_parser(
        "drone",
        help="drone gates: flights through gates, velocity commands (vx, vy, vz, vyaw)",
        description="A drone flying through gates of varied shape, size, colour and texture; the reference "
        "drone annotation JSON (img_rel_path, vel) split into training, validation and test flights; poses/ holds ground truth.",
    )
    _common(d, "160x120")
    d.add_argument("--runs", type=positive_int, default=10, help="flights (default 10, at least 3; a fifth each for validation and test)")
    d.add_argument("--frames", type=positive_int, default=300, help="frames per flight (default 300, 10 Hz)")

    k = sets.add_parser(
        "kitti",
        help="KITTI odometry layout: sequences/XX/image_2, times, calib, poses, plus exact flow",
        description="KITTI odometry's layout: sequences/00..10/image_2, times.txt, calib.txt, poses/XX.txt "
        "(camera frame, 3x4), with flow/*_flow.npy per frame pair for visual odometry; 09 and 10 long enough "
        "for the 100-800 m KITTI segments.",
    )
    _common(k, "416x128")
    k.add_argument("--sequences", type=positive_int, default=11, help="sequences 00.. (default 11: 00-10)")
    k.add_argument("--frames", type=positive_int, default=300,
                   help="frames per sequence (default 300); 09 and 10 get at least --long-m metres")
    k.add_argument("--long-m", type=positive_float, default=1000.0, help="least length of sequences 09 and 10 in metres (default 1000)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    run: Callable[[], Path]
    try:
        size = args.size
        if args.set == "tartanair":
            spec_t = TartanAirSpec(
                envs=tuple(parse_envs(args.envs)),
                difficulties=tuple(x.strip() for x in args.difficulties.split(",") if x.strip()),
                trajectories=args.trajectories, frames=args.frames, size=size, seed=args.seed,
            )
            spec_t.validate()
            frames = len(spec_t.envs) * len(spec_t.difficulties) * spec_t.trajectories * spec_t.frames
            run = lambda: write_tartanair(args.out, spec_t, num_threads=args.threads, progress=not args.quiet)  # noqa: E731
        elif args.set == "racing":
            spec_r = RacingSpec(tracks=args.tracks, runs=args.runs, frames=args.frames, size=size, seed=args.seed)
            frames = spec_r.tracks * spec_r.runs * spec_r.frames
            run = lambda: write_racing(args.out, spec_r, num_threads=args.threads, progress=not args.quiet)  # noqa: E731
        elif args.set == "drone":
            spec_d = DroneSpec(runs=args.runs, frames=args.frames, size=size, seed=args.seed)
            frames = spec_d.runs * spec_d.frames
            run = lambda: write_drone(args.out, spec_d, num_threads=args.threads, progress=not args.quiet)  # noqa: E731
        else:
            spec_k = KittiSpec(sequences=args.sequences, frames=args.frames, long_m=args.long_m, size=size, seed=args.seed)
            frames = spec_k.sequences * spec_k.frames
            run = lambda: write_kitti(args.out, spec_k, num_threads=args.threads, progress=not args.quiet)  # noqa: E731
        started = time.perf_counter()
        out = run()
    except ValueError as e:
        parser.error(str(e))
    elapsed = time.perf_counter() - started
    print(f"wrote {args.set} ({frames} frames) to {out} in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
