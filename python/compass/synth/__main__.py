"""``python -m compass.synth SET --out DIR``: generate a built-in data set."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from compass.synth import scenes
from compass.synth.tartanair import TartanAirSpec, parse_envs, parse_size, write_tartanair


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m compass.synth",
        description="Generate a built-in data set in a real dataset's format, with exact ground "
        "truth, on this machine (no download). The same seed writes byte-identical files.",
    )
    sets = parser.add_subparsers(dest="set", required=True, metavar="SET")
    t = sets.add_parser(
        "tartanair",
        help="TartanAir's layout: ENV/{Easy,Hard}/PXXX with RGB, depth, flow + mask, seg, poses",
        description="TartanAir's layout exactly: ENV/{Easy,Hard}/PXXX/ with image_left PNGs, depth_left "
        "and seg_left .npy, flow/*_flow.npy and *_mask.npy (frame t -> t+1), pose_left.txt (NED).",
    )
    t.add_argument("--out", type=Path, required=True, help="root folder to write (created; an interrupted run resumes)")
    t.add_argument("--seed", type=int, default=0, help="seed of scenes and camera paths (default 0); change it for new data")
    t.add_argument("--size", default="320x240", help="image size WIDTHxHEIGHT (default 320x240; TartanAir's own is 640x480)")
    t.add_argument("--frames", type=int, default=100, help="frames per trajectory (default 100)")
    t.add_argument("--trajectories", type=int, default=1, help="trajectories per environment and difficulty (default 1)")
    t.add_argument(
        "--envs", default="all",
        help=f"comma-separated environments (default all: {', '.join(scenes.ENVIRONMENTS)})",
    )
    t.add_argument("--difficulties", default="Easy,Hard", help="Easy and/or Hard (default both)")
    t.add_argument("--threads", type=int, default=0, help="render threads (default 0: every core)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    try:
        spec = TartanAirSpec(
            envs=tuple(parse_envs(args.envs)),
            difficulties=tuple(d.strip() for d in args.difficulties.split(",") if d.strip()),
            trajectories=args.trajectories,
            frames=args.frames,
            size=parse_size(args.size),
            seed=args.seed,
        )
        spec.validate()
    except ValueError as e:
        parser.error(str(e))
    started = time.perf_counter()
    out = write_tartanair(args.out, spec, num_threads=args.threads, progress=not args.quiet)
    frames = len(spec.envs) * len(spec.difficulties) * spec.trajectories * spec.frames
    elapsed = time.perf_counter() - started
    print(f"wrote {frames} frames to {out} in {elapsed:.1f} s ({frames / max(elapsed, 1e-9):.1f} frames/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
