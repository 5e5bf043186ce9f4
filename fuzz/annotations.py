"""Fuzzes the fine-tuning sets' readers, which are Python: annotation JSON
(``compass.data.annotations.read_video_annotations``) and images inside zip archives
(``compass.data.clips.read_image`` with ``archive.zip@member``).

A mutational fuzzer, stdlib only: each input is a seed with random bytes flipped, inserted,
deleted or repeated (and, for JSON, nested deeply). What it checks is the promise of the other
targets: the reader returns, or raises one of compass's errors (which name the file), within a
second; never another exception, a hang or an allocation past the limits. A failing input is
kept in ``fuzz/artifacts/annotations/`` and the run exits 1.

    python fuzz/annotations.py --seconds 60
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import sys
import tempfile
import time
import traceback
import zipfile
from pathlib import Path


def seeds() -> list[tuple[str, bytes]]:
    """(kind, bytes): annotation files and zip archives to mutate."""
    import cv2
    import numpy as np

    frames = [{"timestamp": 0.1 * i, "img_rel_path": f"images/{i:06d}.png", "steering": 0.5} for i in range(4)]
    ann = json.dumps({"type": "video", "ann": {"run0": frames}}).encode()
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("images/000000.png", png.tobytes())
    return [("json", ann), ("json", b"[" * 50 + b"]" * 50), ("zip", buf.getvalue())]


def mutate(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        op = rng.random()
        pos = rng.randrange(len(out) + 1)
        if op < 0.4 and out:
            out[min(pos, len(out) - 1)] ^= 1 << rng.randrange(8)
        elif op < 0.6:
            out[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op < 0.8 and out:
            del out[pos:pos + rng.randint(1, 16)]
        else:
            chunk = out[pos:pos + rng.randint(1, 32)]
            out[pos:pos] = chunk * rng.randint(1, 64)
    if rng.random() < 0.05:
        out = bytearray(b"[" * rng.randint(1000, 200_000)) + out
    return bytes(out)


def one(kind: str, data: bytes, folder: Path) -> None:
    """Feeds `data` to the reader of `kind`; raises what a user must never see."""
    from compass.data.annotations import read_video_annotations
    from compass.data.clips import _ZIPS, read_image
    from compass.errors import LoaderError

    if kind == "json":
        path = folder / "fuzz_ann.json"
        path.write_bytes(data)
        try:
            read_video_annotations(path, "steering")
        except LoaderError:
            pass
    else:
        path = folder / "fuzz.zip"
        path.write_bytes(data)
        _ZIPS.clear()
        try:
            read_image(folder, "fuzz.zip@images/000000.png")
        except LoaderError:
            pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="how long to run (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the mutations (default 0)")
    p.add_argument("--artifacts", type=Path, default=Path(__file__).parent / "artifacts" / "annotations",
                   help="where a failing input is kept")
    args = p.parse_args(argv)
    os.environ.setdefault("COMPASS_MAX_FILE_BYTES", str(16 << 20))
    os.environ.setdefault("COMPASS_MAX_FRAME_BYTES", str(64 << 20))
    import compass.data.clips  # noqa: F401  (imported before the clock starts: the first input is not slower)

    rng = random.Random(args.seed)
    pool = seeds()
    runs, slowest = 0, 0.0
    end = time.monotonic() + args.seconds
    with tempfile.TemporaryDirectory() as tmp:
        while time.monotonic() < end:
            kind, seed = rng.choice(pool)
            data = mutate(seed, rng)
            started = time.monotonic()
            try:
                one(kind, data, Path(tmp))
            except Exception:  # the finding: anything but compass's errors
                args.artifacts.mkdir(parents=True, exist_ok=True)
                path = args.artifacts / f"{kind}-{runs}.bin"
                path.write_bytes(data)
                traceback.print_exc()
                print(f"crash input in {path}", file=sys.stderr)
                return 1
            took = time.monotonic() - started
            slowest = max(slowest, took)
            if took > 1.0:
                args.artifacts.mkdir(parents=True, exist_ok=True)
                (args.artifacts / f"{kind}-slow-{runs}.bin").write_bytes(data)
                print(f"an input took {took:.1f} s (kept in {args.artifacts})", file=sys.stderr)
                return 1
            runs += 1
    print(f"annotations: {runs} inputs, no finding (slowest {slowest * 1000:.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
