"""The loader benchmark's first batch: in fresh processes, and for later loaders of one process
(what a process pays once, against what every new loader pays). For example

    python benches/tools/first_batch.py --processes 3 --loaders 5

prints one line per process: its loaders' first-batch times in seconds, the first one being the
process's first batch. (``python benches/loader_vs_torch.py`` writes the set first.)
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag, loader_benchmark  # noqa: E402

bench = loader_benchmark()  # its numpy import is any training process's, not the loader's


def loaders(data: Path, count: int) -> list[float]:
    """First-batch seconds of `count` loaders of the benchmark's configuration, built in turn."""
    out = []
    for _ in range(count):
        t = time.perf_counter()
        loader = bench.make_rust(data, 2)
        next(iter(loader))
        out.append(time.perf_counter() - t)
        del loader
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--processes", type=int, default=3, help="fresh processes (default 3)")
    p.add_argument("--loaders", type=int, default=5, help="loaders built one after the other in each (default 5)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(" ".join(f"{t:.3f}" for t in loaders(args.data, args.loaders)))
        return
    for i in range(args.processes):
        out = subprocess.run([sys.executable, __file__, "--child", "--data", str(args.data), "--loaders", str(args.loaders)],
                             check=True, capture_output=True, text=True).stdout.strip()
        print(f"process {i + 1}: {out} s")


if __name__ == "__main__":
    main()
