"""The loader benchmark's compass configuration alone, uncached, for a profiler: clips/s and CPU
seconds per clip over a few timed stretches. For example

    perf record -g python benches/tools/loader_loop.py --threads 1
    perf report --no-children --sort symbol

(``python benches/loader_vs_torch.py`` writes the set first.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag, loader_benchmark  # noqa: E402

bench = loader_benchmark()  # its numpy import is any training process's, not the loader's


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--threads", type=int, default=1, help="loader threads (default 1: a profile of one core's work)")
    p.add_argument("--batches", type=int, default=6, help="batches per timed stretch")
    p.add_argument("--stretches", type=int, default=3, help="timed stretches")
    p.add_argument("--size", type=int, default=bench.SIZE[0], help="output height and width (the benchmark's: 128)")
    args = p.parse_args()
    bench.SIZE = (args.size, args.size)
    source = bench.Endless(bench.make_rust(args.data, args.threads))
    source.next()  # warm-up
    for _ in range(args.stretches):
        rate, cpu = bench.timed_batches(source, args.batches)
        print(f"{args.threads} thread(s): {rate:.1f} clips/s, {cpu:.4f} CPU s per clip", flush=True)


if __name__ == "__main__":
    main()
