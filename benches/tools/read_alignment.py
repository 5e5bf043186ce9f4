"""How fast the kernel copies a file out of the page cache, by where in a page the destination
buffer starts: the reason the loader reads into page-aligned buffers (``rust/src/page_buf.rs``).

Reads the loader benchmark's flow ``.npy`` files (2.4 MB each; ``python
benches/loader_vs_torch.py`` writes them) with one ``read`` call each into a reused buffer that
starts ``--offsets`` bytes past a page boundary, and prints milliseconds per file for each
offset, best of ``--passes`` passes; then the same for a 300 KB ``memcpy`` in user space
(numpy's copy, glibc's ``memcpy``). glibc serves an allocation that it maps 16 bytes past a
page; on the 2-core AMD EPYC machines of this project offsets 8-24 read about six times slower
than the others.

    python benches/tools/read_alignment.py --files 20 --passes 3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag  # noqa: E402

PAGE = 4096


def page_aligned(nbytes: int) -> np.ndarray:
    """A zero-filled byte array of `nbytes` (plus a page) whose first byte starts a page."""
    raw = np.zeros(nbytes + 2 * PAGE, dtype=np.uint8)
    skip = (-raw.ctypes.data) % PAGE
    return raw[skip:skip + nbytes + PAGE]


def ms_per_file(files: list[Path], buf: np.ndarray, offset: int) -> float:
    view = buf.data[offset:]
    t = time.perf_counter()
    for path in files:
        with open(path, "rb", buffering=0) as f:
            f.readinto(view)
    return (time.perf_counter() - t) * 1e3 / len(files)


def memcpy_us(nbytes: int, offset: int, repeats: int = 20) -> float:
    """Microseconds per copy of `nbytes` by numpy (glibc's memcpy) from a page-aligned source
    into a destination `offset` bytes past a page, best of three."""
    src, dst = page_aligned(nbytes), page_aligned(nbytes + offset)
    s, d = src[:nbytes], dst[offset:offset + nbytes]
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(repeats):
            np.copyto(d, s)
        best = min(best, (time.perf_counter() - t) / repeats)
    return best * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--files", type=int, default=20, help="flow files read per pass")
    p.add_argument("--passes", type=int, default=3, help="passes over the files; the best is reported")
    p.add_argument("--offsets", default="0,8,16,24,32,64,128,2048", help="destination offsets from a page boundary, comma-separated")
    args = p.parse_args()
    files = sorted(args.data.glob("**/flow/*.npy"))[: args.files]
    if not files:
        p.error(f"no flow .npy files under {args.data} (run python benches/loader_vs_torch.py first)")
    offsets = [int(o) for o in args.offsets.split(",")]
    buf = page_aligned(max(f.stat().st_size for f in files) + max(offsets))
    best = {o: min(ms_per_file(files, buf, o) for _ in range(args.passes)) for o in offsets}
    print(f"{len(files)} files of {files[0].stat().st_size / 1e6:.1f} MB, ms per file by destination offset:")
    print("  ".join(f"{o}: {ms:.3f}" for o, ms in best.items()))
    print("a 300 KB memcpy in user space (numpy, glibc), us by destination offset:")
    print("  ".join(f"{o}: {memcpy_us(300_000, o):.0f}" for o in offsets))


if __name__ == "__main__":
    main()
