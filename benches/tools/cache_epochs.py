"""Warm decoded-cache epochs of the loader benchmark's set, one line per epoch: clips/s and the
minor page faults per batch (``getrusage``), which is what makes cached epochs differ from one
another. Compare with glibc told to keep freed batches:

    python benches/tools/cache_epochs.py
    MALLOC_MMAP_THRESHOLD_=67108864 MALLOC_TRIM_THRESHOLD_=268435456 python benches/tools/cache_epochs.py

(``python benches/loader_vs_torch.py`` writes the set first.)
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

from compass import _loader

sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--epochs", type=int, default=8, help="warm epochs timed (default 8)")
    p.add_argument("--threads", type=int, default=2, help="loader threads (default 2)")
    args = p.parse_args()
    ds = _loader.Dataset(args.data, modalities=["rgb", "depth", "flow"])
    loader = _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], batch_size=8, num_blocks=8, size=(128, 128),
                                num_threads=args.threads, prefetch=2, start_step=1, allow_overlap=True,
                                cache_bytes=4 << 30)
    for _ in loader:  # fills the cache
        pass
    for epoch in range(args.epochs):
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t = time.perf_counter()
        clips = batches = 0
        for batch in loader:
            clips += batch["rgb"].shape[0]
            batches += 1
        seconds = time.perf_counter() - t
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        print(f"epoch {epoch}: {clips / seconds:.0f} clips/s, {faults / max(batches, 1):.0f} page faults per batch "
              f"({batches} batches)")


if __name__ == "__main__":
    main()
