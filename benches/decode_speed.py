"""Time to read and decode one file through ``compass._loader.decode_file``: the best of
``--passes`` passes over the first ``--files`` PNGs and flow ``.npy`` files of the loader
benchmark's data (``python benches/loader_vs_torch.py`` writes it). To compare two builds, run it
with each build's ``python/`` first on ``PYTHONPATH``, alternating.

    python benches/decode_speed.py --files 40 --passes 5
    python benches/decode_speed.py --photos DIR/image_left   # camera PNGs (e.g. real TartanAir frames)

It also prints the filter types of the first PNG's rows: what the decoder's unfiltering meets
(camera frames saved at zlib's fastest level are mostly Paeth and Avg rows; flat-shaded
renderings mostly others).
"""

from __future__ import annotations

import argparse
import struct
import time
import zlib
from collections import Counter
from pathlib import Path

from compass import _loader


FILTERS = ("None", "Sub", "Up", "Avg", "Paeth")


def row_filters(png: Path) -> Counter[str]:
    """How many rows of `png` (8-bit, not interlaced) use each filter type."""
    data = png.read_bytes()
    at, idat, width, height, channels = 8, b"", 0, 0, 0
    while at + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[at:at + 8])
        body = data[at + 8:at + 8 + length]
        if kind == b"IHDR":
            width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or interlace:
                raise SystemExit(f"{png}: not an 8-bit non-interlaced PNG")
            channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(colour, 1)
        elif kind == b"IDAT":
            idat += body
        at += 12 + length
    raw = zlib.decompress(idat)
    stride = width * channels + 1
    return Counter(FILTERS[raw[r * stride]] if raw[r * stride] < len(FILTERS) else "?" for r in range(height))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("bench-data/loader_vs_torch"), help="the loader benchmark's data")
    p.add_argument("--files", type=int, default=40, help="files of each kind")
    p.add_argument("--passes", type=int, default=5, help="passes; the best is reported")
    p.add_argument("--photos", type=Path, default=None, help="time these camera PNGs instead of the benchmark's data")
    args = p.parse_args()
    if args.photos is not None:
        kinds = {"photo png": sorted(args.photos.glob("*.png"))[: args.files]}
    else:
        kinds = {"png": sorted(args.data.glob("**/image_left/*.png"))[: args.files],
                 "npy": sorted(args.data.glob("**/flow/*_flow.npy"))[: args.files]}
    if not all(kinds.values()):
        raise SystemExit(f"{args.data}: no benchmark data (run benches/loader_vs_torch.py first)")
    best = {k: float("inf") for k in kinds}
    for _ in range(args.passes):
        for k, files in kinds.items():
            t = time.perf_counter()
            for f in files:
                _loader.decode_file(f)
            best[k] = min(best[k], (time.perf_counter() - t) / len(files) * 1e3)
    print(f"{_loader.__file__}: " + ", ".join(f"{k} {v:.3f} ms per file" for k, v in best.items()))
    for k, files in kinds.items():
        if files[0].suffix == ".png":
            rows = row_filters(files[0])
            print(f"{k}: the rows of {files[0].name}: " + ", ".join(f"{rows[f]} {f}" for f in FILTERS if rows[f]))


if __name__ == "__main__":
    main()
