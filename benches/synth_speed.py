"""Speed of the built-in world: frames/s with every modality written, and the default set.

Run: ``python benches/synth_speed.py`` (about a minute and a half on 2 cores). Prints frames/s
at 320x240 and 640x480 (RGB PNG, depth, segmentation, flow + mask, over all 8 environments)
and the time and size of the default set (``compass.synth.default_dataset``), generated into a
temporary folder.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from compass.synth import TartanAirSpec, write_tartanair
from compass.synth import tartanair as synth_tartanair


def size_of(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=16, help="frames per environment for the frames/s figures")
    parser.add_argument("--skip-default", action="store_true", help="do not time the default set")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((320, 240), (640, 480)):
            spec = TartanAirSpec(difficulties=("Easy",), frames=args.frames, size=(h, w), seed=1)
            out = Path(tmp) / f"s{w}"
            t = time.perf_counter()
            write_tartanair(out, spec, progress=False)
            dt = time.perf_counter() - t
            n = len(spec.envs) * args.frames
            print(f"{w}x{h}: {n} frames in {dt:.1f} s = {n / dt:.1f} frames/s, {size_of(out) / n / 2**20:.2f} MB/frame")
        if not args.skip_default:
            os.environ["COMPASS_DATA_DIR"] = str(Path(tmp) / "cache")
            spec = synth_tartanair.DEFAULT_SPEC
            t = time.perf_counter()
            root = synth_tartanair.default_dataset(progress=False)
            dt = time.perf_counter() - t
            n = len(spec.envs) * len(spec.difficulties) * spec.trajectories * spec.frames
            print(f"default set ({n} frames of {spec.size[1]}x{spec.size[0]}): {dt:.1f} s, {size_of(root) / 2**30:.2f} GiB")
            t = time.perf_counter()
            synth_tartanair.default_dataset(progress=False)
            print(f"default set again (reused): {time.perf_counter() - t:.3f} s")


if __name__ == "__main__":
    main()
